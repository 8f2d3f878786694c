//! Hand-written teams: a heuristic per task (greedy frontier coverage,
//! encirclement, get-behind-and-push) and a random team. They read the
//! privileged state of an [`Env`] and show that each task is solvable and
//! not trivial (`docs/tasks.md`).

use crate::config::PushNormal;
use crate::env::Env;
use crate::error::{SimError, SimResult};
use crate::rng::SimRng;
use crate::tasks::TaskState;
use crate::Vec2;

/// A team controller: writes `[vx, vy]` for every robot of one env.
pub trait Team: Send {
    /// Fills `out` (2N values) with commands for the current state of `env`.
    fn act(&mut self, env: &Env, out: &mut [f32]);
}

/// Uniform random commands in the disc of radius `max_speed`.
#[derive(Debug, Clone)]
pub struct RandomTeam {
    rng: SimRng,
}

impl RandomTeam {
    /// A random team with its own seed.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: SimRng::new(seed ^ 0x005E_ED0F_7EA4),
        }
    }
}

impl Team for RandomTeam {
    fn act(&mut self, env: &Env, out: &mut [f32]) {
        let vmax = env.config().common.max_speed;
        for a in out.chunks_mut(2) {
            let ang = self.rng.range_f32(0.0, std::f32::consts::TAU);
            let s = vmax * self.rng.unit_f32().sqrt();
            a[0] = s * ang.cos();
            a[1] = s * ang.sin();
        }
    }
}

/// The heuristic team of each task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScriptedTeam {
    clearance: f32,
}

impl ScriptedTeam {
    /// The clearance the team was written with (docs/tasks.md, "The
    /// scripted team's clearance").
    pub const DEFAULT_CLEARANCE: f32 = 0.5;

    /// A team that steers `clearance` units clear of obstacles, walls and
    /// teammates (beyond contact) over its look-ahead; refuses a clearance
    /// that is negative or not finite.
    pub fn new(clearance: f32) -> SimResult<Self> {
        if !(clearance.is_finite() && clearance >= 0.0) {
            return Err(SimError::InvalidConfig {
                field: "scripted.clearance".into(),
                reason: format!("a finite number of units >= 0, not {clearance}"),
            });
        }
        Ok(Self { clearance })
    }

    /// Its clearance, in arena units.
    pub fn clearance(&self) -> f32 {
        self.clearance
    }
}

impl Default for ScriptedTeam {
    fn default() -> Self {
        Self {
            clearance: Self::DEFAULT_CLEARANCE,
        }
    }
}

impl Team for ScriptedTeam {
    fn act(&mut self, env: &Env, out: &mut [f32]) {
        let targets: Vec<(Vec2, f32)> = match env.task() {
            TaskState::Coverage(c) => coverage_targets(env, c),
            TaskState::Pursuit(p) => pursuit_targets(env, p),
            TaskState::BoxPushing(b) => return box_commands(env, b, self.clearance, out),
        };
        let vmax = env.config().common.max_speed;
        for (i, (t, speed)) in targets.into_iter().enumerate() {
            let v = steer(env, i, t, self.clearance) * vmax * speed;
            out[2 * i] = v.x;
            out[2 * i + 1] = v.y;
        }
    }
}

/// Direction from robot `i` toward `target`, turned aside when the straight
/// line would come within `clearance` of an obstacle, a wall or a teammate
/// within a short look-ahead.
fn steer(env: &Env, i: usize, target: Vec2, clearance: f32) -> Vec2 {
    let p = env.robot_positions()[i];
    let to = target - p;
    if to.length() < 1e-3 {
        return Vec2::ZERO;
    }
    let d = to.normalize();
    let r = env.config().common.robot_radius;
    let look = (env.config().common.max_speed * env.config().common.dt * 2.0).min(to.length());
    // Inside a margin wider than the team as written, a look-ahead point
    // that gets no closer to the nearest wall or obstacle is also free, so
    // that a robot near an obstacle steers along or away from it instead of
    // finding no free direction (the default keeps its original rule, bit
    // for bit: docs/tasks.md, "The scripted team's clearance").
    let arena = env.arena();
    let here = (clearance > ScriptedTeam::DEFAULT_CLEARANCE).then(|| arena.free_distance(p));
    let free = |dir: Vec2| {
        (1..=3).all(|k| {
            let q = p + dir * look * k as f32 / 3.0;
            let gap = arena.free_distance(q);
            (gap >= r + clearance || here.is_some_and(|h| gap >= h && gap > r))
                && env.robot_positions().iter().enumerate().all(|(j, &o)| {
                    j == i
                        || (o - q).length() > 2.0 * r + clearance
                        || (o - p).length() < (o - q).length()
                })
        })
    };
    if free(d) {
        return d;
    }
    for k in 1..=6 {
        let ang = k as f32 * std::f32::consts::PI / 12.0;
        // Alternate sides, preferring a fixed handedness per robot so teams split.
        let sign = if i.is_multiple_of(2) { 1.0 } else { -1.0 };
        for s in [sign, -sign] {
            let dir = Vec2::from_angle(s * ang).rotate(d);
            if free(dir) {
                return dir;
            }
        }
    }
    d
}

fn coverage_targets(env: &Env, c: &crate::tasks::Coverage) -> Vec<(Vec2, f32)> {
    let pos = env.robot_positions();
    let cells: Vec<Vec2> = c.uncovered_cells().collect();
    let spread = 2.5 * c.coverage_radius();
    let mut claimed: Vec<Vec2> = Vec::with_capacity(pos.len());
    pos.iter()
        .map(|&p| {
            let best = cells
                .iter()
                .copied()
                .filter(|q| claimed.iter().all(|&t| (t - *q).length() > spread))
                .min_by(|a, b| {
                    (*a - p)
                        .length_squared()
                        .total_cmp(&(*b - p).length_squared())
                })
                .or_else(|| cells.first().copied())
                .unwrap_or(p);
            claimed.push(best);
            (best, 1.0)
        })
        .collect()
}

fn pursuit_targets(env: &Env, p: &crate::tasks::Pursuit) -> Vec<(Vec2, f32)> {
    let e = p.evader();
    let pos = env.robot_positions();
    let n = pos.len();
    // Rank pursuers by their bearing around the evader, then spread the
    // bearings evenly (keeping their mean), and close the ring.
    let ang: Vec<f32> = pos.iter().map(|&q| (q - e).y.atan2((q - e).x)).collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| ang[a].total_cmp(&ang[b]));
    let step = std::f32::consts::TAU / n as f32;
    let (mut sx, mut sy) = (0.0f32, 0.0f32);
    for (k, &i) in order.iter().enumerate() {
        let a = ang[i] - step * k as f32;
        sx += a.cos();
        sy += a.sin();
    }
    let phi = sy.atan2(sx);
    let mut out = vec![(e, 1.0); n];
    for (k, &i) in order.iter().enumerate() {
        let d = (pos[i] - e).length();
        let rho = (0.5 * d).min(30.0);
        let rho = if d < 2.0 * p.capture_radius() {
            0.0
        } else {
            rho
        };
        let a = phi + step * k as f32;
        out[i] = (e + Vec2::new(a.cos(), a.sin()) * rho, 1.0);
    }
    out
}

fn box_commands(env: &Env, b: &crate::tasks::BoxPushing, clearance: f32, out: &mut [f32]) {
    let c = &env.config().common;
    let rect = b.box_rect();
    let bp = rect.center;
    let half = rect.half.x;
    let r = c.robot_radius;
    let to_goal = b.goal() - bp;
    // Push along one axis at a time (the box does not rotate and contacts
    // are frictionless): first x until aligned, then y.
    let align = 0.6 * b.goal_radius();
    let dir = if to_goal.x.abs() > align {
        Vec2::new(to_goal.x.signum(), 0.0)
    } else {
        Vec2::new(0.0, to_goal.y.signum())
    };
    let perp = Vec2::new(-dir.y, dir.x);
    let n = env.robot_positions().len();
    // Lateral slots along the face. When pushes act toward the box centre,
    // an outer slot pushes at an angle, so the slots sit as close together
    // as the robots allow (a 2-unit gap).
    let spread = match b.push_normal() {
        PushNormal::Face | PushNormal::CentreFace => half - 1.0,
        PushNormal::Centre => ((n as f32 - 1.0) * 0.5 * (2.0 * r + 2.0)).min(half - 1.0),
    };
    for (i, &p) in env.robot_positions().iter().enumerate() {
        let lateral = if n == 1 {
            0.0
        } else {
            (i as f32 / (n - 1) as f32 - 0.5) * 2.0 * spread
        };
        let spot = bp - dir * (half + r + 0.3) + perp * lateral;
        let rel = p - bp;
        let err = spot - p;
        // The contact solver lets a pusher sink a little into the moving box.
        let behind = rel.dot(dir) < -half * 0.5;
        // Slow down near a target instead of overshooting it.
        let arrive = |d: f32| (d / (c.max_speed * c.dt)).min(1.0);
        let v = if behind && err.length() < 1.5 {
            // In position: push, while holding the lateral slot.
            (dir + perp * err.dot(perp).clamp(-1.0, 1.0)).normalize_or_zero()
        } else if behind {
            steer(env, i, spot, clearance) * arrive(err.length())
        } else {
            // Go round the side the robot is on, clear of the box.
            let side = if rel.dot(perp) >= 0.0 { 1.0 } else { -1.0 };
            let waypoint = bp + perp * side * (half + 2.0 * r + 3.0) - dir * (half + 2.0 * r);
            steer(env, i, waypoint, clearance)
        };
        out[2 * i] = v.x * c.max_speed;
        out[2 * i + 1] = v.y * c.max_speed;
    }
}
