//! Box pushing: a heavy box with ground friction that one robot barely moves,
//! pushed by the team into a random goal zone.

use rapier2d::prelude::RigidBodyHandle;

use crate::arena::Rect;
use crate::bits::{Canvas, Level};
use crate::config::{BoxConfig, CommonConfig, PushNormal};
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
    prev_slot: f32,
    success: bool,
    touching: usize,
    /// Summed push of the robots in the last sub-step (before friction).
    push: Vec2,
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
            prev_slot: mean_slot_distance(&rect, goal, robot_pos, robot_radius),
            success: false,
            touching: 0,
            push: Vec2::ZERO,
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

    /// How touching robots push the box.
    pub fn push_normal(&self) -> PushNormal {
        self.cfg.push_normal
    }

    /// Robots touching the box after the last step.
    pub fn touching(&self) -> usize {
        self.touching
    }

    /// Quasi-static pushing with Coulomb ground friction. Every robot that
    /// touches the box and whose command points into it pushes with its
    /// command's component along the push normal (toward the box centre, or
    /// the nearest face's normal, or toward the centre with the strength
    /// measured along the face normal: `push_normal`); the box moves only if
    /// the summed push exceeds `friction_ratio * max_speed` (at the default
    /// 0.9 one robot pressing at full speed only creeps it), with speed
    /// `box_mobility * (|push| - threshold)`, capped at the fastest pusher.
    /// The box is a kinematic body: rapier moves it and lets it shove robots;
    /// it is stopped (per axis) where it would enter an obstacle or a wall.
    pub(crate) fn drive(&mut self, ctx: &Ctx<'_>, commands: &[Vec2], phys: &mut Physics, dt: f32) {
        let c = ctx.common;
        let rect = self.box_rect();
        let reach = c.robot_radius + c.contact_tolerance.max(0.5);
        let mut push = Vec2::ZERO;
        let mut fastest = 0.0f32;
        for (&p, &a) in ctx.robot_pos.iter().zip(commands) {
            if rect.distance(p) > reach {
                continue;
            }
            let (n, s) = push_of(&rect, p, a, self.cfg.push_normal);
            push += n * s;
            fastest = fastest.max(s);
        }
        self.push = push;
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
        let slot = mean_slot_distance(&rect, self.goal, ctx.robot_pos, ctx.common.robot_radius);
        reward += self.cfg.slot_coef * (self.prev_slot - slot);
        self.prev_slot = slot;
        let reach = ctx.common.robot_radius + ctx.common.contact_tolerance;
        self.touching = ctx
            .robot_pos
            .iter()
            .filter(|&&p| rect.distance(p) <= reach)
            .count();
        if self.touching >= 2 {
            reward += self.cfg.contact_bonus;
        }
        let to_goal = (self.goal - self.pos).normalize_or_zero();
        reward += self.cfg.press_coef * self.push.dot(to_goal).max(0.0) / ctx.common.max_speed;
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
    pub(crate) fn render<C: Canvas + ?Sized>(
        &self,
        map: &GridMap,
        clip: Option<(Vec2, f32)>,
        out: &mut C,
    ) {
        map.stamp_disc(out, self.goal, self.cfg.goal_radius, Level::Half, clip);
        map.stamp_rect(out, &self.box_rect(), Level::One, clip);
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

/// The push of one robot at `p` touching the box, commanding `a`, as (unit
/// direction, strength): both follow `model`; a command pointing away
/// pushes nothing.
fn push_of(rect: &Rect, p: Vec2, a: Vec2, model: PushNormal) -> (Vec2, f32) {
    let centre = (rect.center - p).normalize_or_zero();
    let face = (rect.closest_point(p) - p).normalize_or_zero();
    let (n, s) = match model {
        PushNormal::Centre => (centre, a.dot(centre)),
        PushNormal::Face => (face, a.dot(face)),
        PushNormal::CentreFace => (centre, a.dot(face)),
    };
    (n, s.max(0.0))
}

/// Mean distance from the robots' rims to the box.
fn mean_gap(rect: &Rect, robot_pos: &[Vec2], robot_radius: f32) -> f32 {
    robot_pos
        .iter()
        .map(|&p| (rect.distance(p) - robot_radius).max(0.0))
        .sum::<f32>()
        / robot_pos.len().max(1) as f32
}

/// The point a lone pusher aims for: behind the box on the line from the
/// goal through the box centre, one robot radius (plus a margin) off the box.
#[cfg(test)]
fn push_point(rect: &Rect, goal: Vec2, robot_radius: f32) -> Vec2 {
    push_slots(rect, goal, 1, robot_radius)[0]
}

/// Robots the box-pushing shaping guides into push slots: two are enough to
/// beat the friction, and a third slot behind the same face would put the
/// pushers within a unit of each other.
const PUSH_SLOTS: usize = 2;

/// `n` pushing slots side by side behind the box (the face or corner away
/// from the goal), ordered along `perp` = the goal direction turned left, one
/// robot diameter plus three units apart, each a robot radius plus half a
/// unit off the surface it pushes.
fn push_slots(rect: &Rect, goal: Vec2, n: usize, robot_radius: f32) -> Vec<Vec2> {
    let dir = (goal - rect.center).normalize_or_zero();
    let dir = if dir == Vec2::ZERO { Vec2::X } else { dir };
    let perp = Vec2::new(-dir.y, dir.x);
    let u = -dir;
    let half = rect.half.x;
    let spacing = 2.0 * robot_radius + 3.0;
    let off = robot_radius + 0.5;
    (0..n)
        .map(|j| {
            let l = ((j as f32 - (n as f32 - 1.0) * 0.5) * spacing).clamp(-0.9 * half, 0.9 * half);
            // Leave the square along u from the lateral offset l.
            let o = perp * l;
            let t = |k: usize| {
                if u[k].abs() > 1e-6 {
                    (half * u[k].signum() - o[k]) / u[k]
                } else {
                    f32::INFINITY
                }
            };
            let (tx, ty) = (t(0), t(1));
            let exit = o + u * tx.min(ty);
            let outward = if (tx - ty).abs() < 1e-3 {
                u
            } else if tx < ty {
                Vec2::new(u.x.signum(), 0.0)
            } else {
                Vec2::new(0.0, u.y.signum())
            };
            rect.center + exit + outward * off
        })
        .collect()
}

/// Path length from `q` to the slot `p`: straight from behind the box; from
/// the goal side round the box through the waypoint beside it on `q`'s side,
/// so the potential never pulls a robot into the face it must not push.
fn path_to_slot(rect: &Rect, dir: Vec2, q: Vec2, p: Vec2, robot_radius: f32) -> f32 {
    let perp = Vec2::new(-dir.y, dir.x);
    let rel = q - rect.center;
    if rel.dot(dir) > 0.0 {
        let clear = rect.half.x * std::f32::consts::SQRT_2 + 2.0 * robot_radius;
        let side = if rel.dot(perp) >= 0.0 { 1.0 } else { -1.0 };
        let w = rect.center + perp * side * clear;
        (q - w).length() + (w - p).length()
    } else {
        (q - p).length()
    }
}

/// Mean path length (less a unit of slack) of the robots that fill the push
/// slots, under the assignment of distinct robots to slots that makes it
/// shortest (the others are free to do as they like).
fn mean_slot_distance(rect: &Rect, goal: Vec2, robot_pos: &[Vec2], robot_radius: f32) -> f32 {
    let n = robot_pos.len();
    let k = n.min(PUSH_SLOTS);
    if k == 0 {
        return 0.0;
    }
    let slots = push_slots(rect, goal, k, robot_radius);
    let dir = (goal - rect.center).normalize_or_zero();
    let cost = |i: usize, j: usize| {
        (path_to_slot(rect, dir, robot_pos[i], slots[j], robot_radius) - 1.0).max(0.0)
    };
    let best = if k == 1 {
        (0..n).map(|i| cost(i, 0)).fold(f32::INFINITY, f32::min)
    } else {
        let mut best = f32::INFINITY;
        for a in 0..n {
            for b in 0..n {
                if a != b {
                    best = best.min(cost(a, 0) + cost(b, 1));
                }
            }
        }
        best
    };
    best / k as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Rect {
        Rect {
            center: Vec2::new(100.0, 100.0),
            half: Vec2::splat(8.0),
        }
    }

    #[test]
    fn each_push_model_sets_direction_and_strength() {
        let r = square();
        let push_of = |r: &Rect, p, a, m| {
            let (n, s) = super::push_of(r, p, a, m);
            n * s
        };
        // A robot under the bottom face, 6 units left of its middle.
        let p = Vec2::new(94.0, 100.0 - 11.0);
        let up = Vec2::new(0.0, 50.0);
        let centre = (r.center - p).normalize();
        // Face: straight up, full strength.
        let f = push_of(&r, p, up, PushNormal::Face);
        assert!((f - up).length() < 1e-4, "{f:?}");
        // Centre: toward the centre, only the command's share along that line.
        let c = push_of(&r, p, up, PushNormal::Centre);
        assert!((c - centre * up.dot(centre)).length() < 1e-4, "{c:?}");
        // Centre-face: toward the centre at full strength, so pressing
        // straight into the face (no sliding along it) is the strongest push.
        let cf = push_of(&r, p, up, PushNormal::CentreFace);
        assert!((cf - centre * 50.0).length() < 1e-3, "{cf:?}");
        let at_centre = push_of(&r, p, centre * 50.0, PushNormal::CentreFace);
        assert!(at_centre.length() < cf.length());
        // Pulling away pushes nothing, in every model.
        for m in [PushNormal::Centre, PushNormal::Face, PushNormal::CentreFace] {
            assert_eq!(push_of(&r, p, -up, m), Vec2::ZERO);
        }
    }

    #[test]
    fn push_point_is_behind_the_box_away_from_the_goal() {
        let r = square();
        let p = push_point(&r, Vec2::new(160.0, 100.0), 3.0);
        assert!(
            (p - Vec2::new(100.0 - 11.5, 100.0)).length() < 1e-4,
            "{p:?}"
        );
        // Diagonal goal: behind the far corner, clear of it.
        let d = push_point(&r, Vec2::new(150.0, 150.0), 3.0);
        assert!(
            d.x < 92.0 && d.y < 92.0 && (d.x - d.y).abs() < 1e-4,
            "{d:?}"
        );
        assert!(r.distance(d) >= 3.0, "push point inside the box: {d:?}");
    }

    #[test]
    fn slot_distance_routes_robots_on_the_goal_side_round_the_box() {
        let r = square();
        let goal = Vec2::new(160.0, 100.0);
        let p = push_point(&r, goal, 3.0);
        // At the push point: zero. Behind the box: the straight distance.
        assert_eq!(mean_slot_distance(&r, goal, &[p], 3.0), 0.0);
        let behind = Vec2::new(60.0, 100.0);
        let d_behind = mean_slot_distance(&r, goal, &[behind], 3.0);
        assert!((d_behind - ((behind - p).length() - 1.0)).abs() < 1e-3);
        // Just in front of the goal-side face: much further than the straight
        // line through the box (which is 23 units).
        let front = Vec2::new(112.0, 100.0);
        let d_front = mean_slot_distance(&r, goal, &[front], 3.0);
        assert!(d_front > 30.0, "{d_front}");
        // Moving round the box lowers the path; moving into the face does not.
        let side = Vec2::new(100.0, 118.0);
        assert!(mean_slot_distance(&r, goal, &[side], 3.0) < d_front);
    }

    #[test]
    fn slots_sit_side_by_side_off_the_back_surface() {
        let r = square();
        for goal in [
            Vec2::new(160.0, 100.0),
            Vec2::new(150.0, 150.0),
            Vec2::new(90.0, 30.0),
        ] {
            let slots = push_slots(&r, goal, 2, 3.0);
            for (j, s) in slots.iter().enumerate() {
                let gap = r.distance(*s);
                assert!(
                    (3.0..=3.6).contains(&gap),
                    "goal {goal:?} slot {j} {s:?} gap {gap}"
                );
                assert!(
                    (*s - r.center).dot(goal - r.center) < 0.0,
                    "slot {j} not behind"
                );
            }
            assert!(
                (slots[0] - slots[1]).length() >= 8.0,
                "slots too close: {slots:?}"
            );
            // Two robots in the slots give zero, in either order, whatever the
            // third robot does.
            let far = Vec2::new(10.0, 10.0);
            assert_eq!(
                mean_slot_distance(&r, goal, &[slots[0], far, slots[1]], 3.0),
                0.0
            );
            assert_eq!(
                mean_slot_distance(&r, goal, &[slots[1], slots[0], far], 3.0),
                0.0
            );
            assert!(mean_slot_distance(&r, goal, &[slots[0], far, far], 3.0) > 10.0);
        }
    }
}
