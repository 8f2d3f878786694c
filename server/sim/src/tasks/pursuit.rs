//! Pursuit-evasion: pursuers capture one evader that flees by an artificial
//! potential field and is twice as fast.

use rapier2d::prelude::RigidBodyHandle;

use crate::bits::{Canvas, Level};
use crate::config::{CommonConfig, PursuitConfig};
use crate::obs::GridMap;
use crate::physics::Physics;
use crate::tasks::{Ctx, TaskStep};
use crate::Vec2;

/// The evader of one episode.
#[derive(Debug, Clone)]
pub struct Pursuit {
    cfg: PursuitConfig,
    pub(crate) body: RigidBodyHandle,
    pos: Vec2,
    vel: Vec2,
    captured: bool,
    prev_mean_dist: f32,
}

impl Pursuit {
    pub(crate) fn new(
        cfg: &PursuitConfig,
        body: RigidBodyHandle,
        pos: Vec2,
        robot_pos: &[Vec2],
    ) -> Self {
        Self {
            cfg: cfg.clone(),
            body,
            pos,
            vel: Vec2::ZERO,
            captured: false,
            prev_mean_dist: mean_distance(pos, robot_pos),
        }
    }

    /// Evader position.
    pub fn evader(&self) -> Vec2 {
        self.pos
    }

    /// Evader velocity.
    pub fn evader_velocity(&self) -> Vec2 {
        self.vel
    }

    /// Evader disc radius.
    pub fn evader_radius(&self) -> f32 {
        self.cfg.evader_radius
    }

    /// Capture radius r_e.
    pub fn capture_radius(&self) -> f32 {
        self.cfg.capture_radius
    }

    /// Evader top speed.
    pub fn evader_max_speed(&self, common: &CommonConfig) -> f32 {
        common.max_speed * self.cfg.evader_speed_ratio
    }

    /// The APF command: repulsion `k (1/d - 1/R)` along the direction away
    /// from each pursuer within R, and from walls and obstacles within their
    /// range; the speed saturates at `field_saturation`.
    pub(crate) fn evader_command(&self, ctx: &Ctx<'_>) -> Vec2 {
        let c = &self.cfg;
        let p = self.pos;
        let mut f = Vec2::ZERO;
        let rep = |d: f32, range: f32| {
            if d < range {
                1.0 / d.max(0.5) - 1.0 / range
            } else {
                0.0
            }
        };
        for &q in ctx.robot_pos {
            let d = (p - q).length();
            if d > 1e-6 {
                f += (p - q) / d * c.pursuer_gain * rep(d, c.evader_sense_range);
            }
        }
        // Walls and obstacles repel along their normal and, with gain
        // `swirl`, along the tangent that the pursuers' push already favours:
        // the rotational field that lets an APF evader slide along a wall
        // instead of sitting in the local minimum in front of it.
        let l = ctx.arena.size;
        let r = c.wall_range;
        let flee = f;
        let obstacle_field = |n: Vec2, d: f32| {
            let m = c.wall_gain * rep(d, r);
            if m == 0.0 {
                return Vec2::ZERO;
            }
            let t = n.perp();
            let side = if t.dot(flee) >= 0.0 { 1.0 } else { -1.0 };
            n * m + t * side * m * c.swirl
        };
        f += obstacle_field(Vec2::X, p.x) + obstacle_field(-Vec2::X, l - p.x);
        f += obstacle_field(Vec2::Y, p.y) + obstacle_field(-Vec2::Y, l - p.y);
        for o in &ctx.arena.obstacles {
            let q = o.closest_point(p);
            let d = (p - q).length();
            if d > 1e-6 {
                f += obstacle_field((p - q) / d, d);
            }
        }
        let mag = f.length();
        if mag < 1e-9 {
            return Vec2::ZERO;
        }
        let vmax = self.evader_max_speed(ctx.common);
        f / mag * vmax * (mag / c.field_saturation).min(1.0)
    }

    pub(crate) fn pre_step(&mut self, ctx: &Ctx<'_>, phys: &mut Physics) {
        let v = self.evader_command(ctx);
        phys.set_velocity(self.body, v);
    }

    pub(crate) fn step(&mut self, ctx: &Ctx<'_>, phys: &Physics) -> TaskStep {
        self.pos = phys.position(self.body);
        self.vel = phys.velocity(self.body);
        let d = mean_distance(self.pos, ctx.robot_pos);
        let mut reward = self.cfg.shaping_coef * (self.prev_mean_dist - d);
        self.prev_mean_dist = d;
        let rc2 = self.cfg.capture_radius * self.cfg.capture_radius;
        self.captured = ctx
            .robot_pos
            .iter()
            .any(|&q| (q - self.pos).length_squared() <= rc2);
        if self.captured {
            reward += self.cfg.capture_bonus;
        }
        TaskStep {
            reward,
            terminated: self.captured,
        }
    }

    /// Metric: 100 on capture, 0 otherwise (its mean is the capture rate in %).
    pub(crate) fn metric(&self) -> f32 {
        if self.captured {
            100.0
        } else {
            0.0
        }
    }

    pub(crate) fn success(&self) -> bool {
        self.captured
    }

    /// Whether the evader has been captured.
    pub fn captured(&self) -> bool {
        self.captured
    }

    pub(crate) fn render(
        &self,
        map: &GridMap,
        global: bool,
        clip: Option<(Vec2, f32)>,
        out: &mut [f32],
    ) {
        if global {
            if clip.is_some_and(|(c, r)| (self.pos - c).length() > r) {
                return;
            }
            map.stamp_gaussian(out, self.pos, map.cell());
        } else {
            self.render_local(map, clip, out);
        }
    }

    /// The evader's disc on an egocentric map, when it is within the clip
    /// disc (the student's task channel).
    pub(crate) fn render_local<C: Canvas + ?Sized>(
        &self,
        map: &GridMap,
        clip: Option<(Vec2, f32)>,
        out: &mut C,
    ) {
        if clip.is_some_and(|(c, r)| (self.pos - c).length() > r) {
            return;
        }
        map.stamp_disc(out, self.pos, self.cfg.evader_radius, Level::One, None);
    }

    pub(crate) fn state_dim() -> usize {
        4
    }

    pub(crate) fn write_state(&self, common: &CommonConfig, out: &mut [f32]) {
        let l = common.arena_size;
        let v = self.evader_max_speed(common);
        out.copy_from_slice(&[
            self.pos.x / l,
            self.pos.y / l,
            self.vel.x / v,
            self.vel.y / v,
        ]);
    }
}

fn mean_distance(p: Vec2, robots: &[Vec2]) -> f32 {
    robots.iter().map(|&q| (q - p).length()).sum::<f32>() / robots.len().max(1) as f32
}
