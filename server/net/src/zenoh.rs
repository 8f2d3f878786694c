//! The zenoh adapter: the same handler, bodies and errors as HTTP
//! ([`Service::handle`]), as one queryable under `codimad/<server-id>/**`.
//! It only turns a query into a [`Call`] and the [`Answer`](crate::handler::Answer) into a reply;
//! the keys are [`Op::key`]'s (crate `codimad-proto`).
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
//! | `robot_io`                 | `RobotIoRequest` JSON      | `RobotIoInfo` JSON |
//!
//! A `robot_io` session is then driven by the server on per-robot keys
//! (publications, not queries: [`crate::robot_io`]).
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
//! `step` of a small batch (at most [`ZenohState::with_inline_agents`] robots in
//! all, default [`INLINE_AGENTS`]: a few tens of microseconds). The rest
//! (`create`, larger steps) go through a channel to a small pool of worker
//! threads, so a long step never holds up zenoh's reception for other
//! sessions. (Replying from the callback is safe: zenoh queues the reply for
//! its sending thread. What must never run there is a `get`, which would wait
//! for a reply that only this thread can deliver.) Replies are sent
//! `express` (not held back for batching). The hand-off to a worker is a
//! large share of a small step's round trip (docs/benchmarks.md).

use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ::zenoh::bytes::{Encoding, ZBytes};
use ::zenoh::query::Query;
use ::zenoh::shm::{GarbageCollect, ZShmMut};
use ::zenoh::{Session, Wait};

use crate::codec::{self, Format};
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::handler::{public, Call};
use crate::op::{Op, QueryOptions, SessionOp};
use crate::service::Service;

pub use crate::op::{check_server_id, DISCOVERY_KEY, KEY_ROOT};
pub use crate::service::INLINE_AGENTS;
pub use codimad_proto::net::{
    encoding_of, format_of, is_loopback_endpoint, is_shared_memory_error, open,
    shared_memory_off_warning, without_shared_memory, NetConfig, NetError, ZenohMode,
};

/// What the queryable shares.
#[derive(Clone)]
pub struct ZenohState {
    service: Service,
    inline_agents: usize,
}

impl ZenohState {
    /// State over a service (its token, limits and metrics apply).
    pub fn new(service: Service) -> Self {
        Self {
            service,
            inline_agents: INLINE_AGENTS,
        }
    }

    /// Steps and resets of batches with at most `agents` robots in all
    /// (envs × robots) are answered on zenoh's receiving thread; larger ones
    /// on the worker pool. 0 sends every step and reset to the pool.
    pub fn with_inline_agents(mut self, agents: usize) -> Self {
        self.inline_agents = agents;
        self
    }

    /// Whether a query on `key` is cheap enough to answer on zenoh's thread
    /// (a key of no operation is an error answer: cheap).
    fn answers_inline(&self, op: &ApiResult<Op>) -> bool {
        match op {
            Ok(op) => self.service.runs_inline(op, self.inline_agents),
            Err(_) => true,
        }
    }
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

/// Answers one query: the reply key (concrete) and body, or an error.
fn answer(
    state: &ZenohState,
    session: &Session,
    query: &Query,
    op: &Op,
) -> ApiResult<(String, Format, ZBytes)> {
    let svc = &state.service;
    let key = query.key_expr().as_str();
    let opts = QueryOptions::parse(query.attachment().map(|a| a.to_bytes()).as_deref())?;
    let body = query.payload().map(|p| p.to_bytes());
    // No encoding, or zenoh's default `zenoh/bytes`: not named (as a
    // missing `Content-Type`).
    let content_type = query
        .encoding()
        .filter(|e| **e != Encoding::ZENOH_BYTES && **e != Encoding::default())
        .map(|e| e.to_string());
    let call = Call {
        op,
        content_type: content_type.as_deref(),
        accept: opts.accept.as_deref(),
        body: body.as_deref().unwrap_or_default(),
        token: opts.token.as_deref(),
    };
    let a = svc.handle(call, |len| shm_buffer(session, len))?;
    // Discovery asks `codimad/*/info`: the reply names this server.
    let reply_key = match op {
        Op::Info => Op::Info.key(svc.server_id()),
        _ => key.to_owned(),
    };
    let bytes = match a.body {
        codec::Body::Vec(v) => v.into(),
        codec::Body::Buf(b) => b.into(),
    };
    Ok((reply_key, a.format, bytes))
}

/// A query with the operation its key asks for, parsed once on arrival.
type Routed = (Query, ApiResult<Op>);

fn handle(state: &ZenohState, session: &Session, (query, op): Routed) {
    let t0 = Instant::now();
    let result = match &op {
        Ok(op) => answer(state, session, &query, op),
        Err(e) => Err(e.clone()),
    };
    reply(state, query, op.ok().as_ref(), result, t0);
}

/// Counts a query in the service's metrics (route `zenoh:<op label>`,
/// method `QUERY`, the HTTP status of the answer).
fn count(
    state: &ZenohState,
    op: Option<&Op>,
    result: &ApiResult<(String, Format, ZBytes)>,
    t0: Instant,
) {
    let m = state.service.metrics();
    let label = op.map_or_else(
        || "zenoh:unmatched".to_string(),
        |op| format!("zenoh:{}", op.label()),
    );
    let status = match result {
        Ok(_) => 200,
        Err(e) => {
            m.error(e.code.as_str());
            e.code.http_status()
        }
    };
    m.request(&label, "QUERY", status);
    let is_step = matches!(
        op,
        Some(Op::Session {
            op: SessionOp::Step,
            ..
        })
    );
    if is_step && status == 200 {
        m.step_latency(t0.elapsed());
    }
}

/// Sends the answer to `query` (counted in the metrics), begun at `t0`.
fn reply(
    state: &ZenohState,
    query: Query,
    op: Option<&Op>,
    mut result: ApiResult<(String, Format, ZBytes)>,
    t0: Instant,
) {
    if let Some(late) = state.service.late(t0) {
        result = Err(late);
    }
    count(state, op, &result, t0);
    let sent = match result {
        Ok((key, fmt, bytes)) => query
            .reply(key, bytes)
            .encoding(encoding_of(fmt))
            .express(true)
            .wait(),
        Err(e) => {
            tracing::debug!(key = %query.key_expr(), code = e.code.as_str(), "error answer");
            query
                .reply_err(public(e).to_json())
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
    queries: &flume::Receiver<Routed>,
    state: &ZenohState,
    session: &Session,
    stop: &AtomicBool,
) {
    loop {
        match queries.recv_timeout(Duration::from_millis(50)) {
            Ok(routed) => handle(state, session, routed),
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
fn dispatch(state: &ZenohState, session: &Session, to_pool: &flume::Sender<Routed>, query: Query) {
    let op = Op::from_key(state.service.server_id(), query.key_expr().as_str());
    if state.answers_inline(&op) {
        return handle(state, session, (query, op));
    }
    match to_pool.try_send((query, op)) {
        Ok(()) => {}
        Err(flume::TrySendError::Full((query, op))) => {
            let e = ApiError::new(
                ErrorCode::LimitExceeded,
                format!("the server has {POOL_QUEUE} queries waiting for a worker; retry later"),
            );
            reply(state, query, op.ok().as_ref(), Err(e), Instant::now());
        }
        Err(flume::TrySendError::Disconnected(routed)) => handle(state, session, routed),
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
    let (to_pool, from_zenoh) = flume::bounded::<Routed>(POOL_QUEUE);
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
    let host = Arc::new(crate::robot_io::ZenohRobotIo::new(
        session.clone(),
        stop.clone(),
    ));
    state.service.set_robot_io_host(Some(host.clone()));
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
    // Robot-I/O drivers stop at their next step and tell their agents.
    stop.store(true, Ordering::Relaxed);
    state.service.set_robot_io_host(None);
    // Each driver stops within a period (real time) or 200 ms (lockstep)
    // and sends its agents the end frame while the session is still open.
    let drivers = host.clone();
    let _ = tokio::task::spawn_blocking(move || drivers.join_drivers(Duration::from_secs(5))).await;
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
        use crate::CreateBatch;
        use codimad_sim::TaskKind;
        let svc = Service::with_server_id(Limits::default(), "s1".into());
        let small = svc.create(CreateBatch::new(TaskKind::Coverage, 2)).unwrap();
        let large = svc.create(CreateBatch::new(TaskKind::Coverage, 6)).unwrap();
        let st = ZenohState::new(svc.clone());
        let key = |s: &str, op: &str| Op::from_key("s1", &format!("codimad/s1/sessions/{s}/{op}"));
        assert!(st.answers_inline(&key(&small.session_id, "step")));
        assert!(!st.answers_inline(&key(&large.session_id, "step")));
        assert!(!st.answers_inline(&Op::from_key("s1", "codimad/s1/create")));
        for cheap in ["codimad/s1/info", "codimad/*/info", "codimad/s1/nope"] {
            assert!(st.answers_inline(&Op::from_key("s1", cheap)), "{cheap}");
        }
        // The threshold is a setting; 0 sends every step to the pool.
        let none = ZenohState::new(svc.clone()).with_inline_agents(0);
        assert!(!none.answers_inline(&key(&small.session_id, "step")));
        let all = ZenohState::new(svc).with_inline_agents(18);
        assert!(all.answers_inline(&key(&large.session_id, "step")));
    }
}
