//! The viewer's frame format: what the page draws of one env at one moment.
//!
//! Live frames are built from a session's `VecEnv` under its lock and sent
//! as JSON; replay files (see [`super::replay`]) hold the same [`Scene`],
//! [`State`] and [`ObsGrids`], so the page has one drawing path for both.
//! The format is documented in `docs/viewer.md`.

use codimad_sim::{Buffers, Env, EpisodeInfo, TaskParams, TaskState, VecEnv, View, ViewSet, CELLS};
use serde::{Deserialize, Serialize};

/// An axis-aligned box: centre and half extents, arena units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rect {
    /// Centre `[x, y]`.
    pub center: [f32; 2],
    /// Half extents `[hx, hy]`.
    pub half: [f32; 2],
}

impl From<codimad_sim::Rect> for Rect {
    fn from(r: codimad_sim::Rect) -> Self {
        Self {
            center: [r.center.x, r.center.y],
            half: [r.half.x, r.half.y],
        }
    }
}

/// The task-specific part of a [`Scene`] (fixed for an episode).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "task", rename_all = "snake_case")]
pub enum TaskScene {
    /// Coverage: the grid of cells to cover.
    Coverage {
        /// Side of a cell.
        cell_size: f32,
        /// Cells per side; cell `(gx, gy)` spans `[gx, gx + 1) * cell_size`.
        side: usize,
        /// A robot covers the cells whose centre lies within this radius.
        coverage_radius: f32,
    },
    /// Pursuit-evasion: the evader's size and the capture distance.
    Pursuit {
        /// Radius of the evader's body.
        evader_radius: f32,
        /// A pursuer this close to the evader's centre captures it.
        capture_radius: f32,
    },
    /// Box pushing: the goal zone.
    Box {
        /// Centre of the goal zone.
        goal: [f32; 2],
        /// Radius of the goal zone.
        goal_radius: f32,
    },
}

/// What stays fixed during an episode: arena, obstacles, sensor ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Task and its fixed objects (`task` is `coverage`, `pursuit` or `box`).
    #[serde(flatten)]
    pub task: TaskScene,
    /// Name of the task metric (`coverage_rate`, `capture_rate`, ...).
    pub metric: String,
    /// Seed of the episode.
    pub seed: u64,
    /// Side L of the square arena `[0, L]^2`.
    pub arena_size: f32,
    /// N.
    pub n_robots: usize,
    /// Radius of a robot's body.
    pub robot_radius: f32,
    /// Radius within which a student sees teammates and the task.
    pub sensing_radius: f32,
    /// LiDAR range r_l (half side of the egocentric grids).
    pub lidar_range: f32,
    /// Speed limit of the commands.
    pub max_speed: f32,
    /// Steps before truncation.
    pub horizon: u32,
    /// Seconds per step.
    pub dt: f32,
    /// Obstacles of this episode.
    pub obstacles: Vec<Rect>,
}

impl Scene {
    /// The scene of `env`'s current episode.
    pub fn of(env: &Env) -> Self {
        let cfg = env.config();
        let c = &cfg.common;
        let task = match (env.task(), &cfg.task) {
            (TaskState::Coverage(cov), TaskParams::Coverage(p)) => TaskScene::Coverage {
                cell_size: p.cell_size,
                side: (c.arena_size / p.cell_size).ceil() as usize,
                coverage_radius: cov.coverage_radius(),
            },
            (TaskState::Pursuit(p), _) => TaskScene::Pursuit {
                evader_radius: p.evader_radius(),
                capture_radius: p.capture_radius(),
            },
            (TaskState::BoxPushing(b), _) => TaskScene::Box {
                goal: [b.goal().x, b.goal().y],
                goal_radius: b.goal_radius(),
            },
            // A coverage state always runs a coverage config.
            (TaskState::Coverage(cov), _) => TaskScene::Coverage {
                cell_size: 5.0,
                side: (c.arena_size / 5.0).ceil() as usize,
                coverage_radius: cov.coverage_radius(),
            },
        };
        Self {
            task,
            metric: cfg.kind().metric_name().to_string(),
            seed: env.seed(),
            arena_size: c.arena_size,
            n_robots: c.n_robots,
            robot_radius: c.robot_radius,
            sensing_radius: c.sensing_radius,
            lidar_range: c.lidar_range,
            max_speed: c.max_speed,
            horizon: c.horizon,
            dt: c.dt,
            obstacles: env.arena().obstacles.iter().map(|&o| o.into()).collect(),
        }
    }
}

/// The task-specific part of a [`State`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "task", rename_all = "snake_case")]
pub enum TaskView {
    /// Coverage: which free cells are still uncovered.
    Coverage {
        /// Bitmap of the uncovered free cells, hexadecimal, most significant
        /// bit first: bit `k = gy * side + gx` (row `gy = 0` at the bottom)
        /// is bit `3 - k % 4` of digit `k / 4`.
        uncovered: String,
    },
    /// Pursuit-evasion: the evader.
    Pursuit {
        /// Evader position.
        evader: [f32; 2],
        /// Evader velocity.
        evader_velocity: [f32; 2],
        /// Whether it has been captured.
        captured: bool,
    },
    /// Box pushing: the box.
    Box {
        /// The box footprint.
        #[serde(rename = "box")]
        box_rect: Rect,
        /// Box velocity.
        box_velocity: [f32; 2],
        /// Robots touching the box.
        touching: usize,
    },
}

/// What changes every step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// Steps taken in the episode.
    pub t: u32,
    /// Team reward of the step that led here (0 at the start of an episode).
    pub reward: f32,
    /// Sum of the rewards so far.
    #[serde(rename = "return")]
    pub episode_return: f32,
    /// The task metric so far (coverage rate in %, or 100/0 for capture and
    /// box success).
    pub metric: f32,
    /// Collision starts so far.
    pub collisions: u32,
    /// Whether the episode has ended.
    pub done: bool,
    /// Robot positions `[[x, y], ...]`.
    pub positions: Vec<[f32; 2]>,
    /// Robot velocities `[[vx, vy], ...]`.
    pub velocities: Vec<[f32; 2]>,
    /// The task's moving parts (`task` repeats the scene's).
    #[serde(flatten)]
    pub task: TaskView,
}

fn xy(v: codimad_sim::Vec2) -> [f32; 2] {
    [v.x, v.y]
}

impl State {
    /// The state of `env`; `reward` is that of the last step (pass 0 right
    /// after a reset).
    pub fn of(env: &Env, reward: f32) -> Self {
        let info = env.episode_info();
        let task = match env.task() {
            TaskState::Coverage(cov) => {
                let cfg = env.config();
                let cs = match &cfg.task {
                    TaskParams::Coverage(p) => p.cell_size,
                    _ => 5.0,
                };
                let side = (cfg.common.arena_size / cs).ceil() as usize;
                let mut bits = vec![0u8; (side * side).div_ceil(4)];
                for gy in 0..side {
                    for gx in 0..side {
                        let c =
                            codimad_sim::Vec2::new((gx as f32 + 0.5) * cs, (gy as f32 + 0.5) * cs);
                        if cov.uncovered_at(c) > 0.0 {
                            let k = gy * side + gx;
                            bits[k / 4] |= 8 >> (k % 4);
                        }
                    }
                }
                TaskView::Coverage {
                    uncovered: bits
                        .iter()
                        .map(|&d| char::from_digit(d as u32, 16).unwrap_or('0'))
                        .collect(),
                }
            }
            TaskState::Pursuit(p) => TaskView::Pursuit {
                evader: xy(p.evader()),
                evader_velocity: xy(p.evader_velocity()),
                captured: p.captured(),
            },
            TaskState::BoxPushing(b) => TaskView::Box {
                box_rect: b.box_rect().into(),
                box_velocity: xy(b.box_velocity()),
                touching: b.touching(),
            },
        };
        Self {
            t: env.t(),
            reward: if env.t() == 0 { 0.0 } else { reward },
            episode_return: info.episode_return,
            metric: info.metric,
            collisions: info.collisions,
            done: env.is_done(),
            positions: env.robot_positions().iter().map(|&p| xy(p)).collect(),
            velocities: env.robot_velocities().iter().map(|&v| xy(v)).collect(),
            task,
        }
    }
}

/// One grid view of some robots, quantised to bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsView {
    /// `oracle_local`, `oracle_global` or `student`.
    pub name: String,
    /// Channels per robot.
    pub channels: usize,
    /// `[lo, hi]` of each channel: byte `q` stands for `lo + q / 255 * (hi - lo)`.
    pub ranges: Vec<[f32; 2]>,
    /// Base64 (standard alphabet, padded) of `[R, C, 32, 32]` bytes, row 0
    /// of each grid at the top (as in `docs/observations.md`).
    pub data: String,
}

/// The grid observations of some robots of one env.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsGrids {
    /// The robots of the rows of every view's data, in order.
    pub robots: Vec<usize>,
    /// One entry per grid view the batch renders, in wire order.
    pub views: Vec<ObsView>,
}

/// Value range of each channel of a grid view (the velocity field lies in
/// (-√2, √2), everything else in [0, 1]).
pub fn channel_ranges(v: View) -> Vec<[f32; 2]> {
    const UNIT: [f32; 2] = [0.0, 1.0];
    const VEL: [f32; 2] = [-1.5, 1.5];
    match v {
        View::OracleLocal => vec![UNIT, VEL],
        View::OracleGlobal => vec![UNIT; 3],
        View::Student => vec![UNIT, VEL, UNIT, UNIT],
        View::State => Vec::new(),
    }
}

/// Quantises `v` in `[lo, hi]` to a byte (clamped; NaN gives 0).
pub fn quantise(v: f32, [lo, hi]: [f32; 2]) -> u8 {
    let q = ((v - lo) / (hi - lo) * 255.0).round();
    if q.is_nan() {
        0
    } else {
        q.clamp(0.0, 255.0) as u8
    }
}

/// Inverse of [`quantise`] (up to `(hi - lo) / 510`).
pub fn dequantise(q: u8, [lo, hi]: [f32; 2]) -> f32 {
    lo + q as f32 / 255.0 * (hi - lo)
}

impl ObsGrids {
    /// The grids of `robots` of env `env` in `buffers` (a batch of `n`
    /// robots per env rendering `views`); views that are not rendered are
    /// left out, so the result may have no view at all.
    pub fn of(buffers: &Buffers, views: ViewSet, env: usize, n: usize, robots: &[usize]) -> Self {
        let mut out = Vec::new();
        for v in views.iter().filter(|v| v.channels() > 0) {
            let buf = buffers.view(v);
            let ch = v.channels();
            let per_robot = ch * CELLS;
            if buf.len() < (env + 1) * n * per_robot {
                continue;
            }
            let ranges = channel_ranges(v);
            let mut bytes = Vec::with_capacity(robots.len() * per_robot);
            for &r in robots.iter().filter(|&&r| r < n) {
                let start = (env * n + r) * per_robot;
                for (k, &x) in buf[start..start + per_robot].iter().enumerate() {
                    bytes.push(quantise(x, ranges[k / CELLS]));
                }
            }
            out.push(ObsView {
                name: v.name().to_string(),
                channels: ch,
                ranges,
                data: base64(&bytes),
            });
        }
        Self {
            robots: robots.iter().copied().filter(|&r| r < n).collect(),
            views: out,
        }
    }
}

/// A live frame of one env of a session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// The session.
    pub session: String,
    /// The env's index in the batch.
    pub env: usize,
    /// M, envs in the batch.
    pub num_envs: usize,
    /// The current episode's fixed part.
    pub scene: Scene,
    /// The current state.
    pub state: State,
    /// The episode that ended in the last step, if one did (with autoreset
    /// `same_step` the state above is then already the next episode's).
    pub last_episode: Option<EpisodeInfo>,
    /// Grid observations of the chosen robot (`null` when not asked for);
    /// empty `views` when the session renders no grid view.
    pub obs: Option<ObsGrids>,
}

impl Frame {
    /// The frame of env `i` of `batch`, with the grids of `robot` if given.
    /// Reads only: nothing in the batch changes.
    pub fn of(session: &str, batch: &VecEnv, i: usize, robot: Option<usize>) -> Self {
        let env = &batch.envs()[i];
        let n = batch.n_robots();
        Self {
            session: session.to_string(),
            env: i,
            num_envs: batch.num_envs(),
            scene: Scene::of(env),
            state: State::of(env, batch.buffers().reward[i]),
            last_episode: batch.final_info()[i],
            obs: robot.map(|r| ObsGrids::of(batch.buffers(), batch.config().views, i, n, &[r])),
        }
    }
}

/// What tells two moments of an env apart: episode seed, step and end flag
/// (the step counter moves on every step and restarts with every episode,
/// whose seed then changes or whose step counter goes back).
pub type Fingerprint = (u64, u32, bool);

/// The [`Fingerprint`] of `env` now.
pub fn fingerprint(env: &Env) -> Fingerprint {
    (env.seed(), env.t(), env.is_done())
}

const B64: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/// Standard padded base64 (what the browser's `atob` reads).
pub fn base64(bytes: &[u8]) -> String {
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let w = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(B64[(w >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// Decodes [`base64`] (for tests and tools); `None` on a malformed input.
pub fn unbase64(s: &str) -> Option<Vec<u8>> {
    let s = s.as_bytes();
    if !s.len().is_multiple_of(4) {
        return None;
    }
    let val = |c: u8| B64.iter().position(|&b| b == c).map(|p| p as u32);
    let mut out = Vec::with_capacity(s.len() / 4 * 3);
    for (q, chunk) in s.chunks(4).enumerate() {
        let last = q == s.len() / 4 - 1;
        let pad = chunk.iter().rev().take_while(|&&c| c == b'=').count();
        if pad > 2 || (pad > 0 && !last) {
            return None;
        }
        let mut w = 0u32;
        for &c in &chunk[..4 - pad] {
            w = w << 6 | val(c)?;
        }
        w <<= 6 * pad as u32;
        let b = [(w >> 16) as u8, (w >> 8) as u8, w as u8];
        out.extend_from_slice(&b[..3 - pad]);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_round_trips() {
        for n in 0..10 {
            let v: Vec<u8> = (0..n).map(|i| (i * 37 + 5) as u8).collect();
            assert_eq!(unbase64(&base64(&v)).unwrap(), v);
        }
        // RFC 4648 test vectors.
        assert_eq!(base64(b"foob"), "Zm9vYg==");
        assert_eq!(base64(b"fooba"), "Zm9vYmE=");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
        assert!(unbase64("Zm9=Yg==").is_none());
    }

    #[test]
    fn quantisation_is_within_half_a_step() {
        for r in [[0.0, 1.0], [-1.5, 1.5]] {
            for k in 0..=100 {
                let v = r[0] + (r[1] - r[0]) * k as f32 / 100.0;
                let back = dequantise(quantise(v, r), r);
                assert!((back - v).abs() <= (r[1] - r[0]) / 510.0 + 1e-6);
            }
        }
        assert_eq!(quantise(f32::NAN, [0.0, 1.0]), 0);
        assert_eq!(quantise(7.0, [0.0, 1.0]), 255);
    }
}
