//! The robot-I/O session mode: one session whose robots each have their own
//! zenoh keys, so that one process per robot (`codimad agent`) reads only its
//! own observation and writes only its own command (docs/protocol.md,
//! "Robot-I/O sessions"; docs/deploy.md).
//!
//! A robot-I/O session is started by a zenoh query on `codimad/<server-id>/robot_io`
//! ([`crate::Op::RobotIo`]) with a
//! [`RobotIoRequest`] (JSON); the reply is a [`RobotIoInfo`]. From then on
//! the server drives the session itself, on the [`Clock`] the request chose.
//!
//! Keys, under `codimad/<server-id>/sessions/<session-id>/` ([`RobotIoKeys`]):
//!
//! | key               | who writes | payload                                   |
//! |-------------------|------------|-------------------------------------------|
//! | `robot/<i>/obs`   | server     | [`ObsFrame`]: robot i's student view       |
//! | `robot/<i>/cmd`   | agent i    | [`CmdFrame`]: robot i's velocity command   |
//! | `robot/<i>/alive` | agent i    | a liveliness token while the agent runs    |
//! | `episodes`        | server     | one [`EpisodeReport`] (JSON) per episode   |
//! | `status`          | server     | [`StatusReport`] (JSON) at each change     |
//!
//! The frames are small fixed binary layouts (little-endian), not JSON: an
//! observation is 4 × 32 × 32 floats and travels ten times a second per
//! robot.
//!
//! # Layout
//! - [`Clock`], [`RobotIoRequest`], [`RobotIoInfo`]: starting a session.
//! - [`ObsFrame`], [`CmdFrame`], [`FrameError`]: the per-robot frames.
//! - [`EpisodeReport`], [`StatusReport`], [`RunState`], [`Latency`]: what the
//!   server reports.
//! - [`RobotIoKeys`]: the key layout.
//! - [`access_control`]: zenoh's access-control rules that hold each agent
//!   to its own robot's keys.

use serde::{Deserialize, Serialize};

use codimad_sim::EpisodeInfo;

use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::op::KEY_ROOT;
use crate::wire::CreateBatch;

/// How the server steps a robot-I/O session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Clock {
    /// Step every `dt_ms` with each robot's latest command. A robot whose
    /// command for the current step has not arrived by the tick keeps its
    /// previous command (zero before its first), and the miss is counted.
    RealTime {
        /// The control period in milliseconds (10 Hz: 100).
        dt_ms: u64,
    },
    /// Each step waits for all N commands of that step. A robot that sends
    /// none within `deadline_ms`, or whose agent leaves, fails the session
    /// with a `timeout` error. Deterministic: evaluation uses it.
    Lockstep {
        /// The longest wait for one step's commands, in milliseconds.
        deadline_ms: u64,
    },
}

impl Clock {
    /// The real-time clock at 10 Hz.
    pub const TEN_HZ: Clock = Clock::RealTime { dt_ms: 100 };

    /// Checks the clock's numbers.
    pub fn check(&self) -> ApiResult<()> {
        let (name, ms) = match *self {
            Clock::RealTime { dt_ms } => ("dt_ms", dt_ms),
            Clock::Lockstep { deadline_ms } => ("deadline_ms", deadline_ms),
        };
        if !(1..=600_000).contains(&ms) {
            return Err(ApiError::new(
                ErrorCode::InvalidConfig,
                format!("clock {name} must be in 1..=600000 ms, got {ms}"),
            ));
        }
        Ok(())
    }
}

fn default_join_timeout_ms() -> u64 {
    30_000
}

/// The body of a `robot_io` query ([`crate::Op::RobotIo`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotIoRequest {
    /// The batch: one env (`num_envs` must be 1); its `seed` is the first
    /// episode's seed, episode e uses `seed + e`. Its `views` are ignored:
    /// the robots get the student view.
    pub batch: CreateBatch,
    /// How the session is stepped.
    pub clock: Clock,
    /// Episodes to run before the session ends.
    pub episodes: u64,
    /// How long the server waits for every robot's agent to join (its
    /// liveliness token) before the first step, in milliseconds.
    #[serde(default = "default_join_timeout_ms")]
    pub join_timeout_ms: u64,
    /// End the session after this many steps in all, even mid-episode (an
    /// unfinished episode is not reported): a time-boxed run, such as a
    /// benchmark's. None: run the episodes out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<u64>,
}

impl RobotIoRequest {
    /// Checks what can be checked before a session exists.
    pub fn check(&self) -> ApiResult<()> {
        self.clock.check()?;
        if self.batch.num_envs != 1 {
            return Err(ApiError::new(
                ErrorCode::InvalidConfig,
                format!(
                    "a robot-I/O session holds one env (one world of robots), got num_envs = {}",
                    self.batch.num_envs
                ),
            ));
        }
        if !(1..=3_600_000).contains(&self.join_timeout_ms) {
            return Err(ApiError::new(
                ErrorCode::InvalidConfig,
                format!(
                    "join_timeout_ms must be in 1..=3600000, got {}",
                    self.join_timeout_ms
                ),
            ));
        }
        if self.max_steps == Some(0) {
            return Err(ApiError::new(
                ErrorCode::InvalidConfig,
                "max_steps must be at least 1 (or left out)",
            ));
        }
        if self.episodes > u64::from(u32::MAX) {
            return Err(ApiError::new(
                ErrorCode::InvalidConfig,
                format!("at most {} episodes, got {}", u32::MAX, self.episodes),
            ));
        }
        if self.episodes == 0 {
            return Err(ApiError::new(
                ErrorCode::InvalidConfig,
                "a robot-I/O session needs at least one episode",
            ));
        }
        Ok(())
    }
}

/// The reply to a [`RobotIoRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotIoInfo {
    /// The server's id.
    pub server_id: String,
    /// The new session's id.
    pub session_id: String,
    /// N: one agent per robot, indices `0..N`.
    pub n_robots: usize,
    /// The clock in force.
    pub clock: Clock,
    /// Episodes the session runs.
    pub episodes: u64,
    /// Shape of one robot's observation in an [`ObsFrame`] (`[4, 32, 32]`).
    pub obs_shape: Vec<usize>,
}

/// Whether the frame starts an episode (the agent resets its history) or
/// ends the session (the agent exits).
const FLAG_START: u16 = 1;
const FLAG_END: u16 = 2;

const OBS_MAGIC: [u8; 4] = *b"CDMO";
const CMD_MAGIC: [u8; 4] = *b"CDMC";
const FRAME_VERSION: u16 = 1;
/// Bytes before the floats of an [`ObsFrame`].
pub const OBS_HEADER: usize = 20;
/// Bytes of a [`CmdFrame`].
pub const CMD_BYTES: usize = 24;

/// A frame that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("bad {what} frame: {why}")]
pub struct FrameError {
    /// `observation` or `command`.
    pub what: &'static str,
    /// What is wrong.
    pub why: String,
}

/// Robot i's observation for one step, as the server publishes it.
///
/// Layout: `b"CDMO"`, `u16` version (1), `u16` flags (1: episode start,
/// 2: session end), `u16` robot, `u16` N, `u32` episode, `u32` step, then
/// the view as `f32`s (none in an end frame).
#[derive(Debug, Clone, PartialEq)]
pub struct ObsFrame {
    /// The robot this frame is for.
    pub robot: u16,
    /// Robots in the session.
    pub n_robots: u16,
    /// Episode index within the session, from 0.
    pub episode: u32,
    /// Step within the episode, from 0.
    pub step: u32,
    /// The first frame of an episode: the agent resets its history.
    pub start: bool,
    /// The session is over: the agent stops (`obs` is empty).
    pub end: bool,
    /// The robot's student view, `[4, 32, 32]` row-major.
    pub obs: Vec<f32>,
}

fn u16_at(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

fn check_head(b: &[u8], what: &'static str, magic: [u8; 4], min: usize) -> Result<(), FrameError> {
    let bad = |why: String| FrameError { what, why };
    if b.len() < min {
        return Err(bad(format!("{} bytes, at least {min} expected", b.len())));
    }
    if b[..4] != magic {
        return Err(bad(format!("magic {:?}, expected {magic:?}", &b[..4])));
    }
    let v = u16_at(b, 4);
    if v != FRAME_VERSION {
        return Err(bad(format!(
            "version {v}, this build reads {FRAME_VERSION}"
        )));
    }
    Ok(())
}

impl ObsFrame {
    /// The frame that tells robot `robot` the session ended.
    pub fn end(robot: u16, n_robots: u16, episode: u32, step: u32) -> Self {
        Self {
            robot,
            n_robots,
            episode,
            step,
            start: false,
            end: true,
            obs: Vec::new(),
        }
    }

    /// The frame's bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(OBS_HEADER + 4 * self.obs.len());
        let flags = (u16::from(self.start) * FLAG_START) | (u16::from(self.end) * FLAG_END);
        b.extend_from_slice(&OBS_MAGIC);
        for v in [FRAME_VERSION, flags, self.robot, self.n_robots] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&self.episode.to_le_bytes());
        b.extend_from_slice(&self.step.to_le_bytes());
        for v in &self.obs {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// Reads a frame.
    pub fn decode(b: &[u8]) -> Result<Self, FrameError> {
        check_head(b, "observation", OBS_MAGIC, OBS_HEADER)?;
        let body = &b[OBS_HEADER..];
        if !body.len().is_multiple_of(4) {
            return Err(FrameError {
                what: "observation",
                why: format!(
                    "{} bytes of floats is not a whole number of f32s",
                    body.len()
                ),
            });
        }
        let flags = u16_at(b, 6);
        Ok(Self {
            robot: u16_at(b, 8),
            n_robots: u16_at(b, 10),
            episode: u32_at(b, 12),
            step: u32_at(b, 16),
            start: flags & FLAG_START != 0,
            end: flags & FLAG_END != 0,
            obs: body
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        })
    }
}

/// Robot i's velocity command for one step, as its agent publishes it.
///
/// Layout: `b"CDMC"`, `u16` version (1), `u16` robot, `u32` episode,
/// `u32` step, `f32` vx, `f32` vy (arena units per second).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CmdFrame {
    /// The robot commanded.
    pub robot: u16,
    /// The episode of the observation it answers.
    pub episode: u32,
    /// The step of the observation it answers.
    pub step: u32,
    /// The command `[vx, vy]`.
    pub action: [f32; 2],
}

impl CmdFrame {
    /// The frame's bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut b = Vec::with_capacity(CMD_BYTES);
        b.extend_from_slice(&CMD_MAGIC);
        b.extend_from_slice(&FRAME_VERSION.to_le_bytes());
        b.extend_from_slice(&self.robot.to_le_bytes());
        b.extend_from_slice(&self.episode.to_le_bytes());
        b.extend_from_slice(&self.step.to_le_bytes());
        for v in self.action {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// Reads a frame (exactly [`CMD_BYTES`] long, finite command).
    pub fn decode(b: &[u8]) -> Result<Self, FrameError> {
        check_head(b, "command", CMD_MAGIC, CMD_BYTES)?;
        let bad = |why: String| FrameError {
            what: "command",
            why,
        };
        if b.len() != CMD_BYTES {
            return Err(bad(format!("{} bytes, expected {CMD_BYTES}", b.len())));
        }
        let f = |at: usize| f32::from_bits(u32_at(b, at));
        let action = [f(16), f(20)];
        if !action.iter().all(|v| v.is_finite()) {
            return Err(bad(format!("command {action:?} is not finite")));
        }
        Ok(Self {
            robot: u16_at(b, 6),
            episode: u32_at(b, 8),
            step: u32_at(b, 12),
            action,
        })
    }
}

/// Percentiles of the observation-to-command latency, in milliseconds: from
/// the server publishing robot i's observation to the server receiving
/// robot i's command for it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Latency {
    /// Commands measured.
    pub count: u64,
    /// Median.
    pub p50_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Largest.
    pub max_ms: f64,
}

impl Latency {
    /// Of a list of latencies in milliseconds (nearest-rank percentiles).
    pub fn of(ms: &[f64]) -> Self {
        if ms.is_empty() {
            return Self::default();
        }
        let mut v = ms.to_vec();
        v.sort_by(f64::total_cmp);
        let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Self {
            count: v.len() as u64,
            p50_ms: rank(0.50),
            p99_ms: rank(0.99),
            max_ms: v[v.len() - 1],
        }
    }
}

/// One finished episode of a robot-I/O session (published on `episodes`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    /// Episode index within the session.
    pub episode: u64,
    /// Its env seed.
    pub seed: u64,
    /// What the simulation reports.
    pub info: EpisodeInfo,
    /// Per robot: steps of this episode at which its command was missing
    /// (real time: it kept its previous command; lockstep: always 0).
    pub missed: Vec<u64>,
    /// Observation-to-command latency over this episode (commands that
    /// arrived for their step).
    pub latency: Latency,
}

/// Where a robot-I/O session is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Waiting for the agents to join.
    Joining,
    /// Stepping.
    Running,
    /// All episodes done.
    Ended,
    /// Stopped by an error (`error` says which).
    Failed,
}

/// The session's state (published on `status` when it changes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReport {
    /// The state.
    pub state: RunState,
    /// Episodes finished so far.
    pub episodes_done: u64,
    /// Per robot: missed commands over the session.
    pub missed: Vec<u64>,
    /// Latency over the session (commands that arrived for their step).
    pub latency: Latency,
    /// Real time: steps that overran their period, after which the clock
    /// slipped by one period rather than run the late ticks back to back.
    #[serde(default)]
    pub clock_slips: u64,
    /// Why the session failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ApiError>,
}

/// The keys of one robot-I/O session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotIoKeys {
    prefix: String,
}

impl RobotIoKeys {
    /// The keys of session `session_id` on server `server_id`.
    pub fn new(server_id: &str, session_id: &str) -> Self {
        Self {
            prefix: format!("{KEY_ROOT}/{server_id}/sessions/{session_id}"),
        }
    }

    /// `.../robot/<i>/obs`.
    pub fn obs(&self, robot: usize) -> String {
        format!("{}/robot/{robot}/obs", self.prefix)
    }

    /// `.../robot/<i>/cmd`.
    pub fn cmd(&self, robot: usize) -> String {
        format!("{}/robot/{robot}/cmd", self.prefix)
    }

    /// `.../robot/<i>/alive`.
    pub fn alive(&self, robot: usize) -> String {
        format!("{}/robot/{robot}/alive", self.prefix)
    }

    /// Every robot's liveliness key, `.../robot/*/alive`.
    pub fn all_alive(&self) -> String {
        format!("{}/robot/*/alive", self.prefix)
    }

    /// `.../episodes`.
    pub fn episodes(&self) -> String {
        format!("{}/episodes", self.prefix)
    }

    /// `.../status`.
    pub fn status(&self) -> String {
        format!("{}/status", self.prefix)
    }

    /// The robot a `.../robot/<i>/...` key names, if it is one of this
    /// session's.
    pub fn robot_of(&self, key: &str) -> Option<usize> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/robot/")?;
        rest.split('/').next()?.parse().ok()
    }
}

/// The user name of robot i's agent in [`access_control`].
pub fn robot_user(robot: usize) -> String {
    format!("robot{robot}")
}

/// The user name of the operator (the launcher, trainers, the viewer's
/// server) in [`access_control`].
pub const OPERATOR_USER: &str = "operator";

/// zenoh's `access_control` section for a robot-I/O deployment of
/// `n_robots` robots, on every server and session: user `robot<i>` may
/// subscribe to `robot/<i>/obs`, publish on `robot/<i>/cmd` and declare its
/// liveliness token `robot/<i>/alive`, and nothing else; user `operator`
/// may do everything. Anything not allowed is denied. The sessions are told
/// apart by the user name they authenticated with (user-password
/// authentication: every peer of one host has the same interface).
pub fn access_control(n_robots: usize) -> serde_json::Value {
    use serde_json::json;
    let key = |i: usize, leaf: &str| format!("{KEY_ROOT}/*/sessions/*/robot/{i}/{leaf}");
    let all = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    let mut rules = vec![json!({"id": "operator_all", "permission": "allow",
        "flows": ["ingress", "egress"], "messages": all, "key_exprs": ["**"]})];
    let mut subjects = vec![json!({"id": OPERATOR_USER, "usernames": [OPERATOR_USER]})];
    let mut policies = vec![json!({"rules": ["operator_all"], "subjects": [OPERATOR_USER]})];
    for i in 0..n_robots {
        let user = robot_user(i);
        // (rule, flow, messages, key): the robot subscribes to its
        // observation and receives it; publishes its command and learns
        // that the server subscribes to it (a declared publisher sends
        // nothing to a key with no known subscriber); holds its token.
        let mine = [
            (
                "obs_sub",
                "ingress",
                vec!["declare_subscriber"],
                key(i, "obs"),
            ),
            ("obs_data", "egress", vec!["put", "delete"], key(i, "obs")),
            ("cmd_put", "ingress", vec!["put"], key(i, "cmd")),
            (
                "cmd_route",
                "egress",
                vec!["declare_subscriber"],
                key(i, "cmd"),
            ),
            (
                "alive",
                "ingress",
                vec!["liveliness_token"],
                key(i, "alive"),
            ),
        ];
        let mut ids = Vec::new();
        for (name, flow, messages, k) in mine {
            let id = format!("{user}_{name}");
            rules.push(json!({"id": id, "permission": "allow", "flows": [flow],
                "messages": messages, "key_exprs": [k]}));
            ids.push(id);
        }
        subjects.push(json!({"id": user, "usernames": [user]}));
        policies.push(json!({"rules": ids, "subjects": [user]}));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_refuse_garbage() {
        let o = ObsFrame {
            robot: 2,
            n_robots: 3,
            episode: 7,
            step: 199,
            start: true,
            end: false,
            obs: vec![0.5, -1.25, 3.0],
        };
        assert_eq!(ObsFrame::decode(&o.encode()).unwrap(), o);
        let e = ObsFrame::end(1, 3, 4, 5);
        assert_eq!(ObsFrame::decode(&e.encode()).unwrap(), e);
        let c = CmdFrame {
            robot: 1,
            episode: 3,
            step: 12,
            action: [1.5, -2.0],
        };
        let cb = c.encode();
        assert_eq!(cb.len(), CMD_BYTES);
        assert_eq!(CmdFrame::decode(&cb).unwrap(), c);
        // Wrong magic, version, length, a NaN command.
        assert!(CmdFrame::decode(&o.encode())
            .unwrap_err()
            .why
            .contains("magic"));
        let mut v2 = cb.clone();
        v2[4] = 2;
        assert!(CmdFrame::decode(&v2).unwrap_err().why.contains("version 2"));
        assert!(CmdFrame::decode(&cb[..20]).is_err());
        let nan = CmdFrame {
            action: [f32::NAN, 0.0],
            ..c
        };
        assert!(CmdFrame::decode(&nan.encode())
            .unwrap_err()
            .why
            .contains("finite"));
        let mut odd = o.encode();
        odd.push(0);
        assert!(ObsFrame::decode(&odd).is_err());
    }

    #[test]
    fn keys_name_one_robot() {
        let k = RobotIoKeys::new("lab", "s1");
        assert_eq!(k.obs(2), "codimad/lab/sessions/s1/robot/2/obs");
        assert_eq!(k.robot_of(&k.cmd(11)), Some(11));
        assert_eq!(k.robot_of("codimad/lab/sessions/s2/robot/1/cmd"), None);
        assert_eq!(crate::Op::RobotIo.key("lab"), "codimad/lab/robot_io");
    }

    #[test]
    fn requests_are_checked() {
        use codimad_sim::TaskKind;
        let mut r = RobotIoRequest {
            batch: CreateBatch::new(TaskKind::Coverage, 1),
            clock: Clock::TEN_HZ,
            episodes: 1,
            join_timeout_ms: 1000,
            max_steps: None,
        };
        assert!(r.check().is_ok());
        r.batch.num_envs = 2;
        assert!(r.check().unwrap_err().message.contains("one env"));
        r.batch.num_envs = 1;
        r.clock = Clock::Lockstep { deadline_ms: 0 };
        assert!(r.check().unwrap_err().message.contains("deadline_ms"));
        r.clock = Clock::TEN_HZ;
        r.join_timeout_ms = 0;
        assert!(r.check().unwrap_err().message.contains("join_timeout_ms"));
        r.join_timeout_ms = 1000;
        r.episodes = 0;
        assert!(r
            .check()
            .unwrap_err()
            .message
            .contains("at least one episode"));
        let json = r#"{"batch": {"task": "pursuit", "num_envs": 1}, "clock": {"kind": "real_time", "dt_ms": 100}, "episodes": 2}"#;
        let parsed: RobotIoRequest = serde_json::from_str(json).unwrap();
        assert_eq!(parsed.clock, Clock::TEN_HZ);
        assert_eq!(parsed.join_timeout_ms, 30_000);
    }

    #[test]
    fn access_control_names_each_robot_once() {
        let acl = access_control(3);
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(acl["subjects"].as_array().unwrap().len(), 4);
        let rules = acl["rules"].as_array().unwrap();
        // Robot 1's rules name only robot 1's keys.
        let r1: Vec<&serde_json::Value> = rules
            .iter()
            .filter(|r| r["id"].as_str().unwrap().starts_with("robot1_"))
            .collect();
        assert_eq!(r1.len(), 5);
        for r in r1 {
            let k = r["key_exprs"][0].as_str().unwrap();
            assert!(k.starts_with("codimad/*/sessions/*/robot/1/"), "{k}");
        }
    }

    #[test]
    fn latency_percentiles() {
        let ms: Vec<f64> = (1..=100).map(f64::from).collect();
        let l = Latency::of(&ms);
        assert_eq!(
            (l.count, l.p50_ms, l.p99_ms, l.max_ms),
            (100, 50.0, 99.0, 100.0)
        );
        assert_eq!(Latency::of(&[]).count, 0);
    }
}
