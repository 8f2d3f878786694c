//! The robot-I/O session mode over zenoh: the server steps one session
//! itself and talks to each robot on that robot's own keys, so that one
//! agent process per robot reads only its observation and writes only its
//! command ([`codimad_proto::robot_io`] has the keys and frames;
//! docs/deploy.md the deployment).
//!
//! A [`ZenohRobotIo`] host is installed on the [`Service`] by the zenoh
//! adapter; [`Service::handle`] starts a session through it
//! ([`crate::Op::RobotIo`]). Each session then runs on its own thread, a
//! [`Driver`]:
//! 1. it waits for every robot's agent to join (its liveliness token);
//! 2. per episode it resets the env with `seed + e`, then per step
//!    publishes each robot's observation, gathers the commands on its
//!    [`Clock`], and steps;
//! 3. it publishes an [`EpisodeReport`] per episode and a [`StatusReport`]
//!    when its state changes; when it stops, an end frame to every robot,
//!    then the final status.
//!
//! The two clocks:
//! - **real time**: ticks every `dt`; a robot whose command for the step
//!   has not arrived by the tick keeps its previous command (zero at an
//!   episode's start) and the miss is counted (`/metrics`, the reports).
//!   A late command still becomes that robot's held command.
//! - **lockstep**: a step waits for all N commands of that step; no command
//!   within the deadline, or an agent that leaves, fails the session with a
//!   `timeout` error naming the robot.
//!
//! Zenoh callbacks only push into the driver's channel: nothing there waits
//! on the network.
//!
//! # Layout
//! - [`ZenohRobotIo`]: the [`RobotIoHost`] that starts drivers.
//! - [`Driver`]: one session's loop; `join`, `episode`, `lockstep`,
//!   `real_time` are its phases.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ::zenoh::pubsub::Publisher;
use ::zenoh::qos::CongestionControl;
use ::zenoh::sample::{Sample, SampleKind};
use ::zenoh::{Session, Wait};
use codimad_proto::robot_io::{
    Clock, CmdFrame, EpisodeReport, Latency, ObsFrame, RobotIoInfo, RobotIoKeys, RobotIoRequest,
    RunState, StatusReport,
};
use codimad_proto::{ApiError, ApiResult, ErrorCode, ResetRequest};
use codimad_sim::{AutoresetMode, EpisodeInfo, VecEnv, View};

use crate::service::{RobotIoHost, Service};

/// Starts robot-I/O sessions on a zenoh session (installed by
/// [`crate::zenoh::serve`]).
pub struct ZenohRobotIo {
    session: Session,
    stop: Arc<AtomicBool>,
    drivers: std::sync::Mutex<Vec<std::thread::JoinHandle<()>>>,
}

impl ZenohRobotIo {
    /// A host publishing on `session`; drivers stop when `stop` is set.
    pub fn new(session: Session, stop: Arc<AtomicBool>) -> Self {
        Self {
            session,
            stop,
            drivers: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// Waits (at most `wait`) for every driver to stop after `stop` was
    /// set: each then has sent its agents the end frame. Call it before
    /// closing the zenoh session.
    pub fn join_drivers(&self, wait: Duration) {
        let handles = std::mem::take(&mut *self.drivers.lock().unwrap_or_else(|p| p.into_inner()));
        let until = Instant::now() + wait;
        for h in handles {
            while !h.is_finished() && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(10));
            }
            if h.is_finished() && h.join().is_err() {
                tracing::error!("a robot-I/O driver panicked");
            }
        }
    }
}

fn zenoh_error(what: &str, e: impl std::fmt::Display) -> ApiError {
    ApiError::new(ErrorCode::Internal, format!("zenoh {what}: {e}"))
}

impl RobotIoHost for ZenohRobotIo {
    fn start(&self, svc: &Service, req: RobotIoRequest) -> ApiResult<RobotIoInfo> {
        req.check()?;
        let mut batch = req.batch.clone();
        batch.views = vec![View::Student];
        batch.autoreset = AutoresetMode::Disabled;
        let info = svc.create(batch)?;
        let keys = RobotIoKeys::new(svc.server_id(), &info.session_id);
        let out = RobotIoInfo {
            server_id: svc.server_id().to_string(),
            session_id: info.session_id.clone(),
            n_robots: info.n_robots,
            clock: req.clock,
            episodes: req.episodes,
            obs_shape: vec![
                View::Student.channels(),
                codimad_sim::GRID,
                codimad_sim::GRID,
            ],
        };
        let driver = Driver::new(
            svc.clone(),
            &self.session,
            keys,
            &info,
            &req,
            self.stop.clone(),
        );
        let driver = match driver {
            Ok(d) => d,
            Err(e) => {
                let _ = svc.close(&info.session_id);
                return Err(e);
            }
        };
        let spawned = std::thread::Builder::new()
            .name(format!("codimad-robot-io-{}", info.session_id))
            .spawn(move || driver.run());
        match spawned {
            Ok(h) => {
                let mut all = self.drivers.lock().unwrap_or_else(|p| p.into_inner());
                all.retain(|h| !h.is_finished());
                all.push(h);
            }
            Err(e) => {
                let _ = svc.close(&info.session_id);
                return Err(ApiError::new(
                    ErrorCode::Internal,
                    format!("cannot start the robot-I/O thread: {e}"),
                ));
            }
        }
        tracing::info!(session = %out.session_id, robots = out.n_robots, clock = ?out.clock, "robot-I/O session started");
        Ok(out)
    }
}

/// What the zenoh callbacks hand the driver.
enum Event {
    /// A command arrived (when).
    Cmd(usize, CmdFrame, Instant),
    /// Robot i's agent joined (true) or left (false).
    Alive(usize, bool),
}

/// One robot-I/O session's loop.
pub struct Driver {
    svc: Service,
    zs: Session,
    sid: String,
    keys: RobotIoKeys,
    n: usize,
    clock: Clock,
    episodes: u64,
    seed: u64,
    join_timeout: Duration,
    max_steps: u64,
    steps: u64,
    stop: Arc<AtomicBool>,
    events: flume::Receiver<Event>,
    obs_pubs: Vec<Publisher<'static>>,
    out_pub: (Publisher<'static>, Publisher<'static>),
    alive: Vec<bool>,
    missed: Vec<u64>,
    latency_ms: Vec<f64>,
    slips: u64,
    done: u64,
    // Kept alive for the session's life (dropping undeclares them).
    _subs: Vec<::zenoh::pubsub::Subscriber<()>>,
}

/// The robot's command frame of a command sample, or why it was dropped.
fn cmd_event(keys: &RobotIoKeys, s: &Sample) -> Option<Event> {
    let at = Instant::now();
    let robot = keys.robot_of(s.key_expr().as_str())?;
    match CmdFrame::decode(&s.payload().to_bytes()) {
        Ok(f) if usize::from(f.robot) == robot => Some(Event::Cmd(robot, f, at)),
        Ok(f) => {
            tracing::warn!(
                robot,
                frame_robot = f.robot,
                "command frame for another robot dropped"
            );
            None
        }
        Err(e) => {
            tracing::warn!(robot, "{e}");
            None
        }
    }
}

impl Driver {
    fn new(
        svc: Service,
        zs: &Session,
        keys: RobotIoKeys,
        info: &codimad_proto::BatchInfo,
        req: &RobotIoRequest,
        stop: Arc<AtomicBool>,
    ) -> ApiResult<Self> {
        let n = info.n_robots;
        let (tx, events) = flume::unbounded();
        // One subscriber per robot on its exact key: an access-control rule
        // written for `robot/<i>/cmd` then matches the declaration.
        let mut subs = Vec::with_capacity(n + 1);
        for i in 0..n {
            let (k2, tx2) = (keys.clone(), tx.clone());
            let sub = zs
                .declare_subscriber(keys.cmd(i))
                .callback(move |s| {
                    if let Some(ev) = cmd_event(&k2, &s) {
                        let _ = tx2.send(ev);
                    }
                })
                .wait()
                .map_err(|e| zenoh_error("command subscriber", e))?;
            subs.push(sub);
        }
        let k3 = keys.clone();
        let alive = zs
            .liveliness()
            .declare_subscriber(keys.all_alive())
            .history(true)
            .callback(move |s| {
                if let Some(r) = k3.robot_of(s.key_expr().as_str()) {
                    let _ = tx.send(Event::Alive(r, s.kind() == SampleKind::Put));
                }
            })
            .wait()
            .map_err(|e| zenoh_error("liveliness subscriber", e))?;
        subs.push(alive);
        let publisher = |key: String, cc: CongestionControl| {
            zs.declare_publisher(key)
                .congestion_control(cc)
                .express(true)
                .wait()
                .map_err(|e| zenoh_error("publisher", e))
        };
        // Real time: a robot whose link is congested loses that frame rather
        // than stall the clock for every robot; lockstep waits anyway.
        let obs_cc = match req.clock {
            Clock::RealTime { .. } => CongestionControl::Drop,
            Clock::Lockstep { .. } => CongestionControl::Block,
        };
        let obs_pubs = (0..n)
            .map(|i| publisher(keys.obs(i), obs_cc))
            .collect::<ApiResult<_>>()?;
        let block = CongestionControl::Block;
        let out_pub = (
            publisher(keys.episodes(), block)?,
            publisher(keys.status(), block)?,
        );
        Ok(Self {
            svc,
            zs: zs.clone(),
            sid: info.session_id.clone(),
            n,
            clock: req.clock,
            episodes: req.episodes,
            seed: req.batch.seed,
            join_timeout: Duration::from_millis(req.join_timeout_ms),
            max_steps: req.max_steps.unwrap_or(u64::MAX),
            steps: 0,
            stop,
            events,
            obs_pubs,
            out_pub,
            alive: vec![false; n],
            missed: vec![0; n],
            latency_ms: Vec::new(),
            slips: 0,
            done: 0,
            keys,
            _subs: subs,
        })
    }

    /// Runs the session to its end or first error, then tells every robot
    /// and closes the service session.
    fn run(mut self) {
        self.status(RunState::Joining, None);
        let result = self.join().and_then(|()| {
            self.status(RunState::Running, None);
            for e in 0..self.episodes {
                if !self.episode(e)? {
                    break;
                }
            }
            Ok(())
        });
        // The agents are told first: whoever sees the final status knows
        // every agent has its end frame.
        for i in 0..self.n {
            let end = ObsFrame::end(i as u16, self.n as u16, self.done as u32, 0);
            let _ = self
                .zs
                .put(self.keys.obs(i), end.encode())
                .congestion_control(CongestionControl::Block)
                .wait();
        }
        match result {
            Ok(()) => self.status(RunState::Ended, None),
            Err(e) => {
                tracing::warn!(session = %self.sid, "robot-I/O session failed: {e}");
                self.status(RunState::Failed, Some(e));
            }
        }
        let _ = self.svc.close(&self.sid);
        tracing::info!(session = %self.sid, episodes = self.done, "robot-I/O session over");
    }

    fn stopped(&self) -> ApiResult<()> {
        if self.stop.load(Ordering::Relaxed) {
            return Err(ApiError::new(
                ErrorCode::Timeout,
                "the server is shutting down",
            ));
        }
        Ok(())
    }

    fn publish_json<T: serde::Serialize>(&self, p: &Publisher<'static>, v: &T) {
        match serde_json::to_vec(v) {
            Ok(b) => {
                if let Err(e) = p.put(b).wait() {
                    tracing::warn!(session = %self.sid, "cannot publish a report: {e}");
                }
            }
            Err(e) => tracing::error!("encoding a report: {e}"),
        }
    }

    fn status(&self, state: RunState, error: Option<ApiError>) {
        let r = StatusReport {
            state,
            episodes_done: self.done,
            missed: self.missed.clone(),
            latency: Latency::of(&self.latency_ms),
            clock_slips: self.slips,
            error,
        };
        self.publish_json(&self.out_pub.1, &r);
    }

    /// Applies a liveliness change; whether the robot's agent is alive.
    fn set_alive(&mut self, robot: usize, alive: bool) -> bool {
        if let Some(a) = self.alive.get_mut(robot) {
            if *a != alive {
                tracing::info!(session = %self.sid, robot, alive, "agent liveliness");
            }
            *a = alive;
        }
        alive
    }

    /// Waits until every robot's agent is alive.
    fn join(&mut self) -> ApiResult<()> {
        let until = Instant::now() + self.join_timeout;
        while !self.alive.iter().all(|&a| a) {
            self.stopped()?;
            self.keep_alive()?;
            match self
                .events
                .recv_deadline(until.min(Instant::now() + Duration::from_millis(200)))
            {
                Ok(Event::Alive(r, a)) => {
                    self.set_alive(r, a);
                }
                Ok(Event::Cmd(..)) => {}
                Err(flume::RecvTimeoutError::Timeout) if Instant::now() < until => {}
                Err(_) => {
                    let missing: Vec<usize> = (0..self.n).filter(|&i| !self.alive[i]).collect();
                    return Err(ApiError::new(
                        ErrorCode::Timeout,
                        format!(
                            "the agents of robots {missing:?} did not join within {} ms (each agent declares `{}`)",
                            self.join_timeout.as_millis(),
                            self.keys.alive(missing.first().copied().unwrap_or(0))
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Touches the service session (so that a long wait does not let it
    /// be evicted as idle); fails once it was closed.
    fn keep_alive(&self) -> ApiResult<()> {
        self.svc.batch_info(&self.sid).map(|_| ())
    }

    /// Publishes every robot's observation of step `t` of episode `e`; when
    /// each went out.
    fn publish_obs(&self, views: &[f32], e: u64, t: u32) -> ApiResult<Vec<Instant>> {
        let per = views.len() / self.n.max(1);
        let mut sent = Vec::with_capacity(self.n);
        for (i, p) in self.obs_pubs.iter().enumerate() {
            let f = ObsFrame {
                robot: i as u16,
                n_robots: self.n as u16,
                episode: e as u32,
                step: t,
                start: t == 0,
                end: false,
                obs: views[i * per..(i + 1) * per].to_vec(),
            };
            p.put(f.encode())
                .wait()
                .map_err(|err| zenoh_error("observation put", err))?;
            sent.push(Instant::now());
        }
        Ok(sent)
    }

    /// One episode: reset with `seed + e`, step until it ends, report it.
    /// False when the step budget ran out first (the episode is dropped).
    fn episode(&mut self, e: u64) -> ApiResult<bool> {
        let seed = self.seed.wrapping_add(e);
        let reset = ResetRequest {
            seeds: Some(vec![seed]),
            mask: None,
        };
        let mut views = self.svc.reset(&self.sid, &reset, |env| {
            Ok(env.buffers().view(View::Student).to_vec())
        })?;
        let (missed0, lat0) = (self.missed.clone(), self.latency_ms.len());
        let mut held = vec![[0.0f32; 2]; self.n];
        let mut tick = Instant::now();
        let mut t = 0u32;
        let info = loop {
            self.stopped()?;
            if self.steps >= self.max_steps {
                return Ok(false);
            }
            let sent = self.publish_obs(&views, e, t)?;
            match self.clock {
                Clock::Lockstep { deadline_ms } => {
                    self.lockstep(e, t, &sent, Duration::from_millis(deadline_ms), &mut held)?
                }
                Clock::RealTime { dt_ms } => {
                    let dt = Duration::from_millis(dt_ms);
                    tick += dt;
                    // A step that overran its period: the clock slips by a
                    // period instead of firing the late ticks back to back.
                    if tick <= Instant::now() {
                        tick = Instant::now() + dt;
                        self.slips += 1;
                    }
                    self.real_time(e, t, &sent, tick, &mut held);
                }
            }
            let actions: Vec<f32> = held.iter().flatten().copied().collect();
            let (v, fin) = self.svc.step(&self.sid, &actions, |env: &VecEnv| {
                Ok((
                    env.buffers().view(View::Student).to_vec(),
                    env.final_info()[0],
                ))
            })?;
            views = v;
            self.steps += 1;
            if let Some(info) = fin {
                break info;
            }
            t += 1;
        };
        self.done += 1;
        self.report(e, seed, info, &missed0, lat0);
        Ok(true)
    }

    fn report(&self, e: u64, seed: u64, info: EpisodeInfo, missed0: &[u64], lat0: usize) {
        let r = EpisodeReport {
            episode: e,
            seed,
            info,
            missed: self
                .missed
                .iter()
                .zip(missed0)
                .map(|(a, b)| a - b)
                .collect(),
            latency: Latency::of(&self.latency_ms[lat0..]),
        };
        self.publish_json(&self.out_pub.0, &r);
    }

    /// Records a command; whether it answers step `t` of episode `e`.
    fn take_cmd(&mut self, f: &CmdFrame, at: Instant, e: u64, t: u32, sent: &[Instant]) -> bool {
        let current = u64::from(f.episode) == e && f.step == t;
        if let (true, Some(&sent)) = (current, sent.get(usize::from(f.robot))) {
            let ms = at.saturating_duration_since(sent).as_secs_f64() * 1e3;
            self.latency_ms.push(ms);
            self.svc
                .metrics()
                .robot_command(at.saturating_duration_since(sent));
        }
        current
    }

    /// Lockstep: waits for all N commands of step `t` (polling the stop
    /// flag and the session every 200 ms).
    fn lockstep(
        &mut self,
        e: u64,
        t: u32,
        sent: &[Instant],
        deadline: Duration,
        held: &mut [[f32; 2]],
    ) -> ApiResult<()> {
        let left = |r: usize| {
            ApiError::new(
                ErrorCode::Timeout,
                format!("robot {r}'s agent left (its liveliness token is gone) at step {t} of episode {e}: a lockstep session needs all N agents"),
            )
        };
        // One that left after answering the last step.
        if let Some(r) = self.alive.iter().position(|&a| !a) {
            return Err(left(r));
        }
        let until = sent.first().copied().unwrap_or_else(Instant::now) + deadline;
        let mut got = vec![false; self.n];
        while !got.iter().all(|&g| g) {
            self.stopped()?;
            let slice = until.min(Instant::now() + Duration::from_millis(200));
            match self.events.recv_deadline(slice) {
                Ok(Event::Cmd(r, f, at)) => {
                    if self.take_cmd(&f, at, e, t, sent) && r < self.n {
                        held[r] = f.action;
                        got[r] = true;
                    }
                }
                Ok(Event::Alive(r, a)) => {
                    if !self.set_alive(r, a) && r < self.n && !got[r] {
                        return Err(left(r));
                    }
                }
                Err(flume::RecvTimeoutError::Timeout) if Instant::now() < until => {
                    self.keep_alive()?;
                }
                Err(_) => {
                    let missing: Vec<usize> = (0..self.n).filter(|&i| !got[i]).collect();
                    return Err(ApiError::new(
                        ErrorCode::Timeout,
                        format!(
                            "robots {missing:?} sent no command for step {t} of episode {e} within the lockstep deadline of {} ms",
                            deadline.as_millis()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Real time: takes the commands that arrive until `tick`; a robot with
    /// none for step `t` keeps its held command and a miss is counted.
    fn real_time(
        &mut self,
        e: u64,
        t: u32,
        sent: &[Instant],
        tick: Instant,
        held: &mut [[f32; 2]],
    ) {
        let mut got = vec![false; self.n];
        loop {
            match self.events.recv_deadline(tick) {
                Ok(Event::Cmd(r, f, at)) if r < self.n && u64::from(f.episode) == e => {
                    // A late command (an earlier step) is still the newest.
                    if f.step <= t {
                        held[r] = f.action;
                    }
                    got[r] |= self.take_cmd(&f, at, e, t, sent);
                }
                Ok(Event::Cmd(..)) => {}
                Ok(Event::Alive(r, a)) => {
                    self.set_alive(r, a);
                }
                Err(_) => break,
            }
        }
        for (r, g) in got.iter().enumerate() {
            if !g {
                self.missed[r] += 1;
                self.svc.metrics().robot_miss();
            }
        }
    }
}
