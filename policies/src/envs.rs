//! The environment interface of the learning workers.
//!
//! [`TrainEnv`] is the few operations a trainer or evaluator needs of a
//! batch; it is implemented for the in-process [`VecEnv`] here and for the
//! network clients by `codimad-client`.

use codimad_sim::{AutoresetMode, BatchConfig, EnvConfig, EpisodeInfo, VecEnv, View, ViewSet};

use crate::error::PolicyResult;

/// A batch of M environments with N robots, in SameStep autoreset mode.
pub trait TrainEnv {
    /// M.
    fn num_envs(&self) -> usize;
    /// N.
    fn n_robots(&self) -> usize;
    /// Length of one env's global state vector.
    fn state_dim(&self) -> usize;
    /// Resets every env, env `i` with seed `seed + i`.
    fn reset(&mut self, seed: u64) -> PolicyResult<()>;
    /// Steps with `[M, N, 2]` velocity commands.
    fn step(&mut self, actions: &[f32]) -> PolicyResult<()>;
    /// The current observation of a view (`[M, N, C, 32, 32]` or `[M, S]`).
    fn view(&self, v: View) -> &[f32];
    /// The final observation of envs whose episode ended in the last step.
    fn final_view(&self, v: View) -> &[f32];
    /// `[M]` team rewards of the last step.
    fn reward(&self) -> &[f32];
    /// `[M]` termination flags of the last step.
    fn terminated(&self) -> &[bool];
    /// `[M]` truncation flags of the last step.
    fn truncated(&self) -> &[bool];
    /// Infos of the episodes that ended in the last step.
    fn final_info(&self) -> &[Option<EpisodeInfo>];
}

/// The in-process batch.
pub struct LocalEnv {
    inner: VecEnv,
}

impl LocalEnv {
    /// A SameStep batch of `num_envs` envs of `env` rendering `views`.
    pub fn new(env: EnvConfig, num_envs: usize, seed: u64, views: ViewSet) -> PolicyResult<Self> {
        Ok(Self {
            inner: VecEnv::new(BatchConfig {
                env,
                num_envs,
                seed,
                views,
                autoreset: AutoresetMode::SameStep,
            })?,
        })
    }

    /// The wrapped batch.
    pub fn inner(&self) -> &VecEnv {
        &self.inner
    }
}

impl TrainEnv for LocalEnv {
    fn num_envs(&self) -> usize {
        self.inner.num_envs()
    }
    fn n_robots(&self) -> usize {
        self.inner.n_robots()
    }
    fn state_dim(&self) -> usize {
        self.inner.state_dim()
    }
    fn reset(&mut self, seed: u64) -> PolicyResult<()> {
        Ok(self.inner.reset_seeded(seed)?)
    }
    fn step(&mut self, actions: &[f32]) -> PolicyResult<()> {
        Ok(self.inner.step(actions)?)
    }
    fn view(&self, v: View) -> &[f32] {
        self.inner.buffers().view(v)
    }
    fn final_view(&self, v: View) -> &[f32] {
        self.inner.final_obs().view(v)
    }
    fn reward(&self) -> &[f32] {
        &self.inner.buffers().reward
    }
    fn terminated(&self) -> &[bool] {
        &self.inner.buffers().terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.inner.buffers().truncated
    }
    fn final_info(&self) -> &[Option<EpisodeInfo>] {
        self.inner.final_info()
    }
}
