//! The rapier2d world of one episode: walls, obstacles, robots and the
//! task's dynamic bodies.
//!
//! Robots are holonomic discs whose linear velocity is set to the (clipped)
//! command before every physics step; the contact solver then resolves
//! pushes and blocks. Nothing rotates (rotations are locked), and contact
//! friction is zero so robots slide along walls; the box's ground friction is
//! applied by the box-pushing task, not by rapier.

use rapier2d::prelude::{
    ColliderBuilder, ColliderHandle, PhysicsWorld, RigidBodyBuilder, RigidBodyHandle,
};

use crate::arena::{Arena, Rect};
use crate::config::CommonConfig;
use crate::Vec2;

/// Thickness of the four wall slabs outside the arena.
const WALL_THICKNESS: f32 = 10.0;

/// A rapier world with handles to the bodies the tasks drive.
pub(crate) struct Physics {
    pub(crate) world: PhysicsWorld,
    pub(crate) robots: Vec<RigidBodyHandle>,
}

impl Physics {
    /// Builds walls, obstacles and robots at `robot_pos`.
    pub(crate) fn new(cfg: &CommonConfig, arena: &Arena, robot_pos: &[Vec2]) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec2::ZERO;
        world.integration_parameters.dt = cfg.dt / cfg.substeps as f32;
        let l = cfg.arena_size;
        let t = WALL_THICKNESS;
        let walls = [
            Rect {
                center: Vec2::new(-t / 2.0, l / 2.0),
                half: Vec2::new(t / 2.0, l / 2.0 + t),
            },
            Rect {
                center: Vec2::new(l + t / 2.0, l / 2.0),
                half: Vec2::new(t / 2.0, l / 2.0 + t),
            },
            Rect {
                center: Vec2::new(l / 2.0, -t / 2.0),
                half: Vec2::new(l / 2.0 + t, t / 2.0),
            },
            Rect {
                center: Vec2::new(l / 2.0, l + t / 2.0),
                half: Vec2::new(l / 2.0 + t, t / 2.0),
            },
        ];
        for r in walls.iter().chain(arena.obstacles.iter()) {
            world.insert(
                RigidBodyBuilder::fixed().translation(r.center),
                ColliderBuilder::cuboid(r.half.x, r.half.y)
                    .friction(0.0)
                    .restitution(0.0),
            );
        }
        let step_len = cfg.max_speed * world.integration_parameters.dt;
        let robots = robot_pos
            .iter()
            .map(|&p| {
                world
                    .insert(
                        RigidBodyBuilder::dynamic()
                            .translation(p)
                            .lock_rotations()
                            .soft_ccd_prediction(1.5 * step_len),
                        ColliderBuilder::ball(cfg.robot_radius)
                            .mass(cfg.robot_mass)
                            .friction(0.0)
                            .restitution(0.0),
                    )
                    .0
            })
            .collect();
        Self { world, robots }
    }

    /// Adds a dynamic disc (the evader).
    pub(crate) fn add_disc(
        &mut self,
        p: Vec2,
        radius: f32,
        mass: f32,
        ccd: f32,
    ) -> RigidBodyHandle {
        self.world
            .insert(
                RigidBodyBuilder::dynamic()
                    .translation(p)
                    .lock_rotations()
                    .soft_ccd_prediction(ccd),
                ColliderBuilder::ball(radius)
                    .mass(mass)
                    .friction(0.0)
                    .restitution(0.0),
            )
            .0
    }

    /// Adds the box: a kinematic square whose velocity the task sets.
    pub(crate) fn add_box(&mut self, p: Vec2, half: f32) -> (RigidBodyHandle, ColliderHandle) {
        self.world.insert(
            RigidBodyBuilder::kinematic_velocity_based()
                .translation(p)
                .lock_rotations(),
            ColliderBuilder::cuboid(half, half)
                .friction(0.0)
                .restitution(0.0),
        )
    }

    #[inline]
    pub(crate) fn position(&self, h: RigidBodyHandle) -> Vec2 {
        self.world.bodies[h].translation()
    }

    #[inline]
    pub(crate) fn velocity(&self, h: RigidBodyHandle) -> Vec2 {
        self.world.bodies[h].linvel()
    }

    #[inline]
    pub(crate) fn set_velocity(&mut self, h: RigidBodyHandle, v: Vec2) {
        self.world.bodies[h].set_linvel(v, true);
    }

    /// One physics sub-step.
    pub(crate) fn step(&mut self) {
        self.world.step();
    }
}
