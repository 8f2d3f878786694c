//! The zenoh adapter: the same service, bodies and errors as HTTP, as one
//! queryable under `codimad/<server-id>/**`.
//!
//! Key space (all relative to `codimad/<server-id>/`):
//!
//! | key                        | query payload              | reply              |
//! |----------------------------|----------------------------|--------------------|
//! | `info`                     | none                       | `ServerInfo` JSON  |
//! | `tasks`                    | none                       | `{"tasks": [...]}` |
//! | `create`                   | `CreateBatch` JSON         | `BatchInfo` JSON   |
//! | `sessions/<id>/info`       | none                       | `BatchInfo` JSON   |
//! | `sessions/<id>/reset`      | reset body (JSON or st)    | observation body   |
//! | `sessions/<id>/step`       | step body (JSON or st)     | step body          |
//! | `sessions/<id>/close`      | none                       | `{}`               |
//!
//! A query on `codimad/*/info` reaches every server on the network: that is
//! how a client discovers them. The query's encoding is the body's media
//! type, as `Content-Type` over HTTP; an attachment, a JSON object
//! `{"token": "...", "accept": "application/json"}` (both optional), carries
//! the bearer token and the reply encoding. Errors are zenoh error replies
//! whose payload is the HTTP error body `{code, message}`.
//!
//! Queries arrive in a callback on zenoh's receiving thread. Cheap ones are
//! answered right there, with no thread hand-off: `info`, `tasks`, session
//! `info` and `close`, errors found before any work, and the `reset` and
//! `step` of a small batch (at most [`ZenohState::inline_agents`] robots in
//! all, default [`INLINE_AGENTS`]: a few tens of microseconds). The rest
//! (`create`, larger steps) go through a channel to a small pool of worker
//! threads, so a long step never holds up zenoh's reception for other
//! sessions. (Replying from the callback is safe: zenoh queues the reply for
//! its sending thread. What must never run there is a `get`, which would wait
//! for a reply that only this thread can deliver.) Replies are sent
//! `express` (not held back for batching). The hand-off to a worker is a
//! large share of a small step's round trip (docs/benchmarks.md).

use std::future::Future;
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ::zenoh::bytes::{Encoding, ZBytes};
use ::zenoh::query::Query;
use ::zenoh::shm::{GarbageCollect, ZShmMut};
use ::zenoh::{Session, Wait};

use crate::codec::{self, Format};
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::service::Service;
use crate::wire::CreateBatch;

/// First chunk of every key.
pub const KEY_ROOT: &str = "codimad";

/// The key every server answers for discovery: `codimad/*/info`.
pub const DISCOVERY_KEY: &str = "codimad/*/info";

/// How a zenoh session joins the network.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NetConfig {
    /// `peer` (default), `router` or `client`.
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Multicast scouting. Off unless asked: it sends UDP datagrams to
    /// 224.0.0.224, off the loopback interface.
    pub multicast_scouting: bool,
    /// Accept endpoints that are not loopback addresses.
    pub allow_remote: bool,
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            mode: "peer".into(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            allow_remote: false,
        }
    }
}

/// Whether `endpoint` (`tcp/HOST:PORT`, maybe with `#...` options) names a
/// loopback address. Host names other than `localhost` are not loopback.
pub fn is_loopback_endpoint(endpoint: &str) -> bool {
    let Some(addr) = endpoint
        .split(['#', '?'])
        .next()
        .and_then(|e| e.split_once('/'))
        .map(|(_, a)| a)
    else {
        return false;
    };
    let Some((host, _port)) = addr.rsplit_once(':') else {
        return false;
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

impl NetConfig {
    /// A peer listening on `listen` and connecting to `connect`.
    pub fn peer(listen: &[&str], connect: &[&str]) -> Self {
        Self {
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }

    /// A client (no listener) connecting to `connect`.
    pub fn client(connect: &[&str]) -> Self {
        Self {
            mode: "client".into(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }

    /// The zenoh config: only the endpoints given, multicast scouting as set.
    ///
    /// Refuses endpoints that are not `tcp/...`, and non-loopback endpoints
    /// unless [`NetConfig::allow_remote`] is set.
    pub fn to_zenoh(&self) -> Result<::zenoh::Config, String> {
        if !["peer", "router", "client"].contains(&self.mode.as_str()) {
            return Err(format!(
                "zenoh mode `{}` is not one of peer, router, client",
                self.mode
            ));
        }
        if self.mode == "client" && self.connect.is_empty() {
            return Err("a zenoh client needs at least one endpoint to connect to".into());
        }
        for e in self.listen.iter().chain(&self.connect) {
            if !e.starts_with("tcp/") {
                return Err(format!(
                    "zenoh endpoint `{e}` is not supported: use tcp/HOST:PORT (only TCP is built in)"
                ));
            }
            if !self.allow_remote && !is_loopback_endpoint(e) {
                return Err(format!(
                    "zenoh endpoint `{e}` is not a loopback address; pass the allow-remote option to use it"
                ));
            }
        }
        let mut c = ::zenoh::Config::default();
        let json = |v: &Vec<String>| serde_json::to_string(v).expect("strings serialize");
        let set = |c: &mut ::zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| format!("zenoh config `{k}` = {v}: {e}"))
        };
        set(&mut c, "mode", format!("\"{}\"", self.mode))?;
        set(&mut c, "listen/endpoints", json(&self.listen))?;
        set(&mut c, "connect/endpoints", json(&self.connect))?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        // Keep retrying a connect endpoint that is not up yet (a server
        // started just before or after its peer).
        set(&mut c, "connect/timeout_ms", "-1".into())?;
        set(&mut c, "connect/exit_on_failure", "false".into())?;
        // No administration space to answer for; no timestamps needed.
        set(&mut c, "adminspace/enabled", "false".into())?;
        // Expert tuning: `CODIMAD_ZENOH_CONFIG="key=json5;key=json5"` sets
        // any other zenoh config key (docs/protocol.md). Endpoints and
        // scouting stay as checked above.
        if let Ok(extra) = std::env::var("CODIMAD_ZENOH_CONFIG") {
            for kv in extra.split(';').filter(|kv| !kv.trim().is_empty()) {
                let (k, v) = kv
                    .split_once('=')
                    .ok_or_else(|| format!("CODIMAD_ZENOH_CONFIG: `{kv}` is not key=value"))?;
                let k = k.trim();
                if k.starts_with("listen") || k.starts_with("connect") || k.starts_with("scouting")
                {
                    return Err(format!(
                        "CODIMAD_ZENOH_CONFIG may not set `{k}` (endpoints and scouting have their own options)"
                    ));
                }
                set(&mut c, k, v.trim().to_string())?;
            }
        }
        Ok(c)
    }
}

/// Replaces a port 0 in a `tcp/127.0.0.1:0` endpoint by a free port (zenoh
/// does not tell loopback locators back), so the caller knows the address.
fn pick_port(endpoint: &str) -> Result<String, String> {
    let Some(addr) = endpoint.strip_prefix("tcp/") else {
        return Ok(endpoint.to_string());
    };
    let (addr, opts) = match addr.split_once('#') {
        Some((a, o)) => (a, format!("#{o}")),
        None => (addr, String::new()),
    };
    match addr.parse::<std::net::SocketAddr>() {
        Ok(sa) if sa.port() == 0 => {
            let l = std::net::TcpListener::bind(sa)
                .map_err(|e| format!("no free port on {}: {e}", sa.ip()))?;
            let port = l.local_addr().map_err(|e| e.to_string())?.port();
            Ok(format!(
                "tcp/{}{opts}",
                std::net::SocketAddr::new(sa.ip(), port)
            ))
        }
        _ => Ok(endpoint.to_string()),
    }
}

/// Opens a zenoh session with `net`; also returns its first listening
/// endpoint, with the real port where `net` asked for port 0.
pub async fn open(net: &NetConfig) -> Result<(Session, Option<String>), String> {
    let mut net = net.clone();
    net.listen = net
        .listen
        .iter()
        .map(|e| pick_port(e))
        .collect::<Result<_, _>>()?;
    let config = net.to_zenoh()?;
    let session = match ::zenoh::open(config.clone()).await {
        Err(e) if is_shared_memory_error(&e.to_string()) => {
            shared_memory_off_warning(&e.to_string());
            ::zenoh::open(without_shared_memory(config)?).await
        }
        r => r,
    }
    .map_err(|e| format!("cannot open the zenoh session: {e}"))?;
    Ok((session, net.listen.first().cloned()))
}

/// Whether opening a session failed in zenoh's shared memory: it locks its
/// segments in memory (`mlock`), which a small locked-memory limit (`ulimit
/// -l`, 64 KiB in some containers) or a full `/dev/shm` refuses.
pub fn is_shared_memory_error(message: &str) -> bool {
    message.to_ascii_lowercase().contains("shm")
}

/// `config` with zenoh's shared memory off: bodies then cross the socket
/// on one host too (correct, slower at large M).
pub fn without_shared_memory(mut config: ::zenoh::Config) -> Result<::zenoh::Config, String> {
    config
        .insert_json5("transport/shared_memory/enabled", "false")
        .map_err(|e| format!("cannot turn zenoh's shared memory off: {e}"))?;
    Ok(config)
}

/// Says, once per session, that shared memory was turned off and why.
pub fn shared_memory_off_warning(error: &str) {
    tracing::warn!(
        "zenoh shared memory is unavailable here ({error}); opening the session without it \
         (raise `ulimit -l` or free /dev/shm to get it back, see docs/protocol.md)"
    );
}

/// The per-query options carried in the attachment.
#[derive(Debug, Default, serde::Deserialize, serde::Serialize)]
pub struct QueryOptions {
    /// The bearer token.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// The reply's media type; the request's when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accept: Option<String>,
}

/// The body format named by a zenoh encoding; no encoding, or zenoh's
/// default `zenoh/bytes`, means safetensors, as a missing `Content-Type`.
pub fn format_of(encoding: Option<&Encoding>) -> ApiResult<Format> {
    match encoding {
        None => Ok(Format::Safetensors),
        Some(e) if *e == Encoding::ZENOH_BYTES || *e == Encoding::default() => {
            Ok(Format::Safetensors)
        }
        Some(e) => Format::from_content_type(Some(&e.to_string())),
    }
}

/// The zenoh encoding of a body format.
pub fn encoding_of(fmt: Format) -> Encoding {
    match fmt {
        Format::Json => Encoding::APPLICATION_JSON,
        Format::Safetensors => Encoding::APPLICATION_OCTET_STREAM,
    }
}

/// Checks a server id: it becomes a key chunk, so 1–64 of `[A-Za-z0-9_-]`.
pub fn check_server_id(id: &str) -> Result<(), String> {
    if id.is_empty()
        || id.len() > 64
        || !id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        return Err(format!(
            "server id `{id}` must be 1 to 64 characters of A-Z, a-z, 0-9, `_`, `-`"
        ));
    }
    Ok(())
}

pub use crate::service::INLINE_AGENTS;

/// What the queryable shares.
#[derive(Clone)]
pub struct ZenohState {
    service: Service,
    token: Option<Arc<str>>,
    inline_agents: usize,
    #[cfg(feature = "http")]
    metrics: Option<Arc<crate::http::metrics::Metrics>>,
}

impl ZenohState {
    /// State over a service, with no token.
    pub fn new(service: Service) -> Self {
        Self {
            service,
            token: None,
            inline_agents: INLINE_AGENTS,
            #[cfg(feature = "http")]
            metrics: None,
        }
    }

    /// Steps and resets of batches with at most `agents` robots in all
    /// (envs × robots) are answered on zenoh's receiving thread; larger ones
    /// on the worker pool. 0 sends every step and reset to the pool.
    pub fn with_inline_agents(mut self, agents: usize) -> Self {
        self.inline_agents = agents;
        self
    }

    /// Whether a query on `key` is cheap enough to answer on zenoh's thread.
    fn answers_inline(&self, key: &str) -> bool {
        match route(self.service.server_id(), key) {
            Err(_) | Ok(Route::Info | Route::Tasks) => true,
            Ok(Route::Create) => false,
            Ok(Route::Session(id, op)) => match op {
                "step" | "reset" => self.service.cheap_call(id, self.inline_agents),
                // `info` reads under the session's lock: never wait for a
                // step in progress here.
                "info" => self.service.cheap_call(id, usize::MAX),
                // `close` takes the session table's lock only.
                _ => true,
            },
        }
    }

    /// Counts every query in the HTTP server's `/metrics` (route
    /// `zenoh:<key pattern>`, method `QUERY`, the HTTP status of the answer).
    #[cfg(feature = "http")]
    pub fn with_metrics(mut self, metrics: Arc<crate::http::metrics::Metrics>) -> Self {
        self.metrics = Some(metrics);
        self
    }

    /// Requires the token in every query's attachment.
    pub fn with_token(mut self, token: Option<String>) -> Self {
        self.token = token.filter(|t| !t.is_empty()).map(Arc::from);
        self
    }
}

/// One decoded route.
enum Route<'a> {
    Info,
    Tasks,
    Create,
    Session(&'a str, &'a str),
}

fn route<'a>(server_id: &str, key: &'a str) -> ApiResult<Route<'a>> {
    let not_found = || {
        ApiError::new(
            ErrorCode::NotFound,
            format!("no such key `{key}` (see docs/protocol.md, zenoh key space)"),
        )
    };
    let rest = key
        .strip_prefix(KEY_ROOT)
        .and_then(|r| r.strip_prefix('/'))
        .ok_or_else(not_found)?;
    let (id, rest) = rest.split_once('/').ok_or_else(not_found)?;
    if id == "*" || id == "**" {
        // Discovery: the one wildcard route.
        return if rest == "info" {
            Ok(Route::Info)
        } else {
            Err(not_found())
        };
    }
    if id != server_id {
        return Err(not_found());
    }
    let parts: Vec<&str> = rest.split('/').collect();
    match parts.as_slice() {
        ["info"] => Ok(Route::Info),
        ["tasks"] => Ok(Route::Tasks),
        ["create"] => Ok(Route::Create),
        ["sessions", sid, op] if !sid.contains('*') => Ok(Route::Session(sid, op)),
        _ => Err(not_found()),
    }
}

fn json_reply<T: serde::Serialize>(v: &T) -> ApiResult<(Format, ZBytes)> {
    serde_json::to_vec(v)
        .map(|b| (Format::Json, b.into()))
        .map_err(|e| ApiError::new(ErrorCode::Internal, e.to_string()))
}

/// Bodies at least this large are written into zenoh shared memory.
pub const SHM_MIN_BYTES: usize = 64 * 1024;

/// A shared-memory buffer of `len` bytes from the session's provider (the
/// one zenoh itself uses for large messages, `transport/shared_memory` in
/// its config), for a body large enough to be worth it. A peer on the same
/// host then reads the body where the server wrote it, and zenoh sends only
/// a descriptor; a remote peer gets the bytes over the network as usual.
/// `None` (the body goes in a `Vec`) when the body is small, shared memory
/// is off or not ready yet, or the pool is full.
fn shm_buffer(session: &Session, len: usize) -> Option<ZShmMut> {
    if len < SHM_MIN_BYTES {
        return None;
    }
    let provider = session.get_shm_provider().into_option()?;
    // The provider's default alignment (it refuses an 8-byte layout). Its
    // allocator has handed out 8-byte aligned chunks here, so the reader
    // copies the observations with one memcpy; at any other address
    // `codec::pull_f32` reads them value by value, with the same result.
    provider
        .alloc(len)
        .with_policy::<GarbageCollect>()
        .wait()
        .ok()
}

fn into_zbytes(body: codec::Body<ZShmMut>) -> ZBytes {
    match body {
        codec::Body::Vec(v) => v.into(),
        codec::Body::Buf(b) => b.into(),
    }
}

/// Answers one query: the reply key (concrete) and body, or an error.
fn answer(
    state: &ZenohState,
    session: &Session,
    query: &Query,
) -> ApiResult<(String, Format, ZBytes)> {
    let svc = &state.service;
    let key = query.key_expr().as_str().to_owned();
    let opts: QueryOptions = match query.attachment() {
        None => QueryOptions::default(),
        Some(a) => serde_json::from_slice(&a.to_bytes()).map_err(|e| {
            ApiError::bad_request(format!(
                "the query attachment must be a JSON object {{\"token\", \"accept\"}}: {e}"
            ))
        })?,
    };
    if let Some(token) = &state.token {
        let given = opts.token.as_deref().unwrap_or("");
        if !crate::service::same_secret(given.as_bytes(), token.as_bytes()) {
            return Err(ApiError::new(
                ErrorCode::Unauthorized,
                "missing or wrong token (send it in the query attachment {\"token\": ...})",
            ));
        }
    }
    let body: Vec<u8> = query
        .payload()
        .map(|p| p.to_bytes().into_owned())
        .unwrap_or_default();
    if body.len() > svc.limits().max_body_bytes {
        return Err(ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!(
                "the query payload is {} bytes; this server accepts at most {}",
                body.len(),
                svc.limits().max_body_bytes
            ),
        ));
    }
    let req_fmt = format_of(query.encoding())?;
    let resp_fmt = Format::for_response(opts.accept.as_deref(), req_fmt);
    let prefix = format!("{KEY_ROOT}/{}", svc.server_id());
    match route(svc.server_id(), &key)? {
        Route::Info => {
            let (f, b) = json_reply(&svc.info())?;
            Ok((format!("{prefix}/info"), f, b))
        }
        Route::Tasks => {
            let (f, b) = json_reply(&serde_json::json!({ "tasks": svc.tasks() }))?;
            Ok((key, f, b))
        }
        Route::Create => {
            if query
                .encoding()
                .is_some_and(|e| *e != Encoding::APPLICATION_JSON)
            {
                return Err(ApiError::new(
                    ErrorCode::UnsupportedMediaType,
                    "create takes a JSON body (encoding application/json)",
                ));
            }
            let req: CreateBatch = serde_json::from_slice(&body)
                .map_err(|e| ApiError::bad_request(format!("malformed create request: {e}")))?;
            let info = svc.create(req)?;
            tracing::info!(session = %info.session_id, task = %info.task, envs = info.num_envs, "session created (zenoh)");
            let (f, b) = json_reply(&info)?;
            Ok((key, f, b))
        }
        Route::Session(id, op) => {
            let id = id.to_owned();
            let out = match op {
                "info" => json_reply(&svc.batch_info(&id)?)?,
                "close" => {
                    svc.close(&id)?;
                    tracing::info!(session = %id, "session closed (zenoh)");
                    json_reply(&serde_json::json!({}))?
                }
                "reset" => {
                    let req = codec::decode_reset_request(req_fmt, &body)?;
                    let body = svc.reset(&id, &req, |env| {
                        codec::encode_reset_response_in(env, resp_fmt, |len| {
                            shm_buffer(session, len)
                        })
                    })?;
                    (resp_fmt, into_zbytes(body))
                }
                "step" => {
                    let (m, n) = svc.dims(&id)?;
                    let actions = codec::decode_step_request(req_fmt, &body, m, n)?;
                    let body = svc.step(&id, &actions, |env| {
                        codec::encode_step_response_in(env, resp_fmt, |len| {
                            shm_buffer(session, len)
                        })
                    })?;
                    (resp_fmt, into_zbytes(body))
                }
                _ => {
                    return Err(ApiError::new(
                        ErrorCode::NotFound,
                        format!("no such key `{key}`: a session answers info, reset, step, close"),
                    ))
                }
            };
            Ok((key, out.0, out.1))
        }
    }
}

fn handle(state: &ZenohState, session: &Session, query: Query) {
    let t0 = Instant::now();
    let result = answer(state, session, &query);
    reply(state, query, result, t0);
}

/// Sends the answer to `query` (counted in the metrics), begun at `t0`.
fn reply(
    state: &ZenohState,
    query: Query,
    mut result: ApiResult<(String, Format, ZBytes)>,
    t0: Instant,
) {
    let limit = state.service.limits().request_timeout;
    if t0.elapsed() > limit {
        // As over HTTP: the work is done, but the client was promised an
        // answer within the limit.
        result = Err(ApiError::new(
            ErrorCode::Timeout,
            format!("the request took longer than {} ms", limit.as_millis()),
        ));
    }
    #[cfg(feature = "http")]
    if let Some(m) = &state.metrics {
        let label = match route(state.service.server_id(), query.key_expr().as_str()) {
            Ok(Route::Info) => "zenoh:info",
            Ok(Route::Tasks) => "zenoh:tasks",
            Ok(Route::Create) => "zenoh:create",
            Ok(Route::Session(_, "step")) => "zenoh:sessions/{id}/step",
            Ok(Route::Session(_, "reset")) => "zenoh:sessions/{id}/reset",
            Ok(Route::Session(_, "info")) => "zenoh:sessions/{id}/info",
            Ok(Route::Session(_, "close")) => "zenoh:sessions/{id}/close",
            _ => "zenoh:unmatched",
        };
        let status = match &result {
            Ok(_) => 200,
            Err(e) => {
                m.error(e.code.as_str());
                e.code.http_status()
            }
        };
        m.request(label, "QUERY", status);
        if label == "zenoh:sessions/{id}/step" && status == 200 {
            m.step_latency(t0.elapsed());
        }
    }
    let sent = match result {
        Ok((key, fmt, bytes)) => query
            .reply(key, bytes)
            .encoding(encoding_of(fmt))
            .express(true)
            .wait(),
        Err(e) => {
            let e = if e.code == ErrorCode::Internal {
                tracing::error!(message = %e.message, "internal error");
                ApiError::new(
                    ErrorCode::Internal,
                    "internal server error (see the server log)",
                )
            } else {
                tracing::debug!(key = %query.key_expr(), code = e.code.as_str(), "error answer");
                e
            };
            query
                .reply_err(e.to_json())
                .encoding(Encoding::APPLICATION_JSON)
                .wait()
        }
    };
    if let Err(e) = sent {
        tracing::warn!(key = %query.key_expr(), "could not send the zenoh reply: {e}");
    }
    // Dropping the query sends the final message of the reply.
}

/// Worker threads answering queries: enough that a slow step of one session
/// does not hold up the others.
fn worker_count() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .clamp(2, 8)
        * 2
}

/// Most queries waiting for a worker; past it a query is refused with
/// `limit_exceeded` instead of queueing without bound.
pub const POOL_QUEUE: usize = 1024;

fn worker(
    queries: &flume::Receiver<Query>,
    state: &ZenohState,
    session: &Session,
    stop: &AtomicBool,
) {
    loop {
        match queries.recv_timeout(Duration::from_millis(50)) {
            Ok(query) => handle(state, session, query),
            // Stopped, and the queue is drained: every query got its answer.
            Err(flume::RecvTimeoutError::Timeout) if stop.load(Ordering::Relaxed) => break,
            Err(flume::RecvTimeoutError::Timeout) => {}
            Err(flume::RecvTimeoutError::Disconnected) => break, // the queryable is gone
        }
    }
}

/// Routes a query: answered here on zenoh's thread when cheap, else queued
/// for the workers (refused when the queue is full; answered here when no
/// worker is left).
fn dispatch(state: &ZenohState, session: &Session, to_pool: &flume::Sender<Query>, query: Query) {
    if state.answers_inline(query.key_expr().as_str()) {
        return handle(state, session, query);
    }
    match to_pool.try_send(query) {
        Ok(()) => {}
        Err(flume::TrySendError::Full(query)) => {
            let e = ApiError::new(
                ErrorCode::LimitExceeded,
                format!("the server has {POOL_QUEUE} queries waiting for a worker; retry later"),
            );
            reply(state, query, Err(e), Instant::now());
        }
        Err(flume::TrySendError::Disconnected(query)) => handle(state, session, query),
    }
}

/// Serves `state` on the open zenoh `session` until `shutdown` completes.
/// Idle sessions are evicted in the background. On shutdown the queryable
/// goes first, then the workers answer what is still queued and stop.
pub async fn serve(
    session: &Session,
    state: ZenohState,
    shutdown: impl Future<Output = ()> + Send,
) -> ::zenoh::Result<()> {
    let key = format!("{KEY_ROOT}/{}/**", state.service.server_id());
    let (to_pool, from_zenoh) = flume::bounded::<Query>(POOL_QUEUE);
    let stop = Arc::new(AtomicBool::new(false));
    let mut workers = Vec::new();
    for i in 0..worker_count() {
        let (q, st, zs, stop) = (
            from_zenoh.clone(),
            state.clone(),
            session.clone(),
            stop.clone(),
        );
        workers.push(
            std::thread::Builder::new()
                .name(format!("codimad-zenoh-{i}"))
                .spawn(move || worker(&q, &st, &zs, &stop))?,
        );
    }
    drop(from_zenoh);
    let (st, zs) = (state.clone(), session.clone());
    let queryable = session
        .declare_queryable(&key)
        .callback(move |query| dispatch(&st, &zs, &to_pool, query))
        .await?;
    tracing::info!(%key, zid = %session.zid(), "zenoh queryable declared");
    let evictor = tokio::spawn(crate::service::evict_idle_forever(state.service.clone()));
    shutdown.await;
    evictor.abort();
    // No new queries after this; the workers drain the queue, then stop.
    let undeclared = queryable.undeclare().await;
    stop.store(true, Ordering::Relaxed);
    let joined = tokio::task::spawn_blocking(move || {
        for w in workers {
            if w.join().is_err() {
                tracing::error!("a zenoh worker thread panicked");
            }
        }
    })
    .await;
    if let Err(e) = joined {
        tracing::error!("joining the zenoh workers: {e}");
    }
    undeclared
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_cheap_queries_are_answered_on_zenohs_thread() {
        use crate::service::Limits;
        use codimad_sim::TaskKind;
        let svc = Service::with_server_id(Limits::default(), "s1".into());
        let small = svc.create(CreateBatch::new(TaskKind::Coverage, 2)).unwrap();
        let large = svc.create(CreateBatch::new(TaskKind::Coverage, 6)).unwrap();
        let st = ZenohState::new(svc.clone());
        let key = |s: &str, op: &str| format!("codimad/s1/sessions/{s}/{op}");
        // 2 envs x 3 robots = 6 <= 16; 6 x 3 = 18 > 16.
        assert!(st.answers_inline(&key(&small.session_id, "step")));
        assert!(st.answers_inline(&key(&small.session_id, "reset")));
        assert!(!st.answers_inline(&key(&large.session_id, "step")));
        assert!(!st.answers_inline(&key(&large.session_id, "reset")));
        assert!(st.answers_inline(&key(&large.session_id, "info")));
        assert!(st.answers_inline(&key(&large.session_id, "close")));
        assert!(!st.answers_inline("codimad/s1/create"));
        for cheap in [
            "codimad/s1/info",
            "codimad/s1/tasks",
            "codimad/*/info",
            "codimad/s1/nope",
        ] {
            assert!(st.answers_inline(cheap), "{cheap}");
        }
        // An unknown session's step is an error answer.
        assert!(st.answers_inline(&key("nope", "step")));
        // While a call holds the session, its step and info wait on the pool.
        svc.inspect(&small.session_id, |_| {
            assert!(!st.answers_inline(&key(&small.session_id, "step")));
            assert!(!st.answers_inline(&key(&small.session_id, "info")));
            assert!(st.answers_inline(&key(&small.session_id, "close")));
        })
        .unwrap();
        // The threshold is a setting; 0 sends every step to the pool.
        let none = ZenohState::new(svc.clone()).with_inline_agents(0);
        assert!(!none.answers_inline(&key(&small.session_id, "step")));
        let all = ZenohState::new(svc).with_inline_agents(18);
        assert!(all.answers_inline(&key(&large.session_id, "step")));
    }

    #[test]
    fn loopback_endpoints() {
        assert!(is_loopback_endpoint("tcp/127.0.0.1:7447"));
        assert!(is_loopback_endpoint("tcp/127.5.0.1:1"));
        assert!(is_loopback_endpoint("tcp/[::1]:7447"));
        assert!(is_loopback_endpoint("tcp/localhost:7447"));
        assert!(is_loopback_endpoint("tcp/127.0.0.1:7447#iface=lo"));
        assert!(!is_loopback_endpoint("tcp/0.0.0.0:7447"));
        assert!(!is_loopback_endpoint("tcp/[::]:7447"));
        assert!(!is_loopback_endpoint("tcp/192.168.1.2:7447"));
        assert!(!is_loopback_endpoint("tcp/example.org:7447"));
        assert!(!is_loopback_endpoint("nonsense"));
    }

    #[test]
    fn configs_refuse_what_leaves_loopback() {
        let ok = NetConfig::peer(&["tcp/127.0.0.1:0"], &[]);
        let c = ok.to_zenoh().unwrap();
        let text = format!("{c}");
        assert!(text.contains("127.0.0.1"), "{text}");
        assert!(NetConfig::peer(&["tcp/0.0.0.0:7447"], &[])
            .to_zenoh()
            .is_err());
        assert!(NetConfig::peer(&["udp/127.0.0.1:7447"], &[])
            .to_zenoh()
            .is_err());
        assert!(NetConfig::client(&[]).to_zenoh().is_err());
        let remote = NetConfig {
            allow_remote: true,
            ..NetConfig::peer(&["tcp/0.0.0.0:7447"], &[])
        };
        assert!(remote.to_zenoh().is_ok());
        let bad_mode = NetConfig {
            mode: "hub".into(),
            ..NetConfig::default()
        };
        assert!(bad_mode.to_zenoh().is_err());
    }

    #[test]
    fn routes_parse() {
        assert!(matches!(route("s1", "codimad/s1/info"), Ok(Route::Info)));
        assert!(matches!(route("s1", "codimad/*/info"), Ok(Route::Info)));
        assert!(matches!(route("s1", "codimad/s1/tasks"), Ok(Route::Tasks)));
        assert!(matches!(
            route("s1", "codimad/s1/create"),
            Ok(Route::Create)
        ));
        assert!(matches!(
            route("s1", "codimad/s1/sessions/abc/step"),
            Ok(Route::Session("abc", "step"))
        ));
        for bad in [
            "codimad/s2/info",
            "codimad/*/tasks",
            "codimad/s1/sessions/*/step",
            "codimad/s1/sessions/abc",
            "other/s1/info",
            "codimad/s1",
        ] {
            let e = route("s1", bad).err().unwrap();
            assert_eq!(e.code, ErrorCode::NotFound, "{bad}");
        }
    }

    #[test]
    fn server_ids() {
        assert!(check_server_id("lab-a_01").is_ok());
        for bad in ["", "a/b", "a*", "x".repeat(65).as_str()] {
            assert!(check_server_id(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn encodings_name_formats() {
        assert_eq!(format_of(None).unwrap(), Format::Safetensors);
        assert_eq!(
            format_of(Some(&Encoding::ZENOH_BYTES)).unwrap(),
            Format::Safetensors
        );
        for f in [Format::Json, Format::Safetensors] {
            assert_eq!(format_of(Some(&encoding_of(f))).unwrap(), f);
        }
        let e = format_of(Some(&Encoding::TEXT_PLAIN)).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnsupportedMediaType);
    }
}
