//! Box pushing: a heavy box with ground friction that one robot cannot move,
//! pushed by the team into a random goal zone.

use rapier2d::prelude::RigidBodyHandle;

use crate::arena::Rect;
use crate::config::{BoxConfig, CommonConfig};
use crate::obs::GridMap;
use crate::physics::Physics;
use crate::tasks::{Ctx, TaskStep};
use crate::Vec2;

/// The box and goal of one episode.
#[derive(Debug, Clone)]
pub struct BoxPushing {
    cfg: BoxConfig,
    pub(crate) body: RigidBodyHandle,
    pos: Vec2,
    vel: Vec2,
    goal: Vec2,
    prev_dist: f32,
    prev_gap: f32,
    success: bool,
    touching: usize,
}

impl BoxPushing {
    pub(crate) fn new(
        cfg: &BoxConfig,
        body: RigidBodyHandle,
        pos: Vec2,
        goal: Vec2,
        robot_pos: &[Vec2],
        robot_radius: f32,
    ) -> Self {
        let rect = Rect {
            center: pos,
            half: Vec2::splat(cfg.box_half),
        };
        Self {
            cfg: cfg.clone(),
            body,
            pos,
            vel: Vec2::ZERO,
            goal,
            prev_dist: (goal - pos).length(),
            prev_gap: mean_gap(&rect, robot_pos, robot_radius),
            success: false,
            touching: 0,
        }
    }

    /// The box as a rectangle.
    pub fn box_rect(&self) -> Rect {
        Rect {
            center: self.pos,
            half: Vec2::splat(self.cfg.box_half),
        }
    }

    /// Box velocity.
    pub fn box_velocity(&self) -> Vec2 {
        self.vel
    }

    /// Goal zone centre.
    pub fn goal(&self) -> Vec2 {
        self.goal
    }

    /// Goal zone radius.
    pub fn goal_radius(&self) -> f32 {
        self.cfg.goal_radius
    }

    /// Robots touching the box after the last step.
    pub fn touching(&self) -> usize {
        self.touching
    }

    /// Quasi-static pushing with Coulomb ground friction. Every robot that
    /// touches the box and whose command points into it pushes with its
    /// command's component along the contact normal; the box moves only if
    /// the summed push exceeds `friction_ratio * max_speed` (so one robot
    /// alone never moves it at the default 1.4), with speed
    /// `box_mobility * (|push| - threshold)`, capped at the fastest pusher.
    /// The box is a kinematic body: rapier moves it and lets it shove robots;
    /// it is stopped (per axis) where it would enter an obstacle or a wall.
    pub(crate) fn drive(&self, ctx: &Ctx<'_>, commands: &[Vec2], phys: &mut Physics, dt: f32) {
        let c = ctx.common;
        let rect = self.box_rect();
        let reach = c.robot_radius + c.contact_tolerance.max(0.5);
        let mut push = Vec2::ZERO;
        let mut fastest = 0.0f32;
        for (&p, &a) in ctx.robot_pos.iter().zip(commands) {
            if rect.distance(p) > reach {
                continue;
            }
            let n = (rect.closest_point(p) - p).normalize_or_zero();
            let s = a.dot(n).max(0.0);
            push += n * s;
            fastest = fastest.max(s);
        }
        let threshold = self.cfg.friction_ratio * c.max_speed;
        let mag = push.length();
        let mut v = if mag > threshold && mag > 0.0 {
            push / mag * (self.cfg.box_mobility * (mag - threshold)).min(fastest)
        } else {
            Vec2::ZERO
        };
        // Block per axis against walls and obstacles.
        for axis in 0..2 {
            let mut step = Vec2::ZERO;
            step[axis] = v[axis] * dt;
            let moved = Rect {
                center: rect.center + step,
                half: rect.half,
            };
            let l = c.arena_size;
            let lo = moved.center - moved.half;
            let hi = moved.center + moved.half;
            let hits_wall = lo.x < 0.0 || lo.y < 0.0 || hi.x > l || hi.y > l;
            let hits_obstacle = ctx.arena.obstacles.iter().any(|o| {
                let d = (o.center - moved.center).abs() - o.half - moved.half;
                d.x < 0.0 && d.y < 0.0
            });
            if hits_wall || hits_obstacle {
                v[axis] = 0.0;
            }
        }
        phys.set_velocity(self.body, v);
    }

    pub(crate) fn step(&mut self, ctx: &Ctx<'_>, phys: &Physics) -> TaskStep {
        self.pos = phys.position(self.body);
        self.vel = phys.velocity(self.body);
        let d = (self.goal - self.pos).length();
        let mut reward = self.cfg.progress_coef * (self.prev_dist - d);
        self.prev_dist = d;
        let rect = self.box_rect();
        let gap = mean_gap(&rect, ctx.robot_pos, ctx.common.robot_radius);
        reward += self.cfg.approach_coef * (self.prev_gap - gap);
        self.prev_gap = gap;
        let reach = ctx.common.robot_radius + ctx.common.contact_tolerance;
        self.touching = ctx
            .robot_pos
            .iter()
            .filter(|&&p| rect.distance(p) <= reach)
            .count();
        if self.touching >= 2 {
            reward += self.cfg.contact_bonus;
        }
        self.success = d <= self.cfg.goal_radius;
        if self.success {
            reward += self.cfg.success_bonus;
        }
        TaskStep {
            reward,
            terminated: self.success,
        }
    }

    /// Metric: 100 on success, 0 otherwise (its mean is the success rate in %).
    pub(crate) fn metric(&self) -> f32 {
        if self.success {
            100.0
        } else {
            0.0
        }
    }

    pub(crate) fn success(&self) -> bool {
        self.success
    }

    /// Box footprint = 1, goal zone = 0.5.
    pub(crate) fn render(&self, map: &GridMap, clip: Option<(Vec2, f32)>, out: &mut [f32]) {
        map.stamp_disc(out, self.goal, self.cfg.goal_radius, 0.5, clip);
        map.stamp_rect(out, &self.box_rect(), 1.0, clip);
    }

    pub(crate) fn state_dim() -> usize {
        6
    }

    pub(crate) fn write_state(&self, common: &CommonConfig, out: &mut [f32]) {
        let l = common.arena_size;
        let v = common.max_speed;
        out.copy_from_slice(&[
            self.pos.x / l,
            self.pos.y / l,
            self.vel.x / v,
            self.vel.y / v,
            self.goal.x / l,
            self.goal.y / l,
        ]);
    }
}

/// Mean distance from the robots' rims to the box.
fn mean_gap(rect: &Rect, robot_pos: &[Vec2], robot_radius: f32) -> f32 {
    robot_pos
        .iter()
        .map(|&p| (rect.distance(p) - robot_radius).max(0.0))
        .sum::<f32>()
        / robot_pos.len().max(1) as f32
}
