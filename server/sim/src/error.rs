//! The one error type of the simulation crate.

use thiserror::Error;

/// Everything that can go wrong when configuring or stepping environments.
///
/// Every variant names what was wrong; a step or reset that returns an error
/// leaves every environment exactly as it was.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum SimError {
    /// A configuration value is out of its allowed range.
    #[error("invalid config: {field}: {reason}")]
    InvalidConfig {
        /// Dotted path of the offending field, e.g. `common.n_robots`.
        field: String,
        /// What the allowed values are.
        reason: String,
    },
    /// A config override could not be parsed (unknown key, wrong type, ...).
    #[error("invalid config override: {0}")]
    ConfigParse(String),
    /// The task name is not one of `coverage`, `pursuit`, `box`.
    #[error("unknown task `{0}` (expected one of: coverage, pursuit, box)")]
    UnknownTask(String),
    /// An array has the wrong number of elements.
    #[error("wrong shape for {what}: expected {expected} values, got {got}")]
    Shape {
        /// Which argument (`actions`, `seeds`, `mask`).
        what: &'static str,
        /// The expected element count.
        expected: usize,
        /// The element count received.
        got: usize,
    },
    /// An action component is NaN or infinite.
    #[error("non-finite action at env {env}, robot {robot}, component {component}: {value}")]
    NonFiniteAction {
        /// Environment index in the batch.
        env: usize,
        /// Robot index in the environment.
        robot: usize,
        /// 0 for vx, 1 for vy.
        component: usize,
        /// The offending value.
        value: f32,
    },
    /// A name (of an autoreset mode, a team, a view) is not one of those
    /// this build knows.
    #[error("unknown {what} `{name}` (expected {expected})")]
    UnknownName {
        /// What was named: `autoreset mode`, `team`, `view`.
        what: &'static str,
        /// The name given.
        name: String,
        /// The names accepted.
        expected: &'static str,
    },
    /// With autoreset disabled, an environment whose episode has ended was stepped.
    #[error("env {0} has finished its episode and autoreset is disabled: reset it (with a mask) before stepping")]
    NeedsReset(usize),
}

/// Result alias of the simulation crate.
pub type SimResult<T> = Result<T, SimError>;
