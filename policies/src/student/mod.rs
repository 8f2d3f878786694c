//! Stages 2 and 3 of the paper (§IV-B, §IV-C): the oracle dataset and the
//! students distilled from it: CoDiMAD (CNN-GRU encoder + conditional DDPM,
//! DDIM sampling), BC-RNN (same encoder, MSE head) and CoDiMAD w/o RNN.

pub mod dataset;
pub mod fused;
pub mod model;
pub mod schedule;
pub mod train;

pub use fused::FusedStudent;
pub use model::{
    ddim_sample, diffusion_loss, diffusion_loss_rows, sample_actions, BcHead, InitialNoise,
    NoiseMode, NoisePredictor, NoiseSpec, StudentConfig, StudentEncoder, StudentKind, StudentObs,
};
pub use schedule::{Schedule, ScheduleConfig};
pub use train::{train_student, EpochStats, StudentMeta, StudentPolicy};
