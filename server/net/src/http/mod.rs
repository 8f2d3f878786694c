//! The HTTP adapter: axum routes under `/v1` over the [`Service`], plus
//! `/healthz`, `/metrics`, the OpenAPI document and the live viewer
//! ([`viewer`]: the page at `/`, frames, event streams and replays).
//!
//! Thin on purpose: each handler picks the body encodings from the headers,
//! runs one service call on the blocking pool (steps are CPU work; the step
//! or reset of a small batch, [`Service::cheap_call`], runs on the
//! connection's task instead), and encodes the answer. [`app`] builds the
//! router without a socket so tests can call it directly; [`serve`] runs it
//! on a listener until `shutdown`.

mod background;
pub mod metrics;
pub mod viewer;

pub use background::{BackgroundOptions, BackgroundServer, ViewerOptions};

use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{
    DefaultBodyLimit, FromRequest, FromRequestParts, MatchedPath, Path, Request, State,
};
use axum::http::header::{ACCEPT, AUTHORIZATION, CONTENT_TYPE};
use axum::http::request::Parts;
use axum::http::{HeaderMap, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post, MethodRouter};
use axum::{Json, Router};

use crate::codec::{self, Format};
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::service::Service;
use crate::wire::CreateBatch;
use metrics::Metrics;

/// The OpenAPI 3 document served at `/v1/openapi.json`.
pub const OPENAPI: &str = include_str!("openapi.json");

/// Everything the handlers share.
#[derive(Clone)]
pub struct AppState {
    service: Service,
    token: Option<Arc<str>>,
    metrics: Arc<Metrics>,
    viewer: Arc<viewer::ViewerState>,
}

impl AppState {
    /// State over a service, with no token.
    pub fn new(service: Service) -> Self {
        Self {
            service,
            token: None,
            metrics: Arc::new(Metrics::default()),
            viewer: Arc::new(viewer::ViewerState::default()),
        }
    }

    /// Lists and serves the replay files of `dir` to the viewer
    /// (`GET /v1/replays`); without it the list is empty.
    pub fn with_replays(mut self, dir: Option<std::path::PathBuf>) -> Self {
        self.viewer = viewer::ViewerState::with_replays(dir);
        self
    }

    /// Requires `Authorization: Bearer <token>` on every route but `/healthz`.
    pub fn with_token(mut self, token: Option<String>) -> Self {
        self.token = token.filter(|t| !t.is_empty()).map(Arc::from);
        self
    }

    /// The service.
    pub fn service(&self) -> &Service {
        &self.service
    }

    /// The shared metrics (the zenoh adapter counts its queries there too).
    pub fn metrics_handle(&self) -> Arc<Metrics> {
        self.metrics.clone()
    }

    /// The metrics.
    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.code.http_status())
            .unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let body = if self.code == ErrorCode::Internal {
            // Internals go to the log, not to the client.
            tracing::error!(message = %self.message, "internal error");
            ApiError::new(
                ErrorCode::Internal,
                "internal server error (see the server log)",
            )
        } else {
            self
        };
        let mut r = (
            status,
            [(CONTENT_TYPE, codec::JSON_MEDIA_TYPE)],
            body.to_json(),
        )
            .into_response();
        r.extensions_mut().insert(body.code);
        r
    }
}

/// The raw request body, with the size limit turned into `payload_too_large`.
struct RawBody(Bytes);

impl<S: Send + Sync> FromRequest<S> for RawBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        Bytes::from_request(req, state)
            .await
            .map(RawBody)
            .map_err(|e| {
                if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError::new(ErrorCode::PayloadTooLarge, e.body_text())
                } else {
                    ApiError::bad_request(e.body_text())
                }
            })
    }
}

/// The `{id}` of a session path.
struct SessionId(String);

impl<S: Send + Sync> FromRequestParts<S> for SessionId {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        Path::<String>::from_request_parts(parts, state)
            .await
            .map(|Path(id)| SessionId(id))
            .map_err(|e| ApiError::bad_request(e.body_text()))
    }
}

fn header(h: &HeaderMap, name: axum::http::HeaderName) -> Option<&str> {
    h.get(name).and_then(|v| v.to_str().ok())
}

use crate::service::INLINE_AGENTS;

/// Runs `f` right here when `cheap` (a small batch), else on the blocking
/// pool, which costs two thread wake-ups (a large share of a small step's
/// round trip: docs/benchmarks.md, "Transports").
async fn here_or_blocking<R: Send + 'static>(
    cheap: bool,
    f: impl FnOnce() -> ApiResult<R> + Send + 'static,
) -> ApiResult<R> {
    if cheap {
        f()
    } else {
        blocking(f).await
    }
}

/// Runs CPU work on tokio's blocking pool.
async fn blocking<R: Send + 'static>(
    f: impl FnOnce() -> ApiResult<R> + Send + 'static,
) -> ApiResult<R> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| ApiError::new(ErrorCode::Internal, format!("worker task failed: {e}")))?
}

async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({"status": "ok"}))
}

async fn metrics_text(State(s): State<AppState>) -> Response {
    (
        [(CONTENT_TYPE, "text/plain; version=0.0.4")],
        s.metrics.render(s.service.session_count()),
    )
        .into_response()
}

async fn openapi() -> Response {
    ([(CONTENT_TYPE, codec::JSON_MEDIA_TYPE)], OPENAPI).into_response()
}

async fn info(State(s): State<AppState>) -> Json<crate::wire::ServerInfo> {
    Json(s.service.info())
}

async fn tasks(State(s): State<AppState>) -> Json<serde_json::Value> {
    Json(serde_json::json!({ "tasks": s.service.tasks() }))
}

async fn create(
    State(s): State<AppState>,
    headers: HeaderMap,
    RawBody(body): RawBody,
) -> ApiResult<Response> {
    if Format::from_content_type(header(&headers, CONTENT_TYPE))? == Format::Safetensors
        && header(&headers, CONTENT_TYPE).is_some()
    {
        return Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            "POST /v1/sessions takes a JSON body (application/json)",
        ));
    }
    let req: CreateBatch = serde_json::from_slice(&body)
        .map_err(|e| ApiError::bad_request(format!("malformed create request: {e}")))?;
    let svc = s.service.clone();
    let info = blocking(move || svc.create(req)).await?;
    tracing::info!(session = %info.session_id, task = %info.task, envs = info.num_envs, "session created");
    Ok((StatusCode::CREATED, Json(info)).into_response())
}

async fn get_session(State(s): State<AppState>, SessionId(id): SessionId) -> ApiResult<Response> {
    Ok(Json(s.service.batch_info(&id)?).into_response())
}

async fn close(State(s): State<AppState>, SessionId(id): SessionId) -> ApiResult<StatusCode> {
    s.service.close(&id)?;
    tracing::info!(session = %id, "session closed");
    Ok(StatusCode::NO_CONTENT)
}

fn formats(headers: &HeaderMap) -> ApiResult<(Format, Format)> {
    let req = Format::from_content_type(header(headers, CONTENT_TYPE))?;
    Ok((req, Format::for_response(header(headers, ACCEPT), req)))
}

fn encoded(fmt: Format, bytes: Vec<u8>) -> Response {
    ([(CONTENT_TYPE, fmt.media_type())], bytes).into_response()
}

async fn reset(
    State(s): State<AppState>,
    SessionId(id): SessionId,
    headers: HeaderMap,
    RawBody(body): RawBody,
) -> ApiResult<Response> {
    let (req_fmt, resp_fmt) = formats(&headers)?;
    let svc = s.service.clone();
    let cheap = svc.cheap_call(&id, INLINE_AGENTS);
    let bytes = here_or_blocking(cheap, move || {
        let req = codec::decode_reset_request(req_fmt, &body)?;
        svc.reset(&id, &req, |env| codec::encode_reset_response(env, resp_fmt))
    })
    .await?;
    Ok(encoded(resp_fmt, bytes))
}

async fn step(
    State(s): State<AppState>,
    SessionId(id): SessionId,
    headers: HeaderMap,
    RawBody(body): RawBody,
) -> ApiResult<Response> {
    let t0 = Instant::now();
    let (req_fmt, resp_fmt) = formats(&headers)?;
    let svc = s.service.clone();
    let cheap = svc.cheap_call(&id, INLINE_AGENTS);
    let bytes = here_or_blocking(cheap, move || {
        let (m, n) = svc.dims(&id)?;
        let actions = codec::decode_step_request(req_fmt, &body, m, n)?;
        svc.step(&id, &actions, |env| {
            codec::encode_step_response(env, resp_fmt)
        })
    })
    .await?;
    s.metrics.step_latency(t0.elapsed());
    Ok(encoded(resp_fmt, bytes))
}

/// Marks the answers of the fallbacks, so a test can tell a route that
/// answers `not_found` itself (an unknown replay) from an unrouted path.
#[derive(Clone, Copy, Debug)]
struct Fallback;

async fn not_found() -> Response {
    let mut r =
        ApiError::new(ErrorCode::NotFound, "no such route (see /v1/openapi.json)").into_response();
    r.extensions_mut().insert(Fallback);
    r
}

async fn method_not_allowed() -> Response {
    let mut r = ApiError::new(
        ErrorCode::MethodNotAllowed,
        "this route does not take that method (see /v1/openapi.json)",
    )
    .into_response();
    r.extensions_mut().insert(Fallback);
    r
}

use crate::service::same_secret;

async fn auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(token) = &s.token {
        let given = header(req.headers(), AUTHORIZATION)
            .and_then(|h| h.strip_prefix("Bearer "))
            .unwrap_or("");
        if !same_secret(given.as_bytes(), token.as_bytes()) {
            return ApiError::new(
                ErrorCode::Unauthorized,
                "missing or wrong bearer token (send `Authorization: Bearer <token>`)",
            )
            .into_response();
        }
    }
    next.run(req).await
}

async fn timeout(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let limit = s.service.limits().request_timeout;
    let t0 = Instant::now();
    match tokio::time::timeout(limit, next.run(req)).await {
        // A small step runs on this task (no await inside), so the timer
        // cannot cut it short: its lateness is checked once it is done, as
        // over zenoh.
        Ok(r) if t0.elapsed() <= limit => r,
        _ => ApiError::new(
            ErrorCode::Timeout,
            format!("the request took longer than {} ms", limit.as_millis()),
        )
        .into_response(),
    }
}

async fn track(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().clone();
    let resp = next.run(req).await;
    s.metrics
        .request(&route, method.as_str(), resp.status().as_u16());
    if let Some(code) = resp.extensions().get::<ErrorCode>() {
        s.metrics.error(code.as_str());
        tracing::debug!(%route, %method, code = code.as_str(), "error answer");
    }
    resp
}

/// A router that remembers which (method, path) pairs it serves, so a test
/// can hold the OpenAPI document to it.
struct Table {
    router: Router<AppState>,
    routes: Vec<(Method, &'static str)>,
}

impl Table {
    fn new() -> Self {
        Self {
            router: Router::new(),
            routes: Vec::new(),
        }
    }

    fn add(mut self, method: Method, path: &'static str, mr: MethodRouter<AppState>) -> Self {
        self.routes.push((method, path));
        self.router = self.router.route(path, mr);
        self
    }
}

fn build(state: AppState) -> (Router, Vec<(Method, &'static str)>) {
    let protected = Table::new()
        .add(Method::GET, "/metrics", get(metrics_text))
        .add(Method::GET, "/v1/openapi.json", get(openapi))
        .add(Method::GET, "/v1/info", get(info))
        .add(Method::GET, "/v1/tasks", get(tasks))
        .add(Method::POST, "/v1/sessions", post(create))
        .add(Method::GET, "/v1/sessions/{id}", get(get_session))
        .add(Method::DELETE, "/v1/sessions/{id}", delete(close))
        .add(Method::POST, "/v1/sessions/{id}/reset", post(reset))
        .add(Method::POST, "/v1/sessions/{id}/step", post(step));
    // Read-only routes of the viewer: the token may also come as `?token=`.
    let viewing = Table::new()
        .add(Method::GET, "/v1/sessions", get(viewer::sessions))
        .add(
            Method::GET,
            "/v1/sessions/{id}/envs/{i}/frame",
            get(viewer::frame),
        )
        .add(
            Method::GET,
            "/v1/sessions/{id}/envs/{i}/stream",
            get(viewer::stream),
        )
        .add(Method::GET, "/v1/replays", get(viewer::replays))
        .add(Method::GET, "/v1/replays/{name}", get(viewer::replay_file));
    // The page and its assets hold no data: no token, so a browser can open them.
    let public = Table::new()
        .add(Method::GET, "/healthz", get(healthz))
        .add(Method::GET, "/", get(viewer::index))
        .add(Method::GET, "/viewer/app.js", get(viewer::app_js))
        .add(Method::GET, "/viewer/style.css", get(viewer::style_css));
    let mut routes = protected.routes;
    routes.extend(viewing.routes);
    routes.extend(public.routes);
    let router = protected
        .router
        .route_layer(middleware::from_fn_with_state(state.clone(), auth))
        .merge(
            viewing
                .router
                .route_layer(middleware::from_fn_with_state(state.clone(), viewer::auth)),
        )
        .merge(public.router)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(state.service.limits().max_body_bytes))
        .layer(middleware::from_fn_with_state(state.clone(), timeout))
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .with_state(state);
    (router, routes)
}

/// The HTTP application over `state`, without a socket.
pub fn app(state: AppState) -> Router {
    build(state).0
}

/// Every (method, path) the router serves, in OpenAPI path syntax.
pub fn routes() -> Vec<(Method, &'static str)> {
    build(AppState::new(Service::default())).1
}

/// Serves `state` on `listener` until `shutdown` completes, then ends the
/// viewer's event streams and lets in-flight requests finish. Idle
/// sessions are evicted in the background.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::serve::ListenerExt;

    let evictor = tokio::spawn(crate::service::evict_idle_forever(state.service.clone()));
    // Small answers must not wait for Nagle's algorithm.
    let listener = listener.tap_io(|tcp| {
        if let Err(e) = tcp.set_nodelay(true) {
            tracing::warn!("could not set TCP_NODELAY: {e}");
        }
    });
    // Open event streams never end by themselves: end them when shutting
    // down, or the graceful shutdown would wait for them forever.
    let viewer = state.viewer.clone();
    let shutdown = async move {
        shutdown.await;
        viewer.stop.send_replace(true);
    };
    let r = axum::serve(listener, app(state))
        .with_graceful_shutdown(shutdown)
        .await;
    evictor.abort();
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;
    use std::time::Duration;
    use tower::ServiceExt;

    fn documented() -> BTreeSet<(String, String)> {
        let doc: serde_json::Value = serde_json::from_str(OPENAPI).unwrap();
        assert_eq!(doc["openapi"].as_str().unwrap().chars().next(), Some('3'));
        let mut out = BTreeSet::new();
        for (path, item) in doc["paths"].as_object().unwrap() {
            for method in item.as_object().unwrap().keys() {
                if ["get", "post", "put", "delete", "patch"].contains(&method.as_str()) {
                    out.insert((method.to_uppercase(), path.clone()));
                }
            }
        }
        out
    }

    #[test]
    fn every_route_is_documented_and_vice_versa() {
        let served: BTreeSet<(String, String)> = routes()
            .into_iter()
            .map(|(m, p)| (m.to_string(), p.to_string()))
            .collect();
        let doc = documented();
        let undocumented: Vec<_> = served.difference(&doc).collect();
        let unserved: Vec<_> = doc.difference(&served).collect();
        assert!(
            undocumented.is_empty(),
            "served but not in openapi.json: {undocumented:?}"
        );
        assert!(
            unserved.is_empty(),
            "in openapi.json but not served: {unserved:?}"
        );
    }

    /// The table must match the router: every listed route is reached (it
    /// never lands in the not-found or method-not-allowed fallbacks).
    #[tokio::test]
    async fn every_listed_route_is_routed() {
        let app = app(AppState::new(Service::default()));
        for (method, path) in routes() {
            let uri = path
                .replace("{id}", "nosuchsession")
                .replace("{i}", "0")
                .replace("{name}", "nosuchfile.jsonl");
            let req = Request::builder()
                .method(method.clone())
                .uri(&uri)
                .body(axum::body::Body::empty())
                .unwrap();
            let resp = app.clone().oneshot(req).await.unwrap();
            assert!(
                resp.extensions().get::<Fallback>().is_none(),
                "{method} {uri} fell through to a fallback"
            );
        }
        // (and the marker does mark the fallbacks)
        for (method, uri) in [("GET", "/nope"), ("PUT", "/v1/info")] {
            let req = Request::builder()
                .method(method)
                .uri(uri)
                .body(axum::body::Body::empty())
                .unwrap();
            let resp = app.clone().oneshot(req).await.unwrap();
            assert!(
                resp.extensions().get::<Fallback>().is_some(),
                "{method} {uri}"
            );
        }
    }

    /// A step slower than the request timeout answers `503 timeout`, and the
    /// session still works once the timeout allows it: a large batch (stepped
    /// on the blocking pool, the timer fires) and a single env (stepped on
    /// the connection's task, its lateness checked when it is done).
    #[tokio::test]
    async fn slow_requests_time_out() {
        for m in [64, 1] {
            slow_request_times_out(m).await;
        }
    }

    async fn slow_request_times_out(m: usize) {
        let service = Service::new(crate::Limits {
            request_timeout: Duration::from_micros(1),
            ..crate::Limits::default()
        });
        let info = service
            .create(crate::CreateBatch::new(codimad_sim::TaskKind::Coverage, m))
            .unwrap();
        let app = app(AppState::new(service.clone()));
        let body = codec::encode_step_request(Format::Json, &vec![0.0; m * 3 * 2], m, 3).unwrap();
        let req = Request::builder()
            .method("POST")
            .uri(format!("/v1/sessions/{}/step", info.session_id))
            .header(CONTENT_TYPE, "application/json")
            .body(axum::body::Body::from(body))
            .unwrap();
        let resp = app.oneshot(req).await.unwrap();
        assert_eq!(resp.status().as_u16(), 503, "M = {m}");
        assert_eq!(
            resp.extensions().get::<ErrorCode>(),
            Some(&ErrorCode::Timeout),
            "M = {m}"
        );
        // The abandoned step finishes on its own; the session stays usable.
        service
            .step(&info.session_id, &vec![0.0; m * 3 * 2], |_| Ok(()))
            .unwrap();
    }

    #[test]
    fn secrets_compare() {
        assert!(same_secret(b"abc", b"abc"));
        assert!(!same_secret(b"abc", b"abd"));
        assert!(!same_secret(b"abc", b"ab"));
    }
}
