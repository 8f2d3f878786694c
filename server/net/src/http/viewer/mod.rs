//! The live viewer: a page at `/` (HTML, JS and CSS compiled into the
//! binary, nothing fetched from elsewhere), JSON frames of any env of a
//! session, a server-sent-event stream of them, and the replay files of a
//! folder (`codimad serve --replays DIR`).
//!
//! Everything here only reads: a frame is taken under the session's lock
//! without stepping, resetting or refreshing the session's idle clock.
//! The page and its assets need no token (they hold no data); the data
//! routes take the bearer token like every `/v1` route, and also as a
//! `?token=` query parameter, because the browser's `EventSource` cannot
//! send headers (see `docs/viewer.md`).

pub mod frame;
pub mod replay;
#[cfg(test)]
mod tests;

use std::convert::Infallible;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{FromRequestParts, Path, Query, Request, State};
use axum::http::header::{ACCEPT_ENCODING, CACHE_CONTROL, CONTENT_ENCODING, CONTENT_TYPE, VARY};
use axum::http::request::Parts;
use axum::http::HeaderMap;
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::{bearer, blocking, header, AppState, HttpError, HttpResult};
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::service::Service;
use frame::{fingerprint, Fingerprint, Frame};

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// Fewest frames per second a stream may ask for (one every 100 s).
const MIN_FPS: f32 = 0.01;

/// Frames per second of a stream unless `?fps=` says otherwise.
pub const DEFAULT_FPS: f32 = 20.0;
/// Most frames per second of a stream.
pub const MAX_FPS: f32 = 60.0;

/// What the viewer routes share: the replay folder and the signal that
/// ends every open stream when the server shuts down (a graceful shutdown
/// waits for open connections, and a stream would never end by itself).
pub(super) struct ViewerState {
    pub(super) replays: Option<PathBuf>,
    pub(super) stop: tokio::sync::watch::Sender<bool>,
}

impl Default for ViewerState {
    fn default() -> Self {
        Self {
            replays: None,
            stop: tokio::sync::watch::channel(false).0,
        }
    }
}

impl ViewerState {
    pub(super) fn with_replays(replays: Option<PathBuf>) -> Arc<Self> {
        Arc::new(Self {
            replays,
            ..Self::default()
        })
    }
}

fn asset(content_type: &'static str, body: &'static str) -> Response {
    (
        [(CONTENT_TYPE, content_type), (CACHE_CONTROL, "no-cache")],
        body,
    )
        .into_response()
}

pub(super) async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

pub(super) async fn app_js() -> Response {
    asset("text/javascript; charset=utf-8", APP_JS)
}

pub(super) async fn style_css() -> Response {
    asset("text/css; charset=utf-8", STYLE_CSS)
}

/// Decodes `%XX` and `+` of a query value.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'+' => out.push(b' '),
            b'%' if i + 2 < b.len() => {
                let hex = std::str::from_utf8(&b[i + 1..i + 3]).ok();
                match hex.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                    Some(v) => {
                        out.push(v);
                        i += 2;
                    }
                    None => out.push(b'%'),
                }
            }
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// The `token` query parameter, decoded.
fn query_token(req: &Request) -> Option<String> {
    req.uri().query()?.split('&').find_map(|kv| {
        let (k, v) = kv.split_once('=').unwrap_or((kv, ""));
        (k == "token").then(|| percent_decode(v))
    })
}

/// Like the `/v1` bearer check, but the token may also come as `?token=`.
pub(super) async fn auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let given = bearer(req.headers())
        .map(str::to_string)
        .or_else(|| query_token(&req));
    match s.service.authorize(given.as_deref()) {
        Ok(()) => next.run(req).await,
        Err(e) => HttpError(e).into_response(),
    }
}

/// `GET /v1/sessions`: every live session.
pub(super) async fn sessions(State(s): State<AppState>) -> HttpResult<Json<serde_json::Value>> {
    let svc = s.service.clone();
    let list = blocking(move || Ok(svc.sessions())).await?;
    Ok(Json(serde_json::json!({ "sessions": list })))
}

/// The `{id}` and `{i}` of an env path.
pub(super) struct EnvPath(String, usize);

impl<S: Send + Sync> FromRequestParts<S> for EnvPath {
    type Rejection = HttpError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, HttpError> {
        let Path((id, i)) = Path::<(String, String)>::from_request_parts(parts, state)
            .await
            .map_err(|e| ApiError::bad_request(e.body_text()))?;
        let i = i.parse().map_err(|_| {
            ApiError::bad_request(format!(
                "env index must be a non-negative integer, got `{i}`"
            ))
        })?;
        Ok(EnvPath(id, i))
    }
}

/// Query parameters of `frame` and `stream`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct FrameQuery {
    /// Robot whose grids are sent (default 0).
    robot: Option<usize>,
    /// Send the grids at all (default true).
    obs: Option<bool>,
    /// Stream only: most frames per second.
    fps: Option<f32>,
    /// The token (checked by [`auth`]).
    #[allow(dead_code)]
    token: Option<String>,
}

/// The query, with a malformed one answered as `bad_request`.
pub(super) struct ViewerQuery(FrameQuery);

impl<S: Send + Sync> FromRequestParts<S> for ViewerQuery {
    type Rejection = HttpError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, HttpError> {
        Query::<FrameQuery>::from_request_parts(parts, state)
            .await
            .map(|Query(q)| ViewerQuery(q))
            .map_err(|e| HttpError(ApiError::bad_request(e.body_text())))
    }
}

impl FrameQuery {
    fn robot(&self) -> Option<usize> {
        self.obs.unwrap_or(true).then_some(self.robot.unwrap_or(0))
    }
}

/// Env `i` of session `id`, if it changed since `last` (always when `last`
/// is `None`); read only.
fn read_frame(
    svc: &Service,
    id: &str,
    i: usize,
    robot: Option<usize>,
    last: Option<Fingerprint>,
) -> ApiResult<Option<(Fingerprint, Frame)>> {
    svc.inspect(id, |b| {
        if i >= b.num_envs() {
            return Err(ApiError::new(
                ErrorCode::NotFound,
                format!("session `{id}` has {} envs: no env {i}", b.num_envs()),
            ));
        }
        if let Some(r) = robot.filter(|&r| r >= b.n_robots()) {
            return Err(ApiError::bad_request(format!(
                "session `{id}` has {} robots per env: no robot {r}",
                b.n_robots()
            )));
        }
        let fp = fingerprint(&b.envs()[i]);
        if last == Some(fp) {
            return Ok(None);
        }
        Ok(Some((fp, Frame::of(id, b, i, robot))))
    })?
}

/// `GET /v1/sessions/{id}/envs/{i}/frame`: the env now.
pub(super) async fn frame(
    State(s): State<AppState>,
    EnvPath(id, i): EnvPath,
    ViewerQuery(q): ViewerQuery,
) -> HttpResult<Json<Frame>> {
    let svc = s.service.clone();
    let robot = q.robot();
    let got = blocking(move || read_frame(&svc, &id, i, robot, None)).await?;
    let (_, f) = got.ok_or_else(|| ApiError::new(ErrorCode::Internal, "no frame"))?;
    Ok(Json(f))
}

fn frame_event(fp: Fingerprint, f: &Frame) -> Event {
    let ev = Event::default()
        .event("frame")
        .id(format!("{}-{}", fp.0, fp.1));
    match ev.json_data(f) {
        Ok(ev) => ev,
        Err(e) => end_event(&ApiError::new(
            ErrorCode::Internal,
            format!("cannot encode a frame: {e}"),
        )),
    }
}

fn end_event(e: &ApiError) -> Event {
    Event::default()
        .event("end")
        .data(String::from_utf8_lossy(&e.to_json()))
}

struct StreamState {
    svc: Service,
    id: String,
    env: usize,
    robot: Option<usize>,
    last: Option<Fingerprint>,
    first: Option<(Fingerprint, Frame)>,
    tick: tokio::time::Interval,
    stop: tokio::sync::watch::Receiver<bool>,
    ended: bool,
}

/// `GET /v1/sessions/{id}/envs/{i}/stream`: server-sent events, one `frame`
/// event each time the env has changed (checked `fps` times a second),
/// and an `end` event (`{code, message}`) if the session goes away.
pub(super) async fn stream(
    State(s): State<AppState>,
    EnvPath(id, i): EnvPath,
    ViewerQuery(q): ViewerQuery,
) -> HttpResult<Response> {
    let fps = q.fps.unwrap_or(DEFAULT_FPS);
    // From MIN_FPS up, served at most MAX_FPS (a huge one parses as inf).
    if fps.is_nan() || fps < MIN_FPS {
        return Err(
            ApiError::bad_request(format!("fps must be at least {MIN_FPS}, got {fps}")).into(),
        );
    }
    let fps = fps.min(MAX_FPS);
    let robot = q.robot();
    // The first frame is read before answering, so that an unknown session
    // or env is a plain HTTP error and not an event stream.
    let (svc, sid) = (s.service.clone(), id.clone());
    let first = blocking(move || read_frame(&svc, &sid, i, robot, None)).await?;
    let mut tick = tokio::time::interval(Duration::from_secs_f32(1.0 / fps));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let st = StreamState {
        svc: s.service.clone(),
        id,
        env: i,
        robot,
        last: None,
        first,
        tick,
        stop: s.viewer.stop.subscribe(),
        ended: false,
    };
    let events = futures_util::stream::unfold(st, |mut st| async move {
        if st.ended || *st.stop.borrow() {
            return None;
        }
        if let Some((fp, f)) = st.first.take() {
            st.last = Some(fp);
            let ev = frame_event(fp, &f);
            return Some((Ok::<Event, Infallible>(ev), st));
        }
        loop {
            tokio::select! {
                _ = st.tick.tick() => {}
                _ = st.stop.wait_for(|s| *s) => return None,
            }
            let (svc, id, env, robot, last) =
                (st.svc.clone(), st.id.clone(), st.env, st.robot, st.last);
            match blocking(move || read_frame(&svc, &id, env, robot, last)).await {
                Ok(None) => continue,
                Ok(Some((fp, f))) => {
                    st.last = Some(fp);
                    let ev = frame_event(fp, &f);
                    return Some((Ok(ev), st));
                }
                Err(e) => {
                    st.ended = true;
                    return Some((Ok(end_event(&e)), st));
                }
            }
        }
    });
    let sse = Sse::new(events).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)));
    Ok(([(CACHE_CONTROL, "no-cache")], sse).into_response())
}

/// `GET /v1/replays`: the replay files of the `--replays` folder.
pub(super) async fn replays(State(s): State<AppState>) -> HttpResult<Json<serde_json::Value>> {
    let Some(dir) = s.viewer.replays.clone() else {
        return Ok(Json(serde_json::json!({ "enabled": false, "replays": [] })));
    };
    let list = blocking(move || {
        replay::list(&dir).map_err(|e| {
            ApiError::new(
                ErrorCode::Internal,
                format!("cannot list {}: {e}", dir.display()),
            )
        })
    })
    .await?;
    Ok(Json(
        serde_json::json!({ "enabled": true, "replays": list }),
    ))
}

fn accepts_gzip(h: &HeaderMap) -> bool {
    header(h, ACCEPT_ENCODING).is_some_and(|v| {
        v.split(',').any(|part| {
            let mut it = part.split(';').map(str::trim);
            let name = it.next().unwrap_or("");
            let refused = it.any(|p| p.replace(' ', "") == "q=0");
            (name == "gzip" || name == "*") && !refused
        })
    })
}

/// `GET /v1/replays/{name}`: one replay file as JSON lines (sent
/// gzip-encoded when it is stored so and the client accepts gzip).
pub(super) async fn replay_file(
    State(s): State<AppState>,
    Path(name): Path<String>,
    headers: HeaderMap,
) -> HttpResult<Response> {
    if !replay::valid_name(&name) {
        return Err(ApiError::bad_request(format!(
            "`{name}` is not a replay file name ([A-Za-z0-9._-], ending in .jsonl or .jsonl.gz)"
        ))
        .into());
    }
    let Some(dir) = s.viewer.replays.clone() else {
        return Err(ApiError::new(
            ErrorCode::NotFound,
            "this server lists no replays (start it with --replays DIR)",
        )
        .into());
    };
    let gzip_ok = accepts_gzip(&headers);
    let path = dir.join(&name);
    let (bytes, gz) = blocking(move || {
        let (bytes, gz) = replay::raw(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => {
                ApiError::new(ErrorCode::NotFound, format!("no replay `{name}`"))
            }
            _ => ApiError::new(
                ErrorCode::Internal,
                format!("cannot read {}: {e}", path.display()),
            ),
        })?;
        if gz && !gzip_ok {
            let plain = replay::gunzip(&bytes).map_err(|e| {
                ApiError::new(
                    ErrorCode::Internal,
                    format!("cannot decompress {}: {e}", path.display()),
                )
            })?;
            return Ok((plain, false));
        }
        Ok((bytes, gz))
    })
    .await?;
    let mut r = ([(CONTENT_TYPE, "application/x-ndjson")], bytes).into_response();
    let h = r.headers_mut();
    h.insert(
        VARY,
        axum::http::HeaderValue::from_static("accept-encoding"),
    );
    if gz {
        h.insert(
            CONTENT_ENCODING,
            axum::http::HeaderValue::from_static("gzip"),
        );
    }
    Ok(r)
}
