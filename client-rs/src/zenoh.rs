//! The zenoh back end: queries to a server's keys `codimad/<server-id>/...`.
//!
//! One zenoh [`Session`] can reach every server on its zenoh network: open
//! it with [`open_session`], list the servers with [`discover`], and make a
//! [`ZenohClient`] per server id. Steps and resets go through a declared
//! querier per batch (its route is resolved once), with consolidation off so
//! the reply is handed over as soon as it arrives.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use codimad_proto::net::{encoding_of, NetConfig};
use codimad_proto::op::{check_server_id, Op, QueryOptions, SessionOp, DISCOVERY_KEY};
use codimad_proto::robot_io::{RobotIoInfo, RobotIoRequest};
use codimad_proto::{
    codec, BatchInfo, CreateBatch, Format, Observation, ResetRequest, ServerInfo, StepOutput,
    TaskInfo,
};
use zenoh::bytes::ZBytes;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::{ConsolidationMode, Querier, QueryTarget, Reply};
use zenoh::{Session, Wait};

use crate::{ClientError, ClientResult, EnvBatch};

/// Longest wait for one reply.
const QUERY_TIMEOUT: Duration = Duration::from_secs(120);

/// Default of [`ZenohClient::with_spin`].
pub const DEFAULT_SPIN: Duration = Duration::from_micros(500);

/// How long a batch polls for its reply before it sleeps, learnt from its
/// last round trip: a batch whose replies come back within `max` polls for
/// up to twice its last round trip (capped at `max`); one with slower
/// replies (a large M) sleeps at once and costs no CPU. Waking a sleeping
/// thread is a large share of a small step (docs/benchmarks.md).
#[derive(Debug)]
struct Spin {
    max: Duration,
    /// The last round trip in nanoseconds; `u64::MAX` before the first.
    last_ns: AtomicU64,
}

impl Spin {
    fn new(max: Duration) -> Self {
        Self {
            max,
            last_ns: AtomicU64::new(u64::MAX),
        }
    }

    fn budget(&self) -> Duration {
        match self.last_ns.load(Ordering::Relaxed) {
            u64::MAX => self.max,
            ns if Duration::from_nanos(ns) < self.max => {
                (Duration::from_nanos(ns) * 2).min(self.max)
            }
            _ => Duration::ZERO,
        }
    }

    /// The next reply on `rx`: polled for the budget, then waited for.
    fn recv(&self, rx: &FifoChannelHandler<Reply>, t0: Instant) -> Option<Reply> {
        let budget = self.budget();
        let reply = loop {
            match rx.try_recv() {
                Ok(Some(r)) => break Some(r),
                Ok(None) if t0.elapsed() < budget => std::hint::spin_loop(),
                // Out of budget, or closed: the blocking call tells which.
                _ => break rx.recv().ok(),
            }
        };
        let ns = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX - 1);
        self.last_ns.store(ns, Ordering::Relaxed);
        reply
    }
}

fn transport(e: impl std::fmt::Display) -> ClientError {
    ClientError::Transport(e.to_string())
}

fn protocol(e: impl std::fmt::Display) -> ClientError {
    ClientError::Protocol(e.to_string())
}

/// Opens a zenoh session (loopback-only unless `net.allow_remote`).
pub fn open_session(net: &NetConfig) -> ClientResult<Session> {
    use codimad_proto::net::{
        is_shared_memory_error, shared_memory_off_warning, without_shared_memory,
    };
    let config = net.to_zenoh().map_err(transport)?;
    match zenoh::open(config.clone()).wait() {
        // Where zenoh cannot lock its shared memory, go without it.
        Err(e) if is_shared_memory_error(&e.to_string()) => {
            shared_memory_off_warning(&e.to_string());
            let config = without_shared_memory(config).map_err(transport)?;
            zenoh::open(config).wait().map_err(transport)
        }
        r => r.map_err(transport),
    }
}

/// The body of a reply, or the server's error.
fn reply_body(reply: Reply) -> ClientResult<ZBytes> {
    match reply.into_result() {
        Ok(sample) => Ok(sample.payload().clone()),
        Err(err) => {
            let bytes = err.payload().to_bytes();
            Err(ClientError::from_error_body(None, &bytes))
        }
    }
}

fn no_reply(key: &str) -> ClientError {
    ClientError::Transport(format!(
        "no zenoh reply for `{key}`: no server answers this key (is it up, on these endpoints, with this server id?)"
    ))
}

/// Every server that answers `codimad/*/info` within `wait`.
pub fn discover(
    session: &Session,
    token: Option<&str>,
    wait: Duration,
) -> ClientResult<Vec<ServerInfo>> {
    let mut get = session
        .get(DISCOVERY_KEY)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(wait);
    if let Some(a) = attachment(token) {
        get = get.attachment(a);
    }
    let rx = get.wait().map_err(transport)?;
    let mut out = Vec::new();
    while let Ok(reply) = rx.recv() {
        let body = reply_body(reply)?;
        out.push(serde_json::from_slice(&body.to_bytes()).map_err(protocol)?);
    }
    out.sort_by(|a: &ServerInfo, b| a.server_id.cmp(&b.server_id));
    Ok(out)
}

fn attachment(token: Option<&str>) -> Option<Vec<u8>> {
    token.map(|t| {
        QueryOptions {
            token: Some(t.to_string()),
            accept: None,
        }
        .to_bytes()
    })
}

/// A connection to one server on a zenoh network.
#[derive(Clone)]
pub struct ZenohClient {
    session: Session,
    server_id: String,
    attachment: Option<Vec<u8>>,
    spin: Duration,
}

impl ZenohClient {
    /// A client of server `server_id` reachable from `session`. Waits up to
    /// `wait` for the server's keys to be routed (a query sent right after a
    /// queryable appears may find no route yet).
    pub fn connect(
        session: Session,
        server_id: &str,
        token: Option<String>,
        wait: Duration,
    ) -> ClientResult<Self> {
        check_server_id(server_id).map_err(transport)?;
        let c = Self {
            session,
            server_id: server_id.to_string(),
            attachment: attachment(token.as_deref()),
            spin: DEFAULT_SPIN,
        };
        let t0 = Instant::now();
        loop {
            match c.info() {
                Ok(_) => return Ok(c),
                Err(ClientError::Transport(_)) if t0.elapsed() < wait => {
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The server id.
    pub fn server_id(&self) -> &str {
        &self.server_id
    }

    /// The zenoh session this client queries through.
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Batches made after this poll for a reply for up to `max` (default
    /// [`DEFAULT_SPIN`]) before they sleep, while their round trips stay
    /// under `max`: on one host, polling saves the wake-up of the client
    /// thread. `Duration::ZERO` turns polling off (every wait sleeps).
    pub fn with_spin(mut self, max: Duration) -> Self {
        self.spin = max;
        self
    }

    fn query(&self, op: &Op, body: Option<(Format, Vec<u8>)>) -> ClientResult<ZBytes> {
        let key = op.key(&self.server_id);
        let mut get = self
            .session
            .get(&key)
            .consolidation(ConsolidationMode::None)
            .timeout(QUERY_TIMEOUT);
        if let Some((fmt, b)) = body {
            get = get.payload(b).encoding(encoding_of(fmt));
        }
        if let Some(a) = &self.attachment {
            get = get.attachment(a.clone());
        }
        let rx = get.wait().map_err(transport)?;
        let reply = rx.recv().map_err(|_| no_reply(&key))?;
        reply_body(reply)
    }

    fn query_json<T: serde::de::DeserializeOwned>(
        &self,
        op: &Op,
        body: Option<Vec<u8>>,
    ) -> ClientResult<T> {
        let bytes = self.query(op, body.map(|b| (Format::Json, b)))?;
        serde_json::from_slice(&bytes.to_bytes()).map_err(protocol)
    }

    /// `info`.
    pub fn info(&self) -> ClientResult<ServerInfo> {
        self.query_json(&Op::Info, None)
    }

    /// `tasks`.
    pub fn tasks(&self) -> ClientResult<Vec<TaskInfo>> {
        #[derive(serde::Deserialize)]
        struct Tasks {
            tasks: Vec<TaskInfo>,
        }
        Ok(self.query_json::<Tasks>(&Op::Tasks, None)?.tasks)
    }

    /// Starts a robot-I/O session (`robot_io`): the server then drives it on
    /// per-robot keys, for one agent process per robot.
    pub fn start_robot_io(&self, req: &RobotIoRequest) -> ClientResult<RobotIoInfo> {
        let body = serde_json::to_vec(req).map_err(protocol)?;
        self.query_json(&Op::RobotIo, Some(body))
    }

    /// A session's description (`sessions/<id>/info`); an error once it is
    /// closed.
    pub fn session_info(&self, session_id: &str) -> ClientResult<BatchInfo> {
        self.query_json(&Op::session(session_id, SessionOp::Info), None)
    }

    /// Creates a session; reset and step bodies then use `format`.
    pub fn create(&self, req: &CreateBatch, format: Format) -> ClientResult<ZenohBatch> {
        let body = serde_json::to_vec(req).map_err(protocol)?;
        let info: BatchInfo = self.query_json(&Op::Create, Some(body))?;
        let querier = |op: SessionOp| -> ClientResult<Querier<'static>> {
            self.session
                .declare_querier(Op::session(&info.session_id, op).key(&self.server_id))
                .consolidation(ConsolidationMode::None)
                .timeout(QUERY_TIMEOUT)
                .express(true)
                .wait()
                .map_err(transport)
        };
        Ok(ZenohBatch {
            reset: querier(SessionOp::Reset)?,
            step: querier(SessionOp::Step)?,
            spin: Spin::new(self.spin),
            client: self.clone(),
            info,
            format,
            closed: false,
        })
    }
}

/// A batch held by a server session, reached over zenoh.
///
/// Dropping it closes the session (best effort); call [`ZenohBatch::close`]
/// to see the answer.
pub struct ZenohBatch {
    client: ZenohClient,
    info: BatchInfo,
    format: Format,
    reset: Querier<'static>,
    step: Querier<'static>,
    spin: Spin,
    closed: bool,
}

impl ZenohBatch {
    /// The session id.
    pub fn session_id(&self) -> &str {
        &self.info.session_id
    }

    /// The server id.
    pub fn server_id(&self) -> &str {
        &self.client.server_id
    }

    /// The body encoding in use.
    pub fn format(&self) -> Format {
        self.format
    }

    /// Closes the session on the server.
    pub fn close(&mut self) -> ClientResult<()> {
        self.closed = true;
        self.client
            .query(&Op::session(&self.info.session_id, SessionOp::Close), None)
            .map(|_| ())
    }

    fn call(&self, q: &Querier<'static>, body: Vec<u8>) -> ClientResult<ZBytes> {
        let mut get = q.get().payload(body).encoding(encoding_of(self.format));
        if let Some(a) = &self.client.attachment {
            get = get.attachment(a.clone());
        }
        let t0 = Instant::now();
        let rx = get.wait().map_err(transport)?;
        let key = q.key_expr().as_str();
        let reply = self.spin.recv(&rx, t0).ok_or_else(|| no_reply(key))?;
        reply_body(reply)
    }
}

impl std::fmt::Debug for ZenohClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohClient")
            .field("server_id", &self.server_id)
            .field("zid", &self.session.zid())
            .field("token", &self.attachment.as_ref().map(|_| "***"))
            .finish()
    }
}

impl std::fmt::Debug for ZenohBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohBatch")
            .field("client", &self.client)
            .field("session_id", &self.info.session_id)
            .field("format", &self.format)
            .field("closed", &self.closed)
            .finish()
    }
}

impl Drop for ZenohBatch {
    fn drop(&mut self) {
        if !self.closed {
            let _ = self.close();
        }
    }
}

impl EnvBatch for ZenohBatch {
    fn spec(&self) -> &BatchInfo {
        &self.info
    }

    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation> {
        let req = ResetRequest {
            seeds: seeds.map(<[u64]>::to_vec),
            mask: mask.map(<[bool]>::to_vec),
        };
        let body = codec::encode_reset_request(self.format, &req)?;
        let bytes = self.call(&self.reset, body)?;
        codec::decode_reset_response(self.format, &bytes.to_bytes())
            .map_err(|e| protocol(e.message))
    }

    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput> {
        let body = codec::encode_step_request(
            self.format,
            actions,
            self.info.num_envs,
            self.info.n_robots,
        )?;
        let bytes = self.call(&self.step, body)?;
        codec::decode_step_response(self.format, &bytes.to_bytes()).map_err(|e| protocol(e.message))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_spin_budget_follows_the_last_round_trip() {
        let us = Duration::from_micros;
        let spin = Spin::new(us(500));
        assert_eq!(spin.budget(), us(500), "before any reply: the cap");
        spin.last_ns.store(200_000, Ordering::Relaxed);
        assert_eq!(spin.budget(), us(400), "twice a fast round trip");
        spin.last_ns.store(300_000, Ordering::Relaxed);
        assert_eq!(spin.budget(), us(500), "never above the cap");
        spin.last_ns.store(5_000_000, Ordering::Relaxed);
        assert_eq!(spin.budget(), Duration::ZERO, "slow replies: sleep at once");
        let off = Spin::new(Duration::ZERO);
        assert_eq!(off.budget(), Duration::ZERO);
        off.last_ns.store(1_000, Ordering::Relaxed);
        assert_eq!(off.budget(), Duration::ZERO);
    }
}
