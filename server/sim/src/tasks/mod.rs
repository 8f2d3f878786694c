//! The three cooperative tasks of paper §V-A. Each task owns its entities,
//! its reward, its metric and its task-state channel; the shared machinery
//! (arena, robots, physics, views) lives in [`crate::env`].

pub mod box_pushing;
pub mod coverage;
pub mod pursuit;

use crate::arena::Arena;
use crate::config::CommonConfig;
use crate::Vec2;

/// Read-only view of the robots and arena that a task needs each step.
pub(crate) struct Ctx<'a> {
    pub common: &'a CommonConfig,
    pub arena: &'a Arena,
    pub robot_pos: &'a [Vec2],
}

/// What a task reports after a physics step.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct TaskStep {
    pub reward: f32,
    pub terminated: bool,
}

pub use box_pushing::BoxPushing;
pub use coverage::Coverage;
pub use pursuit::Pursuit;

/// The per-episode state of whichever task an env runs.
#[derive(Debug, Clone)]
pub enum TaskState {
    /// Coverage grid.
    Coverage(Coverage),
    /// Evader.
    Pursuit(Pursuit),
    /// Box and goal zone.
    BoxPushing(BoxPushing),
}
