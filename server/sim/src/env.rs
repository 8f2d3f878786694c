//! One environment: an episode of a task with N robots, stepped with
//! velocity commands and rendered into the views of [`crate::obs`].
//!
//! Batches ([`crate::VecEnv`]) hold many of these; an `Env` never depends on
//! its neighbours, so an env inside a batch of 64 behaves exactly as alone.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::arena::{Arena, Footprint};
use crate::bits::{Canvas, Level, StudentBits};
use crate::config::{EnvConfig, TaskKind, TaskParams};
use crate::obs::{velocity_field, GridMap, ViewSet, CELLS};
use crate::physics::Physics;
use crate::rng::SimRng;
use crate::tasks::{BoxPushing, Coverage, Ctx, Pursuit, TaskState, TaskStep};
use crate::Vec2;

/// Summary of a finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    /// The task metric: coverage rate in %, or 100/0 for capture and box success.
    pub metric: f32,
    /// Whether the episode counts as a success (coverage: at least
    /// `success_fraction`; pursuit: capture; box: goal reached).
    pub success: bool,
    /// Collision starts in the episode (robot-robot and robot-obstacle/wall).
    pub collisions: u32,
    /// Steps taken.
    pub length: u32,
    /// Sum of team rewards.
    pub episode_return: f32,
    /// Whether it ended by termination (true) or truncation at the horizon.
    pub terminated: bool,
}

/// What one step of one env produced.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepOutcome {
    /// Team reward (shared by all robots).
    pub reward: f32,
    /// The task ended (completion, capture, goal reached).
    pub terminated: bool,
    /// The horizon was reached without termination.
    pub truncated: bool,
    /// Collision starts in this step.
    pub collisions: u32,
}

/// Bit offsets of the per-robot contact masks.
const WALL_BIT: u32 = 8;
const OBSTACLE_BIT: u32 = 12;

/// One environment.
pub struct Env {
    cfg: Arc<EnvConfig>,
    rng: SimRng,
    seed: u64,
    arena: Arena,
    phys: Physics,
    robot_pos: Vec<Vec2>,
    robot_vel: Vec<Vec2>,
    task: TaskState,
    t: u32,
    collisions: u32,
    episode_return: f32,
    contacts: Vec<u32>,
    done: bool,
    terminated: bool,
}

impl Env {
    /// A new env of `cfg` (which must validate), reset with `seed`.
    pub fn new(cfg: Arc<EnvConfig>, seed: u64) -> Self {
        let (arena, phys, robot_pos, task, rng) = Self::build(&cfg, seed);
        let n = cfg.common.n_robots;
        let mut env = Self {
            cfg,
            rng,
            seed,
            arena,
            phys,
            robot_vel: vec![Vec2::ZERO; n],
            robot_pos,
            task,
            t: 0,
            collisions: 0,
            episode_return: 0.0,
            contacts: vec![0; n],
            done: false,
            terminated: false,
        };
        env.contacts = env.contact_masks();
        env
    }

    /// Starts a new episode. With `None`, the seed is drawn from this env's
    /// own generator, so a sequence of episodes is fixed by the first seed.
    pub fn reset(&mut self, seed: Option<u64>) {
        let seed = seed.unwrap_or_else(|| self.rng.next_u64());
        let (arena, phys, robot_pos, task, rng) = Self::build(&self.cfg, seed);
        self.seed = seed;
        self.arena = arena;
        self.phys = phys;
        self.robot_pos = robot_pos;
        self.robot_vel.iter_mut().for_each(|v| *v = Vec2::ZERO);
        self.task = task;
        self.rng = rng;
        self.t = 0;
        self.collisions = 0;
        self.episode_return = 0.0;
        self.done = false;
        self.terminated = false;
        self.contacts = self.contact_masks();
    }

    #[allow(clippy::type_complexity)]
    fn build(cfg: &EnvConfig, seed: u64) -> (Arena, Physics, Vec<Vec2>, TaskState, SimRng) {
        let c = &cfg.common;
        let mut rng = SimRng::new(seed);
        let l = c.arena_size;
        let gap = c.spawn_clearance;
        // 1. Task entities, and what obstacles must keep clear of.
        let mut keep: Vec<Footprint> = Vec::new();
        let mut evader = Vec2::ZERO;
        let mut box_goal = (Vec2::ZERO, Vec2::ZERO);
        match &cfg.task {
            TaskParams::Coverage(_) => {}
            TaskParams::Pursuit(p) => {
                let m = p.wall_range.min(l / 4.0);
                evader = Vec2::new(rng.range_f32(m, l - m), rng.range_f32(m, l - m));
                keep.push(Footprint::Disc(evader, p.capture_radius));
            }
            TaskParams::BoxPushing(b) => {
                let m = b.box_wall_margin;
                let goal_m = b.goal_radius + 2.0 * c.robot_radius;
                let mut found = None;
                for _ in 0..1000 {
                    let bp = Vec2::new(rng.range_f32(m, l - m), rng.range_f32(m, l - m));
                    let ang = rng.range_f32(0.0, std::f32::consts::TAU);
                    let d = rng.range_f32(b.goal_distance_min, b.goal_distance_max);
                    let g = bp + Vec2::new(ang.cos(), ang.sin()) * d;
                    if g.x >= goal_m && g.y >= goal_m && g.x <= l - goal_m && g.y <= l - goal_m {
                        found = Some((bp, g));
                        break;
                    }
                }
                // The config validation keeps a fallback rarely needed; it is
                // still a valid layout: box in the centre, goal toward +x.
                box_goal = found.unwrap_or((
                    Vec2::splat(l / 2.0),
                    Vec2::new(l / 2.0 + b.goal_distance_min.min(l / 2.0 - goal_m), l / 2.0),
                ));
                let (bp, g) = box_goal;
                keep.push(Footprint::Rect(crate::arena::Rect {
                    center: bp,
                    half: Vec2::splat(b.box_half),
                }));
                keep.push(Footprint::Disc(g, b.goal_radius));
                keep.push(Footprint::Capsule(bp, g, b.box_half * 1.5));
            }
        }
        // 2. Robots, clear of the task entities and of each other.
        let r = c.robot_radius;
        let min_evader = match &cfg.task {
            TaskParams::Pursuit(p) => p.spawn_distance,
            _ => 0.0,
        };
        let mut robots: Vec<Vec2> = Vec::with_capacity(c.n_robots);
        for _ in 0..c.n_robots {
            let mut chosen = None;
            for attempt in 0..2000 {
                // After many failures relax the clearances (tiny arenas, big teams).
                let g = if attempt < 1000 { gap } else { 0.5 };
                let m = r + g;
                let p = Vec2::new(rng.range_f32(m, l - m), rng.range_f32(m, l - m));
                let ok = keep.iter().all(|f| f.distance_to_disc(p, r) >= g * 0.5)
                    && robots.iter().all(|&q| (q - p).length() >= 2.0 * r + g)
                    && (attempt >= 1000
                        || (p - evader).length() >= min_evader
                        || min_evader == 0.0);
                if ok {
                    chosen = Some(p);
                    break;
                }
            }
            robots.push(chosen.unwrap_or(Vec2::new(
                r + 1.0 + robots.len() as f32 * (2.0 * r + 1.0),
                r + 1.0,
            )));
        }
        // 3. Obstacles, clear of everything placed so far.
        for &p in &robots {
            keep.push(Footprint::Disc(p, r));
        }
        let arena = Arena::generate(c, &mut rng, &keep);
        // 4. Physics and task state.
        let mut phys = Physics::new(c, &arena, &robots);
        let task = match &cfg.task {
            TaskParams::Coverage(cc) => TaskState::Coverage(Coverage::new(cc, &arena, &robots)),
            TaskParams::Pursuit(p) => {
                let ccd = 1.5 * c.max_speed * p.evader_speed_ratio * c.dt / c.substeps as f32;
                let body = phys.add_disc(evader, p.evader_radius, c.robot_mass, ccd);
                TaskState::Pursuit(Pursuit::new(p, body, evader, &robots))
            }
            TaskParams::BoxPushing(b) => {
                let (bp, g) = box_goal;
                let (body, _) = phys.add_box(bp, b.box_half);
                TaskState::BoxPushing(BoxPushing::new(b, body, bp, g, &robots, c.robot_radius))
            }
        };
        (arena, phys, robots, task, rng)
    }

    /// Advances one step with `actions` = `[vx0, vy0, vx1, vy1, ...]` (2N
    /// finite values, checked by the caller). Commands faster than
    /// `max_speed` are scaled down to it, keeping their direction.
    pub(crate) fn step(&mut self, actions: &[f32]) -> StepOutcome {
        let c = &self.cfg.common;
        let vmax = c.max_speed;
        let mut commands = [Vec2::ZERO; crate::config::MAX_ROBOTS];
        for (i, cmd) in commands.iter_mut().enumerate().take(self.robot_pos.len()) {
            *cmd = clip_command(Vec2::new(actions[2 * i], actions[2 * i + 1]), vmax);
        }
        let commands = &commands[..self.robot_pos.len()];
        let sub_dt = c.dt / c.substeps as f32;
        for _ in 0..c.substeps {
            // Robots track their command exactly at the start of every sub-step.
            for (&h, &v) in self.phys.robots.iter().zip(commands) {
                self.phys.world.bodies[h].set_linvel(v, true);
            }
            let ctx = Ctx {
                common: c,
                arena: &self.arena,
                robot_pos: &self.robot_pos,
            };
            match &mut self.task {
                TaskState::Pursuit(p) => p.pre_step(&ctx, &mut self.phys),
                TaskState::BoxPushing(b) => b.drive(&ctx, commands, &mut self.phys, sub_dt),
                TaskState::Coverage(_) => {}
            }
            self.phys.step();
            if c.substeps > 1 {
                for (i, &h) in self.phys.robots.iter().enumerate() {
                    self.robot_pos[i] = self.phys.position(h);
                }
            }
        }
        for (i, &h) in self.phys.robots.iter().enumerate() {
            self.robot_pos[i] = self.phys.position(h);
            self.robot_vel[i] = self.phys.velocity(h);
        }
        let masks = self.contact_masks();
        let mut collisions = 0;
        for (new, old) in masks.iter().zip(&self.contacts) {
            collisions += (new & !old).count_ones();
        }
        self.contacts = masks;
        let ctx = Ctx {
            common: c,
            arena: &self.arena,
            robot_pos: &self.robot_pos,
        };
        let TaskStep { reward, terminated } = match &mut self.task {
            TaskState::Coverage(t) => t.step(&ctx),
            TaskState::Pursuit(t) => t.step(&ctx, &self.phys),
            TaskState::BoxPushing(t) => t.step(&ctx, &self.phys),
        };
        let mut reward = reward - c.collision_penalty * collisions as f32;
        if c.proximity_penalty > 0.0 {
            reward -= c.proximity_penalty * self.proximity_cost();
        }
        self.t += 1;
        let truncated = !terminated && self.t >= c.horizon;
        self.collisions += collisions;
        self.episode_return += reward;
        self.done = terminated || truncated;
        self.terminated = terminated;
        StepOutcome {
            reward,
            terminated,
            truncated,
            collisions,
        }
    }

    /// Every pair a collision counts around robot `i`, as its contact bit
    /// (bits 0..8 teammates with a higher index, 8..12 the four walls, 12..
    /// obstacles) and its surface-to-surface gap, in that order.
    fn for_each_gap(&self, i: usize, mut f: impl FnMut(u32, f32)) {
        let c = &self.cfg.common;
        let (r, l) = (c.robot_radius, c.arena_size);
        let p = self.robot_pos[i];
        for (j, &q) in self.robot_pos.iter().enumerate().skip(i + 1) {
            f(j as u32, (q - p).length() - 2.0 * r);
        }
        let walls = [p.x - r, l - p.x - r, p.y - r, l - p.y - r];
        for (k, gap) in walls.into_iter().enumerate() {
            f(WALL_BIT + k as u32, gap);
        }
        for (k, o) in self.arena.obstacles.iter().enumerate() {
            f(OBSTACLE_BIT + k as u32, o.distance(p) - r);
        }
    }

    /// Contact bitmask per robot: the bits of [`Self::for_each_gap`] whose
    /// gap is at most `contact_tolerance`.
    fn contact_masks(&self) -> Vec<u32> {
        let tol = self.cfg.common.contact_tolerance;
        (0..self.robot_pos.len())
            .map(|i| {
                let mut m = 0u32;
                self.for_each_gap(i, |bit, gap| {
                    if gap <= tol {
                        m |= 1 << bit;
                    }
                });
                m
            })
            .collect()
    }

    /// The proximity shaping cost of the current positions (before
    /// `proximity_penalty`): over every pair a collision would count (two
    /// robots once, a robot and a wall, a robot and an obstacle), `1 - gap
    /// / proximity_margin` where the surface-to-surface gap is below the
    /// margin (a gap below 0, bodies pressed together, counts as 0).
    pub fn proximity_cost(&self) -> f32 {
        let margin = self.cfg.common.proximity_margin;
        let mut cost = 0.0;
        for i in 0..self.robot_pos.len() {
            self.for_each_gap(i, |_, gap| cost += (1.0 - gap.max(0.0) / margin).max(0.0));
        }
        cost
    }

    /// Summary of the current episode (final once it is done).
    pub fn episode_info(&self) -> EpisodeInfo {
        let (metric, success) = match &self.task {
            TaskState::Coverage(t) => (t.metric(), t.success()),
            TaskState::Pursuit(t) => (t.metric(), t.success()),
            TaskState::BoxPushing(t) => (t.metric(), t.success()),
        };
        EpisodeInfo {
            metric,
            success,
            collisions: self.collisions,
            length: self.t,
            episode_return: self.episode_return,
            terminated: self.terminated,
        }
    }

    /// Renders robot `i`'s grids. Each slice is `CELLS * channels` long, or
    /// empty when the view is not wanted; `local` may be computed once and
    /// copied into both the oracle-local and the student view.
    pub(crate) fn render_robot(
        &self,
        i: usize,
        views: ViewSet,
        oracle_local: &mut [f32],
        oracle_global: &mut [f32],
        student: &mut [f32],
    ) {
        use crate::obs::View;
        let c = &self.cfg.common;
        let p = self.robot_pos[i];
        if views.contains(View::Student) {
            let half = c.student_half_width();
            let (local, rest) = student.split_at_mut(2 * CELLS);
            self.render_local(i, half, local);
            if views.contains(View::OracleLocal) {
                if half == c.lidar_range {
                    oracle_local.copy_from_slice(local);
                } else {
                    self.render_local(i, c.lidar_range, oracle_local);
                }
            }
            let (team, task) = rest.split_at_mut(CELLS);
            team.fill(0.0);
            task.fill(0.0);
            let (map, clip) = self.student_map(i);
            self.draw_team(i, &map, team);
            self.render_task(&map, false, clip, task);
        } else if views.contains(View::OracleLocal) {
            self.render_local(i, c.lidar_range, oracle_local);
        }
        if views.contains(View::OracleGlobal) {
            oracle_global.fill(0.0);
            let (ego, rest) = oracle_global.split_at_mut(CELLS);
            let (team, task) = rest.split_at_mut(CELLS);
            let map = GridMap::global(c.arena_size);
            map.stamp_gaussian(ego, p, map.cell());
            for (j, &q) in self.robot_pos.iter().enumerate() {
                if j != i {
                    map.stamp_gaussian(team, q, map.cell());
                }
            }
            self.render_task(&map, true, None, task);
        }
    }

    /// Robot `i`'s student view in bits (`render_robot`'s student view,
    /// exactly, see [`StudentBits::decode`]). Only for configs where
    /// [`Self::student_bits_exact`] holds.
    pub(crate) fn render_student_bits(&self, i: usize, out: &mut StudentBits) {
        let c = &self.cfg.common;
        *out = StudentBits::default();
        let half = c.student_half_width();
        self.draw_lidar(i, half, &mut out.lidar);
        let a = self.robot_vel[i] / c.max_speed;
        out.velocity = [a.x, a.y];
        let (map, clip) = self.student_map(i);
        self.draw_team(i, &map, &mut out.team);
        match &self.task {
            TaskState::Coverage(t) => t.render_fine(&map, clip, &mut out.task),
            TaskState::Pursuit(t) => t.render_local(&map, clip, &mut out.task),
            TaskState::BoxPushing(t) => t.render(&map, clip, &mut out.task),
        }
    }

    /// Whether the student view of `cfg` can be held in bits: every
    /// channel but the velocity field in {0, 0.5, 1}. Only coverage on a
    /// student grid coarser than its coverage cells draws other values
    /// (the uncovered share of a cell).
    pub fn student_bits_exact(cfg: &EnvConfig) -> bool {
        match &cfg.task {
            TaskParams::Coverage(cov) => {
                let map = GridMap::local(Vec2::ZERO, cfg.common.student_half_width());
                map.cell() <= cov.cell_size
            }
            _ => true,
        }
    }

    /// Robot `i`'s student grid and the disc its team and task channels
    /// are clipped to (the sensing radius).
    fn student_map(&self, i: usize) -> (GridMap, Option<(Vec2, f32)>) {
        let c = &self.cfg.common;
        let p = self.robot_pos[i];
        (
            GridMap::local(p, c.student_half_width()),
            Some((p, c.sensing_radius)),
        )
    }

    /// Teammates within the sensing radius of robot `i`, on its student
    /// grid `map`, into a cleared canvas.
    fn draw_team<C: Canvas + ?Sized>(&self, i: usize, map: &GridMap, out: &mut C) {
        let c = &self.cfg.common;
        let p = self.robot_pos[i];
        for (j, &q) in self.robot_pos.iter().enumerate() {
            if j != i && (q - p).length() <= c.sensing_radius {
                map.stamp_disc(out, q, c.robot_radius, Level::One, None);
            }
        }
    }

    /// LiDAR occupancy (within `lidar_range`) and ego-velocity field of robot
    /// `i` on the egocentric grid of half-width `half` into `out` (2 channels).
    fn render_local(&self, i: usize, half: f32, out: &mut [f32]) {
        let c = &self.cfg.common;
        let (lidar, vel) = out.split_at_mut(CELLS);
        lidar.fill(0.0);
        self.draw_lidar(i, half, lidar);
        velocity_field(vel, self.robot_vel[i], c.max_speed);
    }

    /// LiDAR occupancy (within `lidar_range`) of robot `i` on the egocentric
    /// grid of half-width `half`, into a cleared canvas.
    fn draw_lidar<C: Canvas + ?Sized>(&self, i: usize, half: f32, out: &mut C) {
        let c = &self.cfg.common;
        let p = self.robot_pos[i];
        let rl = c.lidar_range;
        let map = GridMap::local(p, half);
        map.range_occupancy(out, p, rl, &self.arena);
        let clip = Some((p, rl));
        for (j, &q) in self.robot_pos.iter().enumerate() {
            if j != i {
                map.stamp_disc(out, q, c.robot_radius, Level::One, clip);
            }
        }
        match &self.task {
            TaskState::Coverage(_) => {}
            TaskState::Pursuit(t) => {
                map.stamp_disc(out, t.evader(), t.evader_radius(), Level::One, clip)
            }
            TaskState::BoxPushing(t) => map.stamp_rect(out, &t.box_rect(), Level::One, clip),
        }
    }

    fn render_task(&self, map: &GridMap, global: bool, clip: Option<(Vec2, f32)>, out: &mut [f32]) {
        match &self.task {
            TaskState::Coverage(t) => t.render(map, clip, out),
            TaskState::Pursuit(t) => t.render(map, global, clip, out),
            TaskState::BoxPushing(t) => t.render(map, clip, out),
        }
    }

    /// Length of the global state vector for `cfg` (see `docs/observations.md`).
    pub fn state_dim(cfg: &EnvConfig) -> usize {
        let task = match cfg.kind() {
            TaskKind::Coverage => Coverage::state_dim(),
            TaskKind::Pursuit => Pursuit::state_dim(),
            TaskKind::BoxPushing => BoxPushing::state_dim(),
        };
        1 + 4 * cfg.common.n_robots + task
    }

    /// Global state: `[t / H, (x/L, y/L, vx/vmax, vy/vmax) per robot, task...]`.
    pub(crate) fn render_state(&self, out: &mut [f32]) {
        let c = &self.cfg.common;
        out[0] = self.t as f32 / c.horizon as f32;
        let l = c.arena_size;
        for (i, (p, v)) in self.robot_pos.iter().zip(&self.robot_vel).enumerate() {
            out[1 + 4 * i..5 + 4 * i].copy_from_slice(&[
                p.x / l,
                p.y / l,
                v.x / c.max_speed,
                v.y / c.max_speed,
            ]);
        }
        let rest = &mut out[1 + 4 * self.robot_pos.len()..];
        match &self.task {
            TaskState::Coverage(t) => t.write_state(c, rest),
            TaskState::Pursuit(t) => t.write_state(c, rest),
            TaskState::BoxPushing(t) => t.write_state(c, rest),
        }
    }

    /// The config this env runs.
    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// The seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Steps taken in the current episode.
    pub fn t(&self) -> u32 {
        self.t
    }

    /// Whether the current episode has ended.
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Robot positions.
    pub fn robot_positions(&self) -> &[Vec2] {
        &self.robot_pos
    }

    /// Robot velocities after the last step.
    pub fn robot_velocities(&self) -> &[Vec2] {
        &self.robot_vel
    }

    /// Walls and obstacles of this episode.
    pub fn arena(&self) -> &Arena {
        &self.arena
    }

    /// The task's own state (coverage grid, evader, box and goal).
    pub fn task(&self) -> &TaskState {
        &self.task
    }
}

/// A finite velocity command as the env executes it: scaled down to
/// `vmax` when it is faster, keeping its direction (also when vx² + vy²
/// overflows f32).
pub fn clip_command(mut v: Vec2, vmax: f32) -> Vec2 {
    let s = v.length();
    if !s.is_finite() {
        // vx² + vy² overflowed (components of about 1.8e19 or more):
        // the direction from the components scaled by the larger one.
        let u = v / v.x.abs().max(v.y.abs());
        v = u * (vmax / u.length());
    } else if s > vmax {
        v *= vmax / s;
    }
    v
}
