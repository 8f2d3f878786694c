//! Recurrent MAPPO (Yu et al. 2022) for the privileged oracle and the
//! MAPPO-Local baseline: shared actor across robots, centralised critic on
//! the global state (CTDE).

pub mod config;
pub mod gae;
pub mod model;
pub mod trainer;
pub mod value_norm;

pub use config::{ActorKind, MappoConfig};
pub use model::{MappoModel, ObsLayout};
pub use trainer::{
    clipped_value_loss, evaluate, huber, ppo_policy_loss, train, EvalSummary, IterStats, RunSpec,
};
pub use value_norm::ValueNorm;
