//! The environment of the learning workers.
//!
//! There is one environment trait, `codimad-client`'s [`EnvBatch`]: the
//! in-process [`LocalBatch`], HTTP, zenoh and any decorator (the CLI's
//! episode recorder, the viewer's service session) implement it.
//! [`ClientEnv`] holds one batch and the outputs of its last step, which is
//! what a trainer or evaluator reads; the workers take a [`WorkerEnv`],
//! a `ClientEnv` over any batch, so they run unchanged in-process or remote.
//!
//! # Layout
//! - [`ClientEnv`]: a batch and its last step's outputs, reset with
//!   consecutive seeds, read by view.
//! - [`WorkerEnv`]: the type-erased `ClientEnv<dyn EnvBatch>` the workers
//!   take (a `&mut ClientEnv<B>` coerces to it).
//! - [`local_env`]: the in-process one.
//! - [`scripted_commands`]: the scripted team's commands for an in-process
//!   batch (the recorder's scripted teacher, MAPPO's warm start).

use codimad_client::{EnvBatch, LocalBatch, Observation, StepOutput};
use codimad_sim::{
    clip_command, AutoresetMode, BatchConfig, EnvConfig, EpisodeInfo, ScriptedTeam, Team, Vec2,
    View, ViewSet,
};

use crate::error::{PolicyError, PolicyResult};

/// The in-process batch: the client's [`LocalBatch`] (the one in-process
/// implementation of [`EnvBatch`]).
pub type LocalEnv = ClientEnv<LocalBatch>;

/// What the workers take: a [`ClientEnv`] over any batch.
pub type WorkerEnv<'a> = ClientEnv<dyn EnvBatch + 'a>;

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
    ClientEnv::at_creation(batch, obs)
}

/// A batch of M environments with N robots in `same_step` autoreset mode,
/// with the outputs of its last step. `B` is any [`EnvBatch`]
/// (in-process or over the network); `ClientEnv<B>` coerces to
/// [`WorkerEnv`].
pub struct ClientEnv<B: EnvBatch + ?Sized> {
    obs: Observation,
    last: StepOutput,
    batch: B,
}

impl<B: EnvBatch> ClientEnv<B> {
    /// Wraps a batch, resetting it with its creation seeds.
    pub fn new(mut batch: B) -> PolicyResult<Self> {
        same_step(&batch)?;
        let obs = batch.reset(None, None).map_err(client_err)?;
        Self::at_creation(batch, obs)
    }

    /// Wraps a batch that was created and not stepped, whose observations
    /// now are `obs` (no reset).
    pub fn at_creation(batch: B, obs: Observation) -> PolicyResult<Self> {
        same_step(&batch)?;
        Ok(Self {
            obs,
            last: StepOutput::default(),
            batch,
        })
    }
}

fn same_step<B: EnvBatch + ?Sized>(batch: &B) -> PolicyResult<()> {
    if batch.spec().autoreset == AutoresetMode::SameStep {
        Ok(())
    } else {
        Err(PolicyError::Config("workers need a same_step batch".into()))
    }
}

fn client_err(e: codimad_client::ClientError) -> PolicyError {
    PolicyError::Env(e.to_string())
}

fn view_of(o: &Observation, v: View) -> &[f32] {
    o.get(v).map(|t| t.data.as_slice()).unwrap_or(&[])
}

impl<B: EnvBatch + ?Sized> ClientEnv<B> {
    /// The wrapped batch.
    pub fn batch(&self) -> &B {
        &self.batch
    }
    /// M.
    pub fn num_envs(&self) -> usize {
        self.batch.num_envs()
    }
    /// N.
    pub fn n_robots(&self) -> usize {
        self.batch.n_robots()
    }
    /// Length of one env's global state vector.
    pub fn state_dim(&self) -> usize {
        self.batch.spec().state_dim
    }
    /// Resets every env, env `i` with seed `seed + i`.
    pub fn reset(&mut self, seed: u64) -> PolicyResult<()> {
        let seeds: Vec<u64> = (0..self.num_envs() as u64)
            .map(|i| seed.wrapping_add(i))
            .collect();
        self.obs = self.batch.reset(Some(&seeds), None).map_err(client_err)?;
        self.last = StepOutput::default();
        Ok(())
    }
    /// Steps with `[M, N, 2]` velocity commands.
    pub fn step(&mut self, actions: &[f32]) -> PolicyResult<()> {
        let mut out = self.batch.step(actions).map_err(client_err)?;
        // Every per-env vector has M entries, so that the workers may index
        // them by env (a remote server that answers otherwise is refused).
        let m = self.batch.num_envs();
        let lens = [
            out.reward.len(),
            out.terminated.len(),
            out.truncated.len(),
            out.collisions.len(),
            out.final_info.len(),
        ];
        if lens.iter().any(|&l| l != m) {
            return Err(PolicyError::Env(format!(
                "a step answer for {m} envs has per-env vectors of lengths {lens:?} (reward, terminated, truncated, collisions, final_info)"
            )));
        }
        self.obs = std::mem::take(&mut out.obs);
        self.last = out;
        Ok(())
    }
    /// The current observation of a view (`[M, N, C, 32, 32]` or `[M, S]`;
    /// empty when the batch does not render it).
    pub fn view(&self, v: View) -> &[f32] {
        view_of(&self.obs, v)
    }
    /// The final observation of envs whose episode ended in the last step
    /// (rows of the other envs are zero; empty when none ended).
    pub fn final_view(&self, v: View) -> &[f32] {
        view_of(&self.last.final_obs, v)
    }
    /// `[M]` team rewards of the last step.
    pub fn reward(&self) -> &[f32] {
        &self.last.reward
    }
    /// Whether env `e`'s episode ended at the last step (terminated or
    /// truncated; false before the first step and for an env out of range).
    pub fn ended(&self, e: usize) -> bool {
        self.last.terminated.get(e).copied().unwrap_or(false)
            || self.last.truncated.get(e).copied().unwrap_or(false)
    }
    /// `[M]` termination flags of the last step.
    pub fn terminated(&self) -> &[bool] {
        &self.last.terminated
    }
    /// `[M]` truncation flags of the last step.
    pub fn truncated(&self) -> &[bool] {
        &self.last.truncated
    }
    /// `[M]` collision starts in the last step.
    pub fn collisions(&self) -> &[u32] {
        &self.last.collisions
    }
    /// Infos of the episodes that ended in the last step.
    pub fn final_info(&self) -> &[Option<EpisodeInfo>] {
        &self.last.final_info
    }
}

/// The commands of the scripted team `team` for every env of `env` now,
/// `[M, N, 2]` in world units, norm-clipped to `max_speed` as the env
/// executes them ([`clip_command`]). The team reads the privileged simulation
/// state, so `env` must run in this process.
pub fn scripted_commands(env: &WorkerEnv<'_>, team: ScriptedTeam) -> PolicyResult<Vec<f32>> {
    let vec = env.batch().simulation().ok_or_else(|| {
        PolicyError::Config(
            "the scripted team reads the simulation, so it needs the in-process backend, \
             not a server"
                .into(),
        )
    })?;
    let n2 = vec.n_robots() * 2;
    let mut act = vec![0.0f32; vec.num_envs() * n2];
    for (e, out) in vec.envs().iter().zip(act.chunks_exact_mut(n2)) {
        // Copy: the scripted team keeps no state between steps.
        let mut t = team;
        t.act(e, out);
    }
    Ok(clip_norm(act, vec.config().env.common.max_speed))
}

/// Commands in arena units, each `[vx, vy]` as the env executes it
/// ([`clip_command`]).
pub(crate) fn clip_norm(mut act: Vec<f32>, vmax: f32) -> Vec<f32> {
    for a in act.chunks_exact_mut(2) {
        let v = clip_command(Vec2::new(a[0], a[1]), vmax);
        (a[0], a[1]) = (v.x, v.y);
    }
    act
}
