//! CoDiMAD's learning workers on candle (CPU): the recurrent MAPPO oracle
//! and the MAPPO-Local baseline (paper §IV-A).
//!
//! # Layout
//! - [`nn`]: layers sized for candle's CPU budget (patch-embedding encoder,
//!   a GRU cell with masks, MLPs), seeded initialisation, gradient clipping.
//! - [`mappo`]: model, buffers, GAE, value normalisation, the trainer
//!   (with its optional warm start from the scripted team).
//! - [`envs`]: the environment interface the workers drive, and the
//!   scripted team's commands for an in-process batch.
//! - `files` (crate-private): whole-file writes of checkpoints, metrics and
//!   datasets.
//!
//! Workers step a batch through an [`envs::WorkerEnv`] (any
//! `codimad-client` batch), so the same trainer can run in-process or
//! remote. Only the scripted team reads the simulation itself (the
//! recorder's scripted teacher, MAPPO's warm start), through
//! [`envs::scripted_commands`], and so only on an in-process batch.

pub mod envs;
pub mod error;
pub mod eval;
mod files;
pub mod mappo;
pub mod nn;
pub mod optim;
pub mod student;

pub use error::{PolicyError, PolicyResult};
