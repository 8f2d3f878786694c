//! The transport-agnostic environment service: sessions, each owning one
//! `VecEnv`, behind the operations every transport exposes.
//!
//! Nothing here knows about HTTP or async: a transport decodes a request,
//! calls [`Service::handle`] (in [`crate::handler`]), and encodes the answer (or
//! the [`ApiError`]).

use std::collections::{HashMap, VecDeque};
use std::hash::{BuildHasher, Hasher};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant};

use codimad_sim::{EnvConfig, StudentForm, TaskKind, VecEnv, View};

use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::metrics::Metrics;
use codimad_proto::robot_io::{RobotIoInfo, RobotIoRequest};

use crate::wire::{
    BatchInfo, BoxSpace, CreateBatch, LimitsInfo, ObsEncoding, ResetRequest, ServerInfo, TaskInfo,
    ViewSpec, PROTOCOL_VERSION,
};

/// Server limits; every one is checked before any work is done.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Limits {
    /// Most envs in one batch (default 1024; the simulation allows 4096).
    pub max_envs_per_batch: usize,
    /// Most live sessions (default 64).
    pub max_sessions: usize,
    /// Largest request body in bytes (default 16 MiB; a step of 1024 envs of
    /// 8 robots is 64 KiB).
    pub max_body_bytes: usize,
    /// A session unused this long is closed (default 10 minutes).
    pub idle_ttl: Duration,
    /// A request running longer fails with `timeout` (default 30 s).
    pub request_timeout: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_envs_per_batch: 1024,
            max_sessions: 64,
            max_body_bytes: 16 << 20,
            idle_ttl: Duration::from_secs(600),
            request_timeout: Duration::from_secs(30),
        }
    }
}

/// Default of the transports' inline threshold ([`Service::cheap_call`]):
/// batches of at most this many robots in all step much faster than a
/// thread hand-off costs (figures in docs/benchmarks.md, "Transports").
pub const INLINE_AGENTS: usize = 16;

/// How many closed session ids are remembered (so that using one says
/// `session_closed` rather than `unknown_session`).
const CLOSED_MEMORY: usize = 4096;

struct Session {
    env: VecEnv,
    info: BatchInfo,
    last_used: Instant,
}

struct Closed {
    order: VecDeque<String>,
    why: HashMap<String, &'static str>,
}

/// Starts robot-I/O sessions ([`crate::Op::RobotIo`]): the transport whose
/// pub/sub carries their frames installs one ([`Service::set_robot_io_host`];
/// zenoh's is `crate::robot_io::ZenohRobotIo`).
pub trait RobotIoHost: Send + Sync {
    /// Creates the session on `svc` and starts driving it.
    fn start(&self, svc: &Service, req: RobotIoRequest) -> ApiResult<RobotIoInfo>;
}

struct Inner {
    limits: Limits,
    robot_io: RwLock<Option<Arc<dyn RobotIoHost>>>,
    metrics: Metrics,
    server_id: String,
    started: Instant,
    counter: AtomicU64,
    sessions: RwLock<HashMap<String, Arc<Mutex<Session>>>>,
    closed: Mutex<Closed>,
}

/// The environment service. Cheap to clone (an `Arc`); safe to share
/// between threads. Sessions are isolated: each has its own `VecEnv` and
/// its own lock, so one session's step never waits for another's.
#[derive(Clone)]
pub struct Service {
    inner: Arc<Inner>,
    /// The bearer token every request must carry ([`Service::authorize`]).
    token: Option<Arc<str>>,
}

/// A random 64-bit value from the standard library's randomly keyed hasher
/// (no `rand` dependency needed for ids).
fn random_u64(salt: u64) -> u64 {
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(salt);
    h.finish()
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The guarded maps stay consistent even if a holder panicked: every
    // update is a single insert or remove.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Default for Service {
    fn default() -> Self {
        Self::new(Limits::default())
    }
}

impl Service {
    /// A service with no sessions.
    pub fn new(limits: Limits) -> Self {
        Self::with_server_id(limits, format!("{:016x}", random_u64(0)))
    }

    /// A service with no sessions and a chosen id (it names the server's
    /// zenoh keys, `codimad/<server-id>/...`).
    pub fn with_server_id(limits: Limits, server_id: String) -> Self {
        Self {
            token: None,
            inner: Arc::new(Inner {
                limits,
                robot_io: RwLock::new(None),
                metrics: Metrics::default(),
                server_id,
                started: Instant::now(),
                counter: AtomicU64::new(0),
                sessions: RwLock::new(HashMap::new()),
                closed: Mutex::new(Closed {
                    order: VecDeque::new(),
                    why: HashMap::new(),
                }),
            }),
        }
    }

    /// Requires `token` with every request, on every transport (`None` or
    /// empty: no token).
    pub fn with_token(mut self, token: Option<String>) -> Self {
        self.token = token.filter(|t| !t.is_empty()).map(Arc::from);
        self
    }

    /// The token requests must carry, if one is set.
    pub fn token(&self) -> Option<&str> {
        self.token.as_deref()
    }

    /// Installs (or, with `None`, removes) the host of robot-I/O sessions.
    pub fn set_robot_io_host(&self, host: Option<Arc<dyn RobotIoHost>>) {
        *self
            .inner
            .robot_io
            .write()
            .unwrap_or_else(|p| p.into_inner()) = host;
    }

    /// Starts a robot-I/O session on the installed host.
    pub fn start_robot_io(&self, req: RobotIoRequest) -> ApiResult<RobotIoInfo> {
        let host = self
            .inner
            .robot_io
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        match host {
            Some(h) => h.start(self, req),
            None => Err(ApiError::new(
                ErrorCode::NotFound,
                "robot-I/O sessions need the server's zenoh transport (their frames are zenoh publications): serve with --zenoh",
            )),
        }
    }

    /// The request counters of every transport (`/metrics`).
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.inner.limits
    }

    /// This server's random id.
    pub fn server_id(&self) -> &str {
        &self.inner.server_id
    }

    /// Live sessions.
    pub fn session_count(&self) -> usize {
        self.read_sessions().len()
    }

    fn read_sessions(
        &self,
    ) -> std::sync::RwLockReadGuard<'_, HashMap<String, Arc<Mutex<Session>>>> {
        self.inner
            .sessions
            .read()
            .unwrap_or_else(|p| p.into_inner())
    }

    fn write_sessions(
        &self,
    ) -> std::sync::RwLockWriteGuard<'_, HashMap<String, Arc<Mutex<Session>>>> {
        self.inner
            .sessions
            .write()
            .unwrap_or_else(|p| p.into_inner())
    }

    /// What `GET /v1/info` answers.
    pub fn info(&self) -> ServerInfo {
        let l = &self.inner.limits;
        ServerInfo {
            name: "codimad".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            protocol: PROTOCOL_VERSION,
            server_id: self.inner.server_id.clone(),
            tasks: TaskKind::ALL.iter().map(|k| k.name().to_string()).collect(),
            sessions: self.session_count(),
            uptime_s: self.inner.started.elapsed().as_secs(),
            limits: LimitsInfo {
                max_envs_per_batch: l.max_envs_per_batch,
                max_sessions: l.max_sessions,
                max_body_bytes: l.max_body_bytes,
                idle_ttl_s: l.idle_ttl.as_secs(),
                request_timeout_s: l.request_timeout.as_secs(),
            },
            formats: vec![
                crate::codec::SAFETENSORS_MEDIA_TYPE.into(),
                crate::codec::JSON_MEDIA_TYPE.into(),
            ],
        }
    }

    /// The served tasks with their default spaces and configs.
    pub fn tasks(&self) -> Vec<TaskInfo> {
        TaskKind::ALL
            .iter()
            .map(|&k| {
                let cfg = EnvConfig::new(k);
                let n = cfg.common.n_robots;
                let s = codimad_sim::Env::state_dim(&cfg);
                TaskInfo {
                    name: k.name().into(),
                    metric: k.metric_name().into(),
                    action_space: BoxSpace::velocity(cfg.common.max_speed, vec![2]),
                    views: View::ALL
                        .iter()
                        .map(|&v| {
                            let mut spec = ViewSpec::new(v, 1, n, s);
                            spec.shape.remove(0);
                            spec
                        })
                        .collect(),
                    default_config: cfg,
                }
            })
            .collect()
    }

    /// Creates a session holding a new batch, reset with seeds `seed + i`.
    pub fn create(&self, req: CreateBatch) -> ApiResult<BatchInfo> {
        let limits = &self.inner.limits;
        if req.num_envs == 0 || req.num_envs > limits.max_envs_per_batch {
            return Err(ApiError::new(
                ErrorCode::LimitExceeded,
                format!(
                    "num_envs must be in 1..={} on this server, got {}",
                    limits.max_envs_per_batch, req.num_envs
                ),
            ));
        }
        let batch_cfg = req.batch_config()?;
        // Make room first: an expired session must not block a new one.
        self.evict_idle();
        if self.session_count() >= limits.max_sessions {
            return Err(ApiError::new(
                ErrorCode::TooManySessions,
                format!(
                    "this server holds its maximum of {} sessions: close one first",
                    limits.max_sessions
                ),
            ));
        }
        // A packed session's student view is rendered straight into bits
        // where that is exact (the wire is the same either way).
        let form = if req.obs_encoding == ObsEncoding::Packed
            && codimad_sim::Env::student_bits_exact(&batch_cfg.env)
        {
            StudentForm::Bits
        } else {
            StudentForm::F32
        };
        let env = VecEnv::with_student_form(batch_cfg, form)?;
        let c = self.inner.counter.fetch_add(1, Ordering::Relaxed);
        let id = format!("{:016x}{:04x}", random_u64(c), c & 0xffff);
        let mut info = BatchInfo::of(id.clone(), &env);
        info.obs_encoding = req.obs_encoding;
        let mut sessions = self.write_sessions();
        // Checked again under the write lock: two creates may race.
        if sessions.len() >= limits.max_sessions {
            return Err(ApiError::new(
                ErrorCode::TooManySessions,
                format!(
                    "this server holds its maximum of {} sessions: close one first",
                    limits.max_sessions
                ),
            ));
        }
        sessions.insert(
            id,
            Arc::new(Mutex::new(Session {
                env,
                info: info.clone(),
                last_used: Instant::now(),
            })),
        );
        Ok(info)
    }

    fn session(&self, id: &str) -> ApiResult<Arc<Mutex<Session>>> {
        if let Some(s) = self.read_sessions().get(id) {
            return Ok(s.clone());
        }
        if let Some(why) = lock(&self.inner.closed).why.get(id) {
            return Err(ApiError::new(
                ErrorCode::SessionClosed,
                format!("session `{id}` was {why}"),
            ));
        }
        Err(ApiError::new(
            ErrorCode::UnknownSession,
            format!("no session `{id}` on this server"),
        ))
    }

    /// Runs `f` on a session's batch under its lock, refreshing its idle clock.
    fn with_session<R>(
        &self,
        id: &str,
        f: impl FnOnce(&mut Session) -> ApiResult<R>,
    ) -> ApiResult<R> {
        let s = self.session(id)?;
        let mut guard = s.lock().map_err(|_| {
            ApiError::new(
                ErrorCode::Internal,
                format!("session `{id}` is broken by an earlier failure: close it"),
            )
        })?;
        guard.last_used = Instant::now();
        let r = f(&mut guard);
        guard.last_used = Instant::now();
        r
    }

    /// The description of a session.
    pub fn batch_info(&self, id: &str) -> ApiResult<BatchInfo> {
        self.with_session(id, |s| Ok(s.info.clone()))
    }

    /// Resets envs of a session, then lets `encode` read the batch (still
    /// under the session's lock, so no other request can change it).
    pub fn reset<R>(
        &self,
        id: &str,
        req: &ResetRequest,
        encode: impl FnOnce(&VecEnv) -> ApiResult<R>,
    ) -> ApiResult<R> {
        self.with_session(id, |s| {
            s.env.reset(req.seeds.as_deref(), req.mask.as_deref())?;
            encode(&s.env)
        })
    }

    /// Steps a session with `[M, N, 2]` actions, then lets `encode` read the
    /// batch. A refused step changes nothing.
    pub fn step<R>(
        &self,
        id: &str,
        actions: &[f32],
        encode: impl FnOnce(&VecEnv) -> ApiResult<R>,
    ) -> ApiResult<R> {
        self.with_session(id, |s| {
            s.env.step(actions)?;
            encode(&s.env)
        })
    }

    /// Runs `f` on a session's batch for reading only (the live viewer):
    /// it waits for a step in progress, never steps or resets, and does not
    /// refresh the idle clock, so watching a session does not keep it alive.
    pub fn inspect<R>(&self, id: &str, f: impl FnOnce(&VecEnv) -> R) -> ApiResult<R> {
        let s = self.session(id)?;
        let guard = s.lock().map_err(|_| {
            ApiError::new(
                ErrorCode::Internal,
                format!("session `{id}` is broken by an earlier failure: close it"),
            )
        })?;
        Ok(f(&guard.env))
    }

    /// The descriptions of every live session, ordered by id.
    pub fn sessions(&self) -> Vec<BatchInfo> {
        let all: Vec<Arc<Mutex<Session>>> = self.read_sessions().values().cloned().collect();
        let mut out: Vec<BatchInfo> = all.iter().map(|s| lock(s).info.clone()).collect();
        out.sort_by(|a, b| a.session_id.cmp(&b.session_id));
        out
    }

    /// `(M, N)` of a session, to check an action array's shape while decoding.
    pub fn dims(&self, id: &str) -> ApiResult<(usize, usize)> {
        self.with_session(id, |s| Ok((s.info.num_envs, s.info.n_robots)))
    }

    /// How session `id`'s grid views travel in safetensors bodies.
    pub fn obs_encoding(&self, id: &str) -> ApiResult<ObsEncoding> {
        self.with_session(id, |s| Ok(s.info.obs_encoding))
    }

    /// Whether a step or reset of session `id` is cheap enough to run on a
    /// transport's own I/O thread rather than be handed to a worker (a hand-off
    /// costs two thread wake-ups, see docs/benchmarks.md): a batch of at most
    /// `max_agents` robots in all (envs × robots) that no other call holds
    /// right now, or an id that fails (the answer is an error). Never waits.
    /// The lock is let go before the call takes it again: should another
    /// call take it in between, the wait is one call on the same small batch.
    pub fn cheap_call(&self, id: &str, max_agents: usize) -> bool {
        let Ok(s) = self.session(id) else {
            return true;
        };
        // Busy, or broken by an earlier failure: not here.
        let agents = s.try_lock().map(|g| g.info.num_envs * g.info.n_robots);
        agents.is_ok_and(|a| a <= max_agents)
    }

    /// Closes a session; its id then answers `session_closed`.
    pub fn close(&self, id: &str) -> ApiResult<()> {
        let removed = self.write_sessions().remove(id);
        match removed {
            Some(_) => {
                self.remember_closed(id, "closed by the client");
                Ok(())
            }
            None => self.session(id).map(|_| ()),
        }
    }

    fn remember_closed(&self, id: &str, why: &'static str) {
        let mut c = lock(&self.inner.closed);
        if c.why.insert(id.to_string(), why).is_none() {
            c.order.push_back(id.to_string());
        }
        while c.order.len() > CLOSED_MEMORY {
            if let Some(old) = c.order.pop_front() {
                c.why.remove(&old);
            }
        }
    }

    /// Closes every session idle longer than the TTL; returns how many.
    /// Sessions busy right now are never evicted.
    pub fn evict_idle(&self) -> usize {
        let ttl = self.inner.limits.idle_ttl;
        let expired: Vec<String> = self
            .read_sessions()
            .iter()
            .filter(|(_, s)| {
                s.try_lock()
                    .map(|g| g.last_used.elapsed() > ttl)
                    .unwrap_or(false)
            })
            .map(|(id, _)| id.clone())
            .collect();
        let mut n = 0;
        for id in expired {
            let removed = {
                let mut sessions = self.write_sessions();
                // Re-check under the write lock: it may have been used since.
                let still = sessions.get(&id).is_some_and(|s| {
                    s.try_lock()
                        .map(|g| g.last_used.elapsed() > ttl)
                        .unwrap_or(false)
                });
                still && sessions.remove(&id).is_some()
            };
            if removed {
                self.remember_closed(&id, "closed after its idle time-to-live");
                n += 1;
            }
        }
        n
    }
}

/// Closes idle sessions of `svc` every quarter of the idle TTL (between
/// 0.1 s and 60 s), forever: run it as a task next to a transport.
#[cfg(any(feature = "http", feature = "zenoh"))]
pub(crate) async fn evict_idle_forever(svc: Service) {
    let period = (svc.limits().idle_ttl / 4).clamp(
        std::time::Duration::from_millis(100),
        std::time::Duration::from_secs(60),
    );
    let mut tick = tokio::time::interval(period);
    loop {
        tick.tick().await;
        let n = svc.evict_idle();
        if n > 0 {
            tracing::info!(sessions = n, "evicted idle sessions");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> CreateBatch {
        CreateBatch::new(TaskKind::Coverage, 2)
    }

    /// A packed session holds its student view in bits where that is exact
    /// (and in `f32` where it is not, or the session is `f32`).
    #[test]
    fn packed_sessions_render_the_student_view_into_bits() {
        let svc = Service::default();
        let form = |req: CreateBatch| {
            let id = svc.create(req).unwrap().session_id;
            let f = svc.inspect(&id, |e| e.student_form()).unwrap();
            svc.close(&id).unwrap();
            f
        };
        let packed = CreateBatch {
            obs_encoding: ObsEncoding::Packed,
            ..small()
        };
        assert_eq!(form(packed.clone()), StudentForm::Bits);
        assert_eq!(form(small()), StudentForm::F32);
        let coarse = CreateBatch {
            config: serde_json::json!({"common": {"sensing_radius": 120.0}}),
            ..packed
        };
        assert_eq!(form(coarse), StudentForm::F32);
    }

    #[test]
    fn create_step_close() {
        let svc = Service::default();
        let info = svc.create(small()).unwrap();
        assert_eq!(info.views[0].shape, vec![2, 3, 4, 32, 32]);
        let r = svc
            .step(&info.session_id, &[0.0; 12], |e| {
                Ok(e.buffers().reward.clone())
            })
            .unwrap();
        assert_eq!(r.len(), 2);
        svc.close(&info.session_id).unwrap();
        let e = svc
            .step(&info.session_id, &[0.0; 12], |_| Ok(()))
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::SessionClosed);
        let e = svc.step("nope", &[0.0; 12], |_| Ok(())).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnknownSession);
    }

    #[test]
    fn limits_are_enforced() {
        let svc = Service::new(Limits {
            max_sessions: 1,
            max_envs_per_batch: 4,
            ..Limits::default()
        });
        let e = svc
            .create(CreateBatch::new(TaskKind::Pursuit, 5))
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::LimitExceeded);
        svc.create(small()).unwrap();
        let e = svc.create(small()).unwrap_err();
        assert_eq!(e.code, ErrorCode::TooManySessions);
    }

    #[test]
    fn idle_sessions_are_evicted() {
        let svc = Service::new(Limits {
            idle_ttl: Duration::from_millis(1),
            ..Limits::default()
        });
        let id = svc.create(small()).unwrap().session_id;
        std::thread::sleep(Duration::from_millis(10));
        assert_eq!(svc.evict_idle(), 1);
        assert_eq!(svc.session_count(), 0);
        let e = svc.batch_info(&id).unwrap_err();
        assert_eq!(e.code, ErrorCode::SessionClosed);
    }

    #[test]
    fn bad_configs_are_invalid_config() {
        let svc = Service::default();
        let mut r = small();
        r.config = serde_json::json!({"common": {"n_robtos": 2}});
        assert_eq!(svc.create(r).unwrap_err().code, ErrorCode::InvalidConfig);
        let mut r = small();
        r.n_robots = Some(99);
        assert_eq!(svc.create(r).unwrap_err().code, ErrorCode::InvalidConfig);
        let mut r = small();
        r.task = "soccer".into();
        assert_eq!(svc.create(r).unwrap_err().code, ErrorCode::UnknownTask);
    }
}
