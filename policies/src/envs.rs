//! The environment interface of the learning workers.
//!
//! [`TrainEnv`] is the few operations a trainer or evaluator needs of a
//! batch, over the last step's outputs. Every batch is a `codimad-client`
//! `EnvBatch` (in-process [`LocalBatch`], HTTP, zenoh): [`ClientEnv`] holds
//! one and its last outputs; [`local_env`] builds the in-process one.

use codimad_client::LocalBatch;
use codimad_sim::{AutoresetMode, BatchConfig, EnvConfig, EpisodeInfo, View, ViewSet};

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
    /// `[M]` collision starts in the last step.
    fn collisions(&self) -> &[u32];
    /// Infos of the episodes that ended in the last step.
    fn final_info(&self) -> &[Option<EpisodeInfo>];
}

/// The in-process batch: the client's [`LocalBatch`] (the one in-process
/// implementation of `EnvBatch`) seen as a [`TrainEnv`].
pub type LocalEnv = ClientEnv<LocalBatch>;

/// A same_step in-process batch of `num_envs` envs of `env` rendering
/// `views`, env `i` at its creation seed `seed + i` (not reset again).
pub fn local_env(
    env: EnvConfig,
    num_envs: usize,
    seed: u64,
    views: ViewSet,
) -> PolicyResult<LocalEnv> {
    let batch = LocalBatch::from_config(BatchConfig {
        env,
        num_envs,
        seed,
        views,
        autoreset: AutoresetMode::SameStep,
    })
    .map_err(client_err)?;
    let obs = batch.observation();
    Ok(ClientEnv {
        batch,
        obs,
        last: Default::default(),
    })
}

/// Any `codimad-client` batch (in-process or over the network) as a
/// [`TrainEnv`]: the workers run unchanged against a remote server. The
/// batch must be in `same_step` autoreset mode.
pub struct ClientEnv<B: codimad_client::EnvBatch> {
    batch: B,
    obs: codimad_client::Observation,
    last: codimad_client::StepOutput,
}

impl<B: codimad_client::EnvBatch> ClientEnv<B> {
    /// Wraps a batch (resetting it with its creation seeds).
    pub fn new(mut batch: B) -> PolicyResult<Self> {
        if batch.spec().autoreset != AutoresetMode::SameStep {
            return Err(crate::PolicyError::Config(
                "workers need a same_step batch".into(),
            ));
        }
        let obs = batch.reset(None, None).map_err(client_err)?;
        Ok(Self {
            batch,
            obs,
            last: Default::default(),
        })
    }

    /// The wrapped batch.
    pub fn batch(&self) -> &B {
        &self.batch
    }
}

fn client_err(e: codimad_client::ClientError) -> crate::PolicyError {
    crate::PolicyError::Env(e.to_string())
}

fn view_of(o: &codimad_client::Observation, v: View) -> &[f32] {
    o.get(v).map(|t| t.data.as_slice()).unwrap_or(&[])
}

impl<B: codimad_client::EnvBatch> TrainEnv for ClientEnv<B> {
    fn num_envs(&self) -> usize {
        self.batch.num_envs()
    }
    fn n_robots(&self) -> usize {
        self.batch.n_robots()
    }
    fn state_dim(&self) -> usize {
        self.batch.spec().state_dim
    }
    fn reset(&mut self, seed: u64) -> PolicyResult<()> {
        let seeds: Vec<u64> = (0..self.num_envs() as u64)
            .map(|i| seed.wrapping_add(i))
            .collect();
        self.obs = self.batch.reset(Some(&seeds), None).map_err(client_err)?;
        self.last = Default::default();
        Ok(())
    }
    fn step(&mut self, actions: &[f32]) -> PolicyResult<()> {
        let mut out = self.batch.step(actions).map_err(client_err)?;
        self.obs = std::mem::take(&mut out.obs);
        self.last = out;
        Ok(())
    }
    fn view(&self, v: View) -> &[f32] {
        view_of(&self.obs, v)
    }
    fn final_view(&self, v: View) -> &[f32] {
        view_of(&self.last.final_obs, v)
    }
    fn reward(&self) -> &[f32] {
        &self.last.reward
    }
    fn terminated(&self) -> &[bool] {
        &self.last.terminated
    }
    fn truncated(&self) -> &[bool] {
        &self.last.truncated
    }
    fn collisions(&self) -> &[u32] {
        &self.last.collisions
    }
    fn final_info(&self) -> &[Option<EpisodeInfo>] {
        &self.last.final_info
    }
}
