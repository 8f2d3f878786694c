//! The HTTP adapter: axum routes under `/v1` over the [`Service`], plus
//! `/healthz`, `/metrics`, the OpenAPI document and the live viewer
//! ([`viewer`]: the page at `/`, frames, event streams and replays).
//!
//! Thin on purpose: each protocol route turns its method, path and headers
//! into a [`Call`] for [`Service::handle`], the handler zenoh calls too, runs
//! it on the blocking pool (steps are CPU work; cheap calls,
//! [`Service::runs_inline`], run on the connection's task instead), and
//! encodes the [`Answer`]. [`app`] builds the
//! router without a socket so tests can call it directly; [`serve`] runs it
//! on a listener until `shutdown`.

mod background;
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

use crate::codec;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::handler::{no_buffer, public, Answer, Call, Status};
use crate::op::{Op, SessionOp};
use crate::service::{Service, INLINE_AGENTS};
use crate::Limits;

/// The OpenAPI 3 document served at `/v1/openapi.json`.
pub const OPENAPI: &str = include_str!("openapi.json");

/// Everything the handlers share.
#[derive(Clone)]
pub struct AppState {
    service: Service,
    viewer: Arc<viewer::ViewerState>,
    /// The OpenAPI document of this server's mode (token, limits).
    openapi: Bytes,
}

impl AppState {
    /// State over a service (its token, limits and metrics apply).
    pub fn new(service: Service) -> Self {
        let openapi = Bytes::from(served_openapi(service.token().is_some(), service.limits()));
        Self {
            service,
            viewer: Arc::new(viewer::ViewerState::default()),
            openapi,
        }
    }

    /// Lists and serves the replay files of `dir` to the viewer
    /// (`GET /v1/replays`); without it the list is empty.
    pub fn with_replays(mut self, dir: Option<std::path::PathBuf>) -> Self {
        self.viewer = viewer::ViewerState::with_replays(dir);
        self
    }

    /// The service.
    pub fn service(&self) -> &Service {
        &self.service
    }
}

/// An [`ApiError`] as an HTTP answer: its status and the JSON body
/// `{code, message}` (internal details scrubbed).
#[derive(Debug)]
pub struct HttpError(pub ApiError);

impl From<ApiError> for HttpError {
    fn from(e: ApiError) -> Self {
        HttpError(e)
    }
}

/// The result of an HTTP handler.
pub type HttpResult<T> = Result<T, HttpError>;

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let body = public(self.0);
        let status = StatusCode::from_u16(body.code.http_status())
            .unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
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
    type Rejection = HttpError;

    async fn from_request(req: Request, state: &S) -> Result<Self, HttpError> {
        Bytes::from_request(req, state)
            .await
            .map(RawBody)
            .map_err(|e| {
                HttpError(if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError::new(ErrorCode::PayloadTooLarge, e.body_text())
                } else {
                    ApiError::bad_request(e.body_text())
                })
            })
    }
}

/// The `{id}` of a session path.
struct SessionId(String);

impl<S: Send + Sync> FromRequestParts<S> for SessionId {
    type Rejection = HttpError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, HttpError> {
        Path::<String>::from_request_parts(parts, state)
            .await
            .map(|Path(id)| SessionId(id))
            .map_err(|e| HttpError(ApiError::bad_request(e.body_text())))
    }
}

fn header(h: &HeaderMap, name: axum::http::HeaderName) -> Option<&str> {
    h.get(name).and_then(|v| v.to_str().ok())
}

/// The token of an `Authorization: Bearer <token>` header.
fn bearer(h: &HeaderMap) -> Option<&str> {
    header(h, AUTHORIZATION).and_then(|v| v.strip_prefix("Bearer "))
}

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
        s.service.metrics().render(s.service.session_count()),
    )
        .into_response()
}

async fn openapi(State(s): State<AppState>) -> Response {
    // (a cheap clone: the bytes are shared)
    ([(CONTENT_TYPE, codec::JSON_MEDIA_TYPE)], s.openapi.clone()).into_response()
}

/// [`OPENAPI`] as this server answers: without a token, no security
/// requirement, no `401` and no `?token=` parameter; `num_envs` bounded by
/// the server's limit. A client (or schemathesis) reading it gets what the
/// server does, not what some other server might.
pub fn served_openapi(token: bool, limits: &Limits) -> String {
    let Ok(mut doc) = serde_json::from_str::<serde_json::Value>(OPENAPI) else {
        return OPENAPI.to_string();
    };
    doc["components"]["schemas"]["CreateBatch"]["properties"]["num_envs"]["maximum"] =
        limits.max_envs_per_batch.into();
    if !token {
        strip_auth(&mut doc);
    }
    serde_json::to_string_pretty(&doc).unwrap_or_else(|_| OPENAPI.to_string())
}

/// Removes the bearer requirement, the `401` answers and the `token` query
/// parameters of an OpenAPI document.
fn strip_auth(doc: &mut serde_json::Value) {
    use serde_json::Value;
    if let Some(o) = doc.as_object_mut() {
        o.remove("security");
    }
    if let Some(c) = doc["components"].as_object_mut() {
        c.remove("securitySchemes");
    }
    let Some(paths) = doc["paths"].as_object_mut() else {
        return;
    };
    for item in paths.values_mut().filter_map(Value::as_object_mut) {
        for op in item.values_mut().filter_map(Value::as_object_mut) {
            op.remove("security");
            if let Some(r) = op.get_mut("responses").and_then(Value::as_object_mut) {
                r.remove("401");
            }
            if let Some(ps) = op.get_mut("parameters").and_then(Value::as_array_mut) {
                ps.retain(|p| p["name"] != "token");
            }
        }
    }
}

/// Answers a protocol route through the one handler: on this task when
/// cheap, else on the blocking pool.
async fn call(s: AppState, op: Op, headers: HeaderMap, body: Bytes) -> HttpResult<Response> {
    let t0 = Instant::now();
    let svc = s.service.clone();
    let inline = svc.runs_inline(&op, INLINE_AGENTS);
    let is_step = matches!(
        op,
        Op::Session {
            op: SessionOp::Step,
            ..
        }
    );
    let content_type = header(&headers, CONTENT_TYPE).map(str::to_owned);
    let accept = header(&headers, ACCEPT).map(str::to_owned);
    let token = bearer(&headers).map(str::to_owned);
    let answer = here_or_blocking(inline, move || {
        let call = Call {
            op: &op,
            content_type: content_type.as_deref(),
            accept: accept.as_deref(),
            body: &body,
            token: token.as_deref(),
        };
        svc.handle(call, no_buffer)
    })
    .await?;
    if is_step {
        s.service.metrics().step_latency(t0.elapsed());
    }
    Ok(response(answer))
}

fn response(a: Answer<Vec<u8>>) -> Response {
    let content_type = [(CONTENT_TYPE, a.format.media_type())];
    match a.status {
        Status::Ok => (content_type, a.body.into_vec()).into_response(),
        Status::Created => (StatusCode::CREATED, content_type, a.body.into_vec()).into_response(),
        Status::Closed => StatusCode::NO_CONTENT.into_response(),
    }
}

async fn info(State(s): State<AppState>, h: HeaderMap) -> HttpResult<Response> {
    call(s, Op::Info, h, Bytes::new()).await
}

async fn tasks(State(s): State<AppState>, h: HeaderMap) -> HttpResult<Response> {
    call(s, Op::Tasks, h, Bytes::new()).await
}

async fn create(
    State(s): State<AppState>,
    h: HeaderMap,
    RawBody(b): RawBody,
) -> HttpResult<Response> {
    call(s, Op::Create, h, b).await
}

async fn session_op(
    s: AppState,
    id: String,
    op: SessionOp,
    h: HeaderMap,
    b: Bytes,
) -> HttpResult<Response> {
    call(s, Op::session(id, op), h, b).await
}

async fn get_session(
    State(s): State<AppState>,
    SessionId(id): SessionId,
    h: HeaderMap,
) -> HttpResult<Response> {
    session_op(s, id, SessionOp::Info, h, Bytes::new()).await
}

async fn close(
    State(s): State<AppState>,
    SessionId(id): SessionId,
    h: HeaderMap,
) -> HttpResult<Response> {
    session_op(s, id, SessionOp::Close, h, Bytes::new()).await
}

async fn reset(
    State(s): State<AppState>,
    SessionId(id): SessionId,
    h: HeaderMap,
    RawBody(b): RawBody,
) -> HttpResult<Response> {
    session_op(s, id, SessionOp::Reset, h, b).await
}

async fn step(
    State(s): State<AppState>,
    SessionId(id): SessionId,
    h: HeaderMap,
    RawBody(b): RawBody,
) -> HttpResult<Response> {
    session_op(s, id, SessionOp::Step, h, b).await
}

/// Marks the answers of the fallbacks, so a test can tell a route that
/// answers `not_found` itself (an unknown replay) from an unrouted path.
#[derive(Clone, Copy, Debug)]
struct Fallback;

async fn not_found() -> Response {
    let mut r = HttpError(ApiError::new(
        ErrorCode::NotFound,
        "no such route (see /v1/openapi.json)",
    ))
    .into_response();
    r.extensions_mut().insert(Fallback);
    r
}

async fn method_not_allowed() -> Response {
    let mut r = HttpError(ApiError::new(
        ErrorCode::MethodNotAllowed,
        "this route does not take that method (see /v1/openapi.json)",
    ))
    .into_response();
    r.extensions_mut().insert(Fallback);
    r
}

async fn auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    match s.service.authorize(bearer(req.headers())) {
        Ok(()) => next.run(req).await,
        Err(e) => HttpError(e).into_response(),
    }
}

async fn timeout(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let limit = s.service.limits().request_timeout;
    let t0 = Instant::now();
    match tokio::time::timeout(limit, next.run(req)).await {
        // A small step runs on this task (no await inside), so the timer
        // cannot cut it short: its lateness is checked once it is done, as
        // over zenoh.
        Ok(r) => match s.service.late(t0) {
            None => r,
            Some(late) => HttpError(late).into_response(),
        },
        Err(_) => HttpError(
            s.service
                .late(t0)
                .unwrap_or_else(|| ApiError::new(ErrorCode::Timeout, "the request timed out")),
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
    let metrics = s.service.metrics();
    metrics.request(&route, method.as_str(), resp.status().as_u16());
    if let Some(code) = resp.extensions().get::<ErrorCode>() {
        metrics.error(code.as_str());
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
    // The token of the protocol routes is checked by the handler; these
    // others check it with the same function, in a layer.
    let protected = Table::new()
        .add(Method::GET, "/metrics", get(metrics_text))
        .add(Method::GET, "/v1/openapi.json", get(openapi));
    let protocol = Table::new()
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
    routes.extend(protocol.routes);
    routes.extend(viewing.routes);
    routes.extend(public.routes);
    let router = protected
        .router
        .route_layer(middleware::from_fn_with_state(state.clone(), auth))
        .merge(protocol.router)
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
    use crate::codec::Format;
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

    /// The served document says what this server does: a server without a
    /// token asks for none and never answers 401; one with a token keeps
    /// them; `num_envs` is bounded by the server's limit.
    #[test]
    fn the_served_openapi_document_follows_the_servers_mode() {
        let limits = Limits {
            max_envs_per_batch: 7,
            ..Limits::default()
        };
        let open: serde_json::Value =
            serde_json::from_str(&served_openapi(false, &limits)).unwrap();
        let text = open.to_string();
        assert!(!text.contains("\"401\""), "a 401 left");
        assert!(!text.contains("security"), "a security requirement left");
        assert!(
            !text.contains("\"name\":\"token\""),
            "a token parameter left"
        );
        let max =
            &open["components"]["schemas"]["CreateBatch"]["properties"]["num_envs"]["maximum"];
        assert_eq!(max, 7);
        let locked: serde_json::Value =
            serde_json::from_str(&served_openapi(true, &limits)).unwrap();
        assert_eq!(locked["security"][0]["bearer"], serde_json::json!([]));
        let step = &locked["paths"]["/v1/sessions/{id}/step"]["post"]["responses"];
        assert!(step.get("401").is_some() && step.get("410").is_some());
        // Everything else is the embedded document.
        let mut embedded: serde_json::Value = serde_json::from_str(OPENAPI).unwrap();
        embedded["components"]["schemas"]["CreateBatch"]["properties"]["num_envs"]["maximum"] =
            7.into();
        assert_eq!(locked, embedded);
    }

    /// The error codes are one list in three places: the Rust `ErrorCode`,
    /// the OpenAPI `Error.code` enum and the Python client's `ErrorCode`.
    #[test]
    fn error_codes_agree_in_rust_openapi_and_python() {
        let rust: BTreeSet<String> = ErrorCode::ALL
            .iter()
            .map(|c| c.as_str().to_string())
            .collect();
        let doc: serde_json::Value = serde_json::from_str(OPENAPI).unwrap();
        let openapi: BTreeSet<String> = doc["components"]["schemas"]["Error"]["properties"]["code"]
            ["enum"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect();
        assert_eq!(openapi, rust, "openapi.json Error.code");
        let py_path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../client-py/src/codimad/errors.py"
        );
        let py = std::fs::read_to_string(py_path).unwrap();
        let class = py.split("class ErrorCode").nth(1).unwrap();
        let body = class.split("\nclass ").next().unwrap();
        let python: BTreeSet<String> = body
            .lines()
            .filter_map(|l| l.trim().split_once(" = \""))
            .map(|(_, v)| v.trim_end_matches('"').to_string())
            .collect();
        assert_eq!(python, rust, "client-py errors.py ErrorCode");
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
}
