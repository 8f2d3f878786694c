//! The CoDiMAD simulation core: the paper's three cooperative tasks on
//! rapier2d, with oracle and student views, batched and reproducible.
//!
//! ```
//! use codimad_sim::{AutoresetMode, BatchConfig, EnvConfig, TaskKind, VecEnv, View, ViewSet};
//!
//! let cfg = BatchConfig {
//!     env: EnvConfig::new(TaskKind::Coverage),
//!     num_envs: 4,
//!     seed: 0,
//!     views: ViewSet::student(),
//!     autoreset: AutoresetMode::NextStep,
//! };
//! let mut batch = VecEnv::new(cfg).unwrap();
//! let actions = vec![10.0f32; 4 * 3 * 2]; // [M, N, 2]
//! batch.step(&actions).unwrap();
//! assert_eq!(batch.buffers().view(View::Student).len(), 4 * 3 * 4 * 32 * 32);
//! ```
//!
//! # Layout
//! - [`config`]: every task parameter, with documented defaults.
//! - [`env`](mod@env): one environment (physics, reward, views of one episode).
//! - [`batch`]: M environments stepped in parallel into preallocated buffers.
//! - [`obs`]: the views and grid conventions.
//! - [`bits`]: the student view rendered straight into its exact bit form.
//! - [`tasks`]: coverage, pursuit-evasion, box pushing.
//! - [`scripted`]: heuristic and random teams.
//! - [`arena`], [`rng`]: obstacles, occupancy and the seedable generator.
//! - [`files`]: whole-file writes (temporary file, then rename), for every
//!   crate that writes checkpoints, datasets, figures or replays.
//!
//! No networking here: the server crate puts HTTP and zenoh on top.

pub mod arena;
pub mod batch;
pub mod bits;
pub mod config;
pub mod env;
pub mod error;
pub mod files;
pub mod obs;
mod physics;
pub mod rng;
pub mod rollout;
pub mod scripted;
pub mod tasks;

/// 2D vector type (glam's `Vec2`, as used by rapier2d).
pub type Vec2 = rapier2d::math::Vector;

pub use arena::{Arena, Rect};
pub use batch::{AutoresetMode, BatchConfig, Buffers, VecEnv, MAX_ENVS};
pub use bits::{BitPlane, StudentBits, StudentForm};
pub use config::{
    BoxConfig, CommonConfig, CoverageConfig, EnvConfig, PursuitConfig, PushNormal, TaskKind,
    TaskParams, MAX_ROBOTS,
};
pub use env::{clip_command, Env, EpisodeInfo, StepOutcome};
pub use error::{SimError, SimResult};
/// The array crate of [`VecEnv::obs_array`], re-exported so that users
/// name the same version.
pub use ndarray;
pub use obs::{read_velocity, View, ViewSet, CELLS, GRID};
pub use rollout::{rollout_team, RolloutSummary, TeamKind, TeamSpec};
pub use scripted::{RandomTeam, ScriptedTeam, Team};
pub use tasks::TaskState;
