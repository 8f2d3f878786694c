//! The in-process back end: a `VecEnv` in this process, no serialisation.

use codimad_proto::{codec, BatchInfo, CreateBatch, Observation, StepOutput};
use codimad_sim::{BatchConfig, VecEnv};

use crate::{ClientResult, EnvBatch};

/// A batch simulated in this process.
pub struct LocalBatch {
    env: VecEnv,
    info: BatchInfo,
}

impl LocalBatch {
    /// Builds a batch from the same request a server takes. Its spec
    /// reports the requested `obs_encoding`, which changes nothing here:
    /// nothing is encoded in process.
    pub fn new(req: CreateBatch) -> ClientResult<Self> {
        let env = VecEnv::new(req.batch_config()?)?;
        let mut info = BatchInfo::of("local".into(), &env);
        info.obs_encoding = req.obs_encoding;
        Ok(Self { env, info })
    }

    /// Builds a batch from a simulation config (as [`Self::new`] once the
    /// request is parsed).
    pub fn from_config(cfg: BatchConfig) -> ClientResult<Self> {
        let env = VecEnv::new(cfg)?;
        let info = BatchInfo::of("local".into(), &env);
        Ok(Self { env, info })
    }

    /// The observations now, without a reset (after creation: those of
    /// the creation seeds).
    pub fn observation(&self) -> Observation {
        codec::observation(&self.env)
    }

    /// The simulation, for inspection.
    pub fn vec_env(&self) -> &VecEnv {
        &self.env
    }
}

impl std::fmt::Debug for LocalBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalBatch")
            .field("info", &self.info)
            .finish()
    }
}

impl EnvBatch for LocalBatch {
    fn spec(&self) -> &BatchInfo {
        &self.info
    }

    fn simulation(&self) -> Option<&VecEnv> {
        Some(&self.env)
    }

    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation> {
        self.env.reset(seeds, mask)?;
        Ok(codec::observation(&self.env))
    }

    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput> {
        self.env.step(actions)?;
        Ok(codec::step_output(&self.env))
    }
}
