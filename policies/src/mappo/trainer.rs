//! Collection, the recurrent PPO update, deterministic evaluation, metrics
//! and checkpoints, and the optional warm start from the scripted team
//! (`MappoConfig::demo_iterations`: the team acts, the actor regresses on
//! its actions).
//!
//! # Layout
//! - [`train`]: the loop (collect, advantages, update, log), over a
//!   private `TrainRun` that holds the model, optimisers and carried state.
//! - [`evaluate`]: deterministic episodes of an actor.
//! - [`ppo_policy_loss`], [`clipped_value_loss`], [`huber`]: the losses.
//! - [`IterStats`], [`EvalSummary`]: the lines of `metrics.jsonl`.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use codimad_sim::rng::SimRng;
use codimad_sim::{EnvConfig, EpisodeInfo, ScriptedTeam, View, CELLS};
use serde::{Deserialize, Serialize};

use crate::envs::{scripted_commands, WorkerEnv};
use crate::error::{io_err, PolicyError, PolicyResult};
use crate::files::{write_atomic, write_json_atomic};
use crate::mappo::config::{ActorKind, MappoConfig};
use crate::mappo::gae::gae;
use crate::mappo::model::{MappoModel, ModelMeta};
use crate::mappo::value_norm::ValueNorm;
use crate::nn::{clip_grad_norm, gaussian_log_prob};
use crate::optim::{AdamParams, AdamW};

/// Deterministic evaluation results.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean task metric.
    pub metric_mean: f64,
    /// Std of the per-episode metric.
    pub metric_std: f64,
    /// Successful episodes, %.
    pub success_rate: f64,
    /// Mean collisions per episode.
    pub collisions_mean: f64,
    /// Mean episode return.
    pub return_mean: f64,
}

impl EvalSummary {
    fn from_infos(infos: &[EpisodeInfo]) -> Self {
        let s = codimad_sim::RolloutSummary::from_infos(infos);
        Self {
            episodes: s.episodes,
            metric_mean: s.metric_mean,
            metric_std: s.metric_std,
            success_rate: s.success_rate,
            collisions_mean: s.collisions_mean,
            return_mean: s.return_mean,
        }
    }
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IterStats {
    /// Iteration (1-based).
    pub iteration: usize,
    /// A warm-start iteration: the scripted team acted, the episode figures
    /// are its, and `policy_loss` is the actor's regression loss.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub demo: bool,
    /// Env steps so far.
    pub env_steps: u64,
    /// Env steps per second of this iteration (collection + update).
    pub steps_per_s: f64,
    /// Episodes that ended during collection.
    pub episodes: usize,
    /// Their mean return (NaN when none ended).
    pub mean_return: f64,
    /// Their mean task metric.
    pub metric_mean: f64,
    /// Their success rate, %.
    pub success_rate: f64,
    /// Their mean collisions.
    pub collisions_mean: f64,
    /// PPO policy loss (last epoch mean).
    pub policy_loss: f64,
    /// Value loss (last epoch mean).
    pub value_loss: f64,
    /// Policy entropy.
    pub entropy: f64,
    /// Approximate KL(old || new) (last epoch mean).
    pub approx_kl: f64,
    /// Fraction of clipped ratios (last epoch mean).
    pub clip_frac: f64,
    /// Actor gradient norm before clipping (last mini-batch).
    pub actor_grad_norm: f64,
    /// Seconds spent collecting (env steps + actor/critic forward).
    pub collect_s: f64,
    /// Seconds spent in the PPO update.
    pub update_s: f64,
    /// Wall seconds since the run started (across resumes).
    pub wall_s: f64,
    /// Deterministic evaluation, on evaluation iterations.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eval: Option<EvalSummary>,
}

/// What `--resume` needs besides the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    iteration: usize,
    env_steps: u64,
    value_norm: ValueNorm,
    wall_s: f64,
    seed: u64,
}

/// Rollout storage of one iteration, time-major `[T, K]` with K = M * N.
struct Rollout {
    obs: Vec<f32>,
    h0: Vec<f32>,
    masks: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
    critic_in: Vec<f32>,
}

fn critic_input(state: &[f32], m: usize, n: usize, s: usize, out: &mut Vec<f32>) {
    out.clear();
    for e in 0..m {
        for a in 0..n {
            out.extend_from_slice(&state[e * s..(e + 1) * s]);
            out.extend((0..n).map(|j| (j == a) as u8 as f32));
        }
    }
}

/// PPO's clipped surrogate: `-mean(min(r A, clip(r, 1-ε, 1+ε) A))` with
/// `r = exp(logp - old_logp)`; returns the loss and the ratios.
pub fn ppo_policy_loss(
    lp: &Tensor,
    old_lp: &Tensor,
    adv: &Tensor,
    clip: f32,
) -> candle_core::Result<(Tensor, Tensor)> {
    let ratio = (lp - old_lp)?.exp()?;
    let s1 = (&ratio * adv)?;
    let s2 = (ratio.clamp(1.0 - clip, 1.0 + clip)? * adv)?;
    Ok((s1.minimum(&s2)?.mean_all()?.neg()?, ratio))
}

/// The reference code's clipped value loss: `mean(max(H(R - V), H(R - V_clip)))`
/// with `V_clip = V_old + clip(V - V_old, -ε, ε)` and H the Huber loss.
pub fn clipped_value_loss(
    v: &Tensor,
    old_v: &Tensor,
    ret: &Tensor,
    clip: f32,
    delta: f32,
) -> candle_core::Result<Tensor> {
    let v_clip = (old_v + (v - old_v)?.clamp(-clip, clip)?)?;
    let e1 = huber(&(ret - v)?, delta)?;
    let e2 = huber(&(ret - &v_clip)?, delta)?;
    e1.maximum(&e2)?.mean_all()
}

/// Huber loss `0.5 x²` for `|x| <= δ`, `δ (|x| - δ/2)` beyond.
pub fn huber(x: &Tensor, delta: f32) -> candle_core::Result<Tensor> {
    let a = x.abs()?;
    let quad = a.clamp(0.0f32, delta)?;
    let lin = (&a - &quad)?;
    (quad.sqr()? * 0.5)? + (lin * delta as f64)?
}

fn scalar(t: &Tensor) -> PolicyResult<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// Runs the actor deterministically (Gaussian mean) for `episodes` episodes:
/// rounds of `env.num_envs()` envs, each contributing its first episode
/// (seeds `seed + round * M + i`). Returns one info per episode.
pub fn evaluate(
    model: &MappoModel,
    env: &mut WorkerEnv<'_>,
    episodes: usize,
    seed: u64,
) -> PolicyResult<Vec<EpisodeInfo>> {
    crate::eval::evaluate_on(
        &mut crate::eval::MappoController::new(model),
        env,
        episodes,
        seed,
        &mut |_| {},
    )
}

/// Salt of the run's sampling generator, reseeded at every (re)start as
/// `seed ^ iteration * RNG_SALT`.
const RNG_SALT: u64 = 0x9E37_79B9;

/// The training batch restarts at seed `seed + RESET_STRIDE * iteration`.
const RESET_STRIDE: u64 = 1_000_003;

/// The deterministic evaluations use seeds from `EVAL_SEED_SALT ^ seed`.
const EVAL_SEED_SALT: u64 = 1_000_000_007;

/// The actor's and the critic's Adam moments in a checkpoint.
const ADAM_ACTOR: &str = "adam_actor.safetensors";
const ADAM_CRITIC: &str = "adam_critic.safetensors";

/// What a MAPPO run trains and where it writes.
#[derive(Debug, Clone, Copy)]
pub struct RunSpec<'a> {
    /// The task config (its `max_speed` scales the actions).
    pub env_cfg: &'a EnvConfig,
    /// Oracle or Local actor.
    pub kind: ActorKind,
    /// The hyperparameters.
    pub cfg: &'a MappoConfig,
    /// The run seed (weights, sampling, env seeds).
    pub seed: u64,
    /// Run folder: `metrics.jsonl`, `checkpoint/`.
    pub out_dir: &'a Path,
    /// Continue from `out_dir/checkpoint`.
    pub resume: bool,
}

/// Trains a MAPPO actor on `env` (which must render `ObsLayout::views`),
/// writing checkpoints and `metrics.jsonl` into `spec.out_dir`; with
/// `spec.resume`, continues from `out_dir/checkpoint`. `on_iter` sees every
/// iteration's figures.
pub fn train(
    env: &mut WorkerEnv<'_>,
    eval_env: &mut WorkerEnv<'_>,
    spec: &RunSpec<'_>,
    on_iter: &mut dyn FnMut(&IterStats),
) -> PolicyResult<MappoModel> {
    let mut run = TrainRun::open(env, spec)?;
    run.restart(env)?;
    while run.state.iteration < run.total_iters {
        let it_start = Instant::now();
        let (ro, ended) = run.collect(env)?;
        let collect_s = it_start.elapsed().as_secs_f64();
        let update_start = Instant::now();
        let (adv, ret) = run.advantages(env, &ro)?;
        let upd = run.update(&ro, &adv, &ret)?;
        let times = Times {
            iteration: it_start,
            collect_s,
            update_s: update_start.elapsed().as_secs_f64(),
        };
        let checkpointed = run.log(eval_env, &ended, &upd, &times, on_iter)?;
        if checkpointed && run.state.iteration < run.total_iters {
            // Go on exactly as a run resumed from this checkpoint would.
            run.restart(env)?;
        }
    }
    Ok(run.model)
}

/// Loss figures of one PPO update (means over the last epoch's mini-batches).
struct UpdateStats {
    policy_loss: f64,
    value_loss: f64,
    approx_kl: f64,
    clip_frac: f64,
    actor_grad_norm: f64,
}

/// The actor's loss on one mini-batch, what `metrics.jsonl` reports of it
/// (`policy_loss`: the surrogate without the entropy bonus, or the warm
/// start's regression loss) and, after the warm start, PPO's new
/// log-densities and ratios.
struct ActorLoss {
    loss: Tensor,
    reported: Tensor,
    ppo: Option<(Tensor, Tensor)>,
}

/// When an iteration began and how long its two halves took.
struct Times {
    iteration: Instant,
    collect_s: f64,
    update_s: f64,
}

/// One training run: the model, its optimisers and the state carried from
/// iteration to iteration (hidden states, masks, the sampling generator).
struct TrainRun<'a> {
    spec: RunSpec<'a>,
    cfg: &'a MappoConfig,
    model: MappoModel,
    state: TrainState,
    meta: ModelMeta,
    opt_a: AdamW,
    opt_c: AdamW,
    actor_vars: Vec<Var>,
    critic_vars: Vec<Var>,
    metrics: std::fs::File,
    metrics_path: std::path::PathBuf,
    ckpt: std::path::PathBuf,
    rng: SimRng,
    /// The warm start's scripted team, if the config asks for one.
    demo: Option<ScriptedTeam>,
    /// (M, N, state length).
    dims: (usize, usize, usize),
    h: Vec<f32>,
    mask: Vec<f32>,
    buf_obs: Vec<f32>,
    buf_ci: Vec<f32>,
    total_iters: usize,
    run_start: Instant,
}

/// The `model.json` a resumed run writes: this run's `meta` with the
/// network's shape of the checkpoint's (`saved`), whose weights it goes on
/// training. A checkpoint of another actor kind, team size or state length
/// cannot go on here and is refused.
fn resumed_meta(meta: ModelMeta, saved: &ModelMeta, ckpt: &Path) -> PolicyResult<ModelMeta> {
    let refuse = |what: String| {
        Err(PolicyError::Config(format!(
            "--resume: the checkpoint in {} {what}, so this run cannot go on from it",
            ckpt.display()
        )))
    };
    if saved.kind != meta.kind {
        return refuse(format!(
            "is a run of the {} actor and this one of the {} actor",
            saved.kind.name(),
            meta.kind.name()
        ));
    }
    if (saved.n_robots, saved.state_dim) != (meta.n_robots, meta.state_dim) {
        return refuse(format!(
            "has {} robots and a state of {} values, this env {} and {}",
            saved.n_robots, saved.state_dim, meta.n_robots, meta.state_dim
        ));
    }
    Ok(ModelMeta {
        config: meta.config.with_network_of(&saved.config),
        ..meta
    })
}

impl<'a> TrainRun<'a> {
    /// A new run, or the one checkpointed in `out_dir` when resuming.
    fn open(env: &WorkerEnv<'_>, spec: &RunSpec<'a>) -> PolicyResult<Self> {
        let cfg = spec.cfg;
        cfg.validate()?;
        let demo = cfg.demo_team()?;
        let (m, n, s) = (env.num_envs(), env.n_robots(), env.state_dim());
        let ckpt = spec.out_dir.join("checkpoint");
        let resumed = if spec.resume && ckpt.join("model.json").exists() {
            Some(load_state(&ckpt)?)
        } else {
            None
        };
        let done_iters = resumed.as_ref().map_or(0, |s| s.iteration);
        if demo.is_some() && done_iters < cfg.demo_iterations && env.batch().simulation().is_none()
        {
            return Err(PolicyError::Config(
                "the warm start (demo_iterations > 0) follows the scripted team, which reads \
                 the simulation: train it in-process (no --server), or set demo_iterations to 0"
                    .into(),
            ));
        }
        std::fs::create_dir_all(spec.out_dir).map_err(io_err(spec.out_dir))?;
        let meta = ModelMeta {
            kind: spec.kind,
            config: cfg.clone(),
            state_dim: s,
            n_robots: n,
            env: spec.env_cfg.clone(),
        };
        let (mut model, state, meta) = match resumed {
            Some(state) => {
                let (model, saved) = MappoModel::load(&ckpt)?;
                let meta = resumed_meta(meta, &saved, &ckpt)?;
                (model, state, meta)
            }
            None => {
                let model = MappoModel::new(spec.kind, cfg, s, n, spec.seed)?;
                (model, TrainState::new(spec.seed), meta)
            }
        };
        model.max_speed = spec.env_cfg.common.max_speed;
        let adam = |lr: f64| AdamParams {
            eps: cfg.adam_eps,
            ..AdamParams::new(lr, 0.0)
        };
        let actor_vars: Vec<Var> = model.actor_vars.all_vars();
        let critic_vars: Vec<Var> = model.critic_vars.all_vars();
        let mut opt_a = AdamW::new(&model.actor_vars, adam(cfg.actor_lr))?;
        let mut opt_c = AdamW::new(&model.critic_vars, adam(cfg.critic_lr))?;
        if spec.resume && state.iteration > 0 {
            // Checkpoints of older versions have no moments: start from zero.
            for (opt, name) in [(&mut opt_a, ADAM_ACTOR), (&mut opt_c, ADAM_CRITIC)] {
                let path = ckpt.join(name);
                if path.exists() {
                    opt.load(&path)?;
                }
            }
        }
        let metrics_path = spec.out_dir.join("metrics.jsonl");
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(spec.resume)
            .write(true)
            .truncate(!spec.resume)
            .open(&metrics_path)
            .map_err(io_err(&metrics_path))?;
        let k = m * n;
        let hdim = model.actor.hidden();
        let rng = SimRng::new(spec.seed);
        let total_iters = cfg.total_env_steps.div_ceil((m * cfg.rollout_len) as u64) as usize;
        let run_start = Instant::now() - std::time::Duration::from_secs_f64(state.wall_s);
        Ok(Self {
            spec: *spec,
            cfg,
            model,
            state,
            meta,
            opt_a,
            opt_c,
            actor_vars,
            critic_vars,
            metrics,
            metrics_path,
            ckpt,
            rng,
            demo,
            dims: (m, n, s),
            h: vec![0.0f32; k * hdim],
            mask: vec![0.0f32; k],
            buf_obs: Vec::new(),
            buf_ci: Vec::new(),
            total_iters,
            run_start,
        })
    }

    /// Where a run starts, and where it goes on after every checkpoint:
    /// the batch reset with seeds `seed + RESET_STRIDE * iteration`, the
    /// sampling generator reseeded, hidden states and masks zero. A run
    /// resumed from a checkpoint therefore goes on exactly as the
    /// uninterrupted run did (the Adam moments and ValueNorm are in the
    /// checkpoint too).
    fn restart(&mut self, env: &mut WorkerEnv<'_>) -> PolicyResult<()> {
        let it = self.state.iteration as u64;
        let seed = self.spec.seed;
        self.rng = SimRng::new(seed ^ it.wrapping_mul(RNG_SALT));
        env.reset(seed.wrapping_add(RESET_STRIDE.wrapping_mul(it)))?;
        self.h.fill(0.0);
        self.mask.fill(0.0);
        Ok(())
    }

    /// The scripted team while the warm start lasts (the iteration being
    /// run is one of the first `demo_iterations`).
    fn demo_now(&self) -> Option<ScriptedTeam> {
        self.demo
            .filter(|_| self.state.iteration < self.cfg.demo_iterations)
    }

    /// The critic's values of the (state, robot id) rows in `ci`.
    fn values(&self, ci: &[f32]) -> PolicyResult<Vec<f32>> {
        let k = ci.len() / self.model.critic_in;
        let x = Tensor::from_slice(ci, (k, self.model.critic_in), &Device::Cpu)?;
        Ok(self.model.critic.forward(&x)?.to_vec1::<f32>()?)
    }

    /// Collects one rollout of `rollout_len` steps, sampling the actor (or,
    /// in the warm start, taking the scripted team's actions, normalised by
    /// `max_speed`); also returns the infos of the episodes that ended.
    fn collect(&mut self, env: &mut WorkerEnv<'_>) -> PolicyResult<(Rollout, Vec<EpisodeInfo>)> {
        let dev = Device::Cpu;
        let (m, n, s) = self.dims;
        let k = m * n;
        let t_len = self.cfg.rollout_len;
        let c = self.model.layout.channels();
        let (obs_len, hdim, ci) = (c * CELLS, self.model.actor.hidden(), self.model.critic_in);
        let mut ro = Rollout {
            obs: Vec::with_capacity(t_len * k * obs_len),
            h0: Vec::with_capacity(t_len * k * hdim),
            masks: Vec::with_capacity(t_len * k),
            actions: Vec::with_capacity(t_len * k * 2),
            logp: Vec::with_capacity(t_len * k),
            values: Vec::with_capacity(t_len * k),
            rewards: Vec::with_capacity(t_len * k),
            dones: Vec::with_capacity(t_len * k),
            critic_in: Vec::with_capacity(t_len * k * ci),
        };
        let mut ended: Vec<EpisodeInfo> = Vec::new();
        let log_std: Vec<f32> = self.model.actor.log_std.to_vec1::<f32>()?;
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        for _t in 0..t_len {
            self.model.layout.assemble(&*env, &mut self.buf_obs);
            critic_input(env.view(View::State), m, n, s, &mut self.buf_ci);
            let grid = (k, c, codimad_sim::GRID, codimad_sim::GRID);
            let x = Tensor::from_slice(&self.buf_obs, grid, &dev)?;
            let ht = Tensor::from_slice(&self.h, (k, hdim), &dev)?;
            let mk = Tensor::from_slice(&self.mask, (k, 1), &dev)?;
            let (mean, h2) = self.model.actor.step(&x, &ht, &mk)?;
            let v = self.values(&self.buf_ci)?;
            let mean = mean.flatten_all()?.to_vec1::<f32>()?;
            let (u, lp) = match self.demo_now() {
                Some(team) => {
                    let vmax = self.model.max_speed;
                    let u: Vec<f32> = scripted_commands(env, team)?
                        .iter()
                        .map(|a| a / vmax)
                        .collect();
                    // The warm start's update reads no log-density.
                    (u, vec![f32::NAN; k])
                }
                None => self.sample(&mean, &std, &log_std),
            };
            ro.obs.extend_from_slice(&self.buf_obs);
            ro.h0.extend_from_slice(&self.h);
            ro.masks.extend_from_slice(&self.mask);
            ro.actions.extend_from_slice(&u);
            ro.logp.extend_from_slice(&lp);
            ro.values.extend_from_slice(&v);
            ro.critic_in.extend_from_slice(&self.buf_ci);
            self.h = h2.flatten_all()?.to_vec1::<f32>()?;
            let act: Vec<f32> = u.iter().map(|x| x * self.model.max_speed).collect();
            env.step(&act)?;
            let boot = self.bootstrap_truncated(env)?;
            for (e, &b) in boot.iter().enumerate() {
                let done = env.terminated()[e] || env.truncated()[e];
                for a in 0..n {
                    ro.rewards.push(env.reward()[e] + b);
                    ro.dones.push(done);
                    self.mask[e * n + a] = if done { 0.0 } else { 1.0 };
                }
                if let Some(info) = env.final_info()[e] {
                    ended.push(info);
                }
            }
        }
        Ok((ro, ended))
    }

    /// Samples `u = mean + std * eps` for every robot, with its log-density.
    fn sample(&mut self, mean: &[f32], std: &[f32], log_std: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let k = mean.len() / 2;
        let mut u = vec![0.0f32; k * 2];
        let mut lp = vec![0.0f32; k];
        let ln2pi = (2.0 * std::f32::consts::PI).ln();
        for i in 0..k {
            for d in 0..2 {
                let eps = self.rng.normal_f32();
                u[2 * i + d] = mean[2 * i + d] + std[d] * eps;
                lp[i] += -0.5 * eps * eps - log_std[d] - 0.5 * ln2pi;
            }
        }
        (u, lp)
    }

    /// `gamma V(final state)` for each env truncated (not terminated) in the
    /// last step, 0 for the others: truncated episodes bootstrap from the
    /// value of their final state.
    fn bootstrap_truncated(&self, env: &WorkerEnv<'_>) -> PolicyResult<Vec<f32>> {
        let (m, n, s) = self.dims;
        let trunc: Vec<usize> = (0..m)
            .filter(|&e| env.truncated()[e] && !env.terminated()[e])
            .collect();
        let mut boot = vec![0.0f32; m];
        if trunc.is_empty() {
            return Ok(boot);
        }
        let mut fci = Vec::new();
        critic_input(env.final_view(View::State), m, n, s, &mut fci);
        let fv = self.values(&fci)?;
        for &e in &trunc {
            // All robots share the state; use robot 0's id row.
            boot[e] = self.cfg.gamma * self.denorm(fv[e * n]);
        }
        Ok(boot)
    }

    fn denorm(&self, v: f32) -> f32 {
        if self.cfg.value_norm {
            self.state.value_norm.denormalize(v)
        } else {
            v
        }
    }

    /// GAE advantages (normalised) and returns (value-normalised when the
    /// config says so); updates the value normaliser.
    fn advantages(
        &mut self,
        env: &WorkerEnv<'_>,
        ro: &Rollout,
    ) -> PolicyResult<(Vec<f32>, Vec<f32>)> {
        let (m, n, s) = self.dims;
        let len = self.cfg.rollout_len * m * n;
        // Bootstrap values after the last step.
        critic_input(env.view(View::State), m, n, s, &mut self.buf_ci);
        let last = self.values(&self.buf_ci)?;
        let values_d: Vec<f32> = ro.values.iter().map(|&v| self.denorm(v)).collect();
        let last_d: Vec<f32> = last.iter().map(|&v| self.denorm(v)).collect();
        let mut adv = vec![0.0f32; len];
        let mut ret = vec![0.0f32; len];
        let cfg = self.cfg;
        gae(
            &ro.rewards,
            &ro.dones,
            &values_d,
            &last_d,
            cfg.gamma,
            cfg.gae_lambda,
            &mut adv,
            &mut ret,
        );
        if cfg.value_norm {
            self.state.value_norm.update(&ret);
        }
        let ret_n: Vec<f32> = if cfg.value_norm {
            ret.iter()
                .map(|&r| self.state.value_norm.normalize(r))
                .collect()
        } else {
            ret
        };
        let am = adv.iter().sum::<f32>() / adv.len() as f32;
        let asd = (adv.iter().map(|a| (a - am).powi(2)).sum::<f32>() / adv.len() as f32).sqrt();
        let adv_n: Vec<f32> = adv.iter().map(|a| (a - am) / (asd + 1e-5)).collect();
        Ok((adv_n, ret_n))
    }

    /// PPO epochs over chunks of `chunk_len` steps of one robot's sequence.
    fn update(&mut self, ro: &Rollout, adv: &[f32], ret: &[f32]) -> PolicyResult<UpdateStats> {
        let (m, n, _) = self.dims;
        let k = m * n;
        let l = self.cfg.chunk_len;
        let chunks: Vec<(usize, usize)> = (0..k)
            .flat_map(|j| (0..self.cfg.rollout_len / l).map(move |q| (j, q)))
            .collect();
        let mut order: Vec<usize> = (0..chunks.len()).collect();
        let mut sums = [0.0f64; 4];
        let (mut nb, mut grad_norm) = (0usize, 0.0);
        for epoch in 0..self.cfg.ppo_epochs {
            // Fisher-Yates with the run's generator.
            for i in (1..order.len()).rev() {
                let j = (self.rng.next_u64() % (i as u64 + 1)) as usize;
                order.swap(i, j);
            }
            let per = order.len().div_ceil(self.cfg.num_mini_batch);
            for mb in order.chunks(per) {
                let rows: Vec<(usize, usize)> = mb.iter().map(|&i| chunks[i]).collect();
                let last_epoch = epoch + 1 == self.cfg.ppo_epochs;
                let (figures, norm) = self.mini_batch(ro, adv, ret, &rows, last_epoch)?;
                grad_norm = norm;
                if let Some(figures) = figures {
                    for (s, f) in sums.iter_mut().zip(figures) {
                        *s += f;
                    }
                    nb += 1;
                }
            }
        }
        let mean = |x: f64| x / nb.max(1) as f64;
        Ok(UpdateStats {
            policy_loss: mean(sums[0]),
            value_loss: mean(sums[1]),
            approx_kl: mean(sums[2]),
            clip_frac: mean(sums[3]),
            actor_grad_norm: grad_norm,
        })
    }

    /// One actor and one critic step on the chunks `mb` ((robot, chunk)
    /// pairs): the actor re-run through each chunk from its stored hidden
    /// state. Returns (policy loss, value loss, approx KL, clip fraction)
    /// when `figures` (they are reported for the last epoch only) and the
    /// actor's gradient norm before clipping.
    fn mini_batch(
        &mut self,
        ro: &Rollout,
        adv: &[f32],
        ret: &[f32],
        mb: &[(usize, usize)],
        figures: bool,
    ) -> PolicyResult<(Option<[f64; 4]>, f64)> {
        let dev = Device::Cpu;
        let cfg = self.cfg;
        let (m, n, _) = self.dims;
        let k = m * n;
        let l = cfg.chunk_len;
        let c = self.model.layout.channels();
        let (obs_len, hdim, ci) = (c * CELLS, self.model.actor.hidden(), self.model.critic_in);
        let b = mb.len();
        let mut h0 = Vec::with_capacity(b * hdim);
        for &(j, q) in mb {
            let t = q * l;
            h0.extend_from_slice(&ro.h0[(t * k + j) * hdim..(t * k + j + 1) * hdim]);
        }
        let mut hh = Tensor::from_vec(h0, (b, hdim), &dev)?;
        let mut means = Vec::with_capacity(l);
        let (mut g_act, mut g_lp, mut g_adv, mut g_ret, mut g_v, mut g_ci) = (
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
            Vec::new(),
        );
        for step in 0..l {
            let mut xo = Vec::with_capacity(b * obs_len);
            let mut mk = Vec::with_capacity(b);
            for &(j, q) in mb {
                let i = (q * l + step) * k + j;
                xo.extend_from_slice(&ro.obs[i * obs_len..(i + 1) * obs_len]);
                mk.push(ro.masks[i]);
                g_act.extend_from_slice(&ro.actions[2 * i..2 * i + 2]);
                g_lp.push(ro.logp[i]);
                g_adv.push(adv[i]);
                g_ret.push(ret[i]);
                g_v.push(ro.values[i]);
                g_ci.extend_from_slice(&ro.critic_in[i * ci..(i + 1) * ci]);
            }
            let x = Tensor::from_vec(xo, (b, c, codimad_sim::GRID, codimad_sim::GRID), &dev)?;
            let mk = Tensor::from_vec(mk, (b, 1), &dev)?;
            let (mu, h2) = self.model.actor.step(&x, &hh, &mk)?;
            means.push(mu);
            hh = h2;
        }
        let rows = b * l;
        let mean = Tensor::cat(&means, 0)?;
        let act = Tensor::from_vec(g_act, (rows, 2), &dev)?;
        let old_lp = Tensor::from_vec(g_lp, rows, &dev)?;
        let advt = Tensor::from_vec(g_adv, rows, &dev)?;
        let actor = self.actor_loss(&mean, &act, &old_lp, &advt)?;
        let mut ga = actor.loss.backward()?;
        let grad_norm = clip_grad_norm(&mut ga, &self.actor_vars, cfg.max_grad_norm)?;
        self.opt_a.step(&ga)?;

        let v = self
            .model
            .critic
            .forward(&Tensor::from_vec(g_ci, (rows, ci), &dev)?)?;
        let old_v = Tensor::from_vec(g_v, rows, &dev)?;
        let rett = Tensor::from_vec(g_ret, rows, &dev)?;
        let value_loss = clipped_value_loss(&v, &old_v, &rett, cfg.value_clip, cfg.huber_delta)?;
        let mut gc = value_loss.backward()?;
        clip_grad_norm(&mut gc, &self.critic_vars, cfg.max_grad_norm)?;
        self.opt_c.step(&gc)?;

        if !figures {
            return Ok((None, grad_norm));
        }
        let (kl, clip_frac) = match actor.ppo {
            Some((lp, ratio)) => {
                let clipped = ((&ratio - 1.0)?.abs()?.gt(cfg.clip as f64)?)
                    .to_dtype(DType::F32)?
                    .mean_all()?;
                (scalar(&(&old_lp - &lp)?.mean_all()?)?, scalar(&clipped)?)
            }
            // The warm start has no PPO ratio.
            None => (f64::NAN, f64::NAN),
        };
        let figures = [
            scalar(&actor.reported)?,
            scalar(&value_loss)?,
            kl,
            clip_frac,
        ];
        Ok((Some(figures), grad_norm))
    }

    /// The actor's loss on a mini-batch of Gaussian means `mean` and stored
    /// actions `act`: in the warm start, the mean squared error of the means
    /// on the team's actions; after it, PPO's clipped surrogate minus the
    /// entropy bonus.
    fn actor_loss(
        &self,
        mean: &Tensor,
        act: &Tensor,
        old_lp: &Tensor,
        adv: &Tensor,
    ) -> PolicyResult<ActorLoss> {
        if self.demo_now().is_some() {
            let mse = (mean - act)?.sqr()?.mean_all()?;
            return Ok(ActorLoss {
                loss: mse.clone(),
                reported: mse,
                ppo: None,
            });
        }
        let cfg = self.cfg;
        let lp = gaussian_log_prob(act, mean, &self.model.actor.log_std)?;
        let (policy_loss, ratio) = ppo_policy_loss(&lp, old_lp, adv, cfg.clip)?;
        let ent_const = 2.0 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
        let entropy = (self.model.actor.log_std.sum_all()? + ent_const)?;
        Ok(ActorLoss {
            loss: (&policy_loss - (&entropy * cfg.entropy_coef as f64)?)?,
            reported: policy_loss,
            ppo: Some((lp, ratio)),
        })
    }

    /// Ends an iteration: the evaluation when due, the metrics line, the
    /// callback and the checkpoint when due; says whether it wrote one.
    fn log(
        &mut self,
        eval_env: &mut WorkerEnv<'_>,
        ended: &[EpisodeInfo],
        upd: &UpdateStats,
        times: &Times,
        on_iter: &mut dyn FnMut(&IterStats),
    ) -> PolicyResult<bool> {
        let cfg = self.cfg;
        let steps = (self.dims.0 * cfg.rollout_len) as u64;
        let demo = self.demo_now().is_some();
        self.state.iteration += 1;
        self.state.env_steps += steps;
        self.state.wall_s = self.run_start.elapsed().as_secs_f64();
        let es = codimad_sim::RolloutSummary::from_infos(ended);
        let nan_if_none = |x: f64| if ended.is_empty() { f64::NAN } else { x };
        let it = self.state.iteration;
        let is_last = it == self.total_iters;
        // The end of the warm start is measured too: the cloned actor alone.
        let due_eval = cfg.eval_every > 0 && it.is_multiple_of(cfg.eval_every);
        let demo_end = demo && it == cfg.demo_iterations;
        let eval = if is_last || due_eval || demo_end {
            let seed = EVAL_SEED_SALT ^ self.spec.seed;
            let infos = evaluate(&self.model, eval_env, cfg.eval_episodes, seed)?;
            Some(EvalSummary::from_infos(&infos))
        } else {
            None
        };
        let stats = IterStats {
            iteration: it,
            demo,
            env_steps: self.state.env_steps,
            steps_per_s: steps as f64 / times.iteration.elapsed().as_secs_f64(),
            episodes: ended.len(),
            mean_return: nan_if_none(es.return_mean),
            metric_mean: nan_if_none(es.metric_mean),
            success_rate: nan_if_none(es.success_rate),
            collisions_mean: nan_if_none(es.collisions_mean),
            policy_loss: upd.policy_loss,
            value_loss: upd.value_loss,
            entropy: ent_of(&self.model)?,
            approx_kl: upd.approx_kl,
            clip_frac: upd.clip_frac,
            actor_grad_norm: upd.actor_grad_norm,
            collect_s: times.collect_s,
            update_s: times.update_s,
            wall_s: self.state.wall_s,
            eval,
        };
        let line = serde_json::to_string(&stats).map_err(|e| PolicyError::Config(e.to_string()))?;
        writeln!(self.metrics, "{line}").map_err(io_err(&self.metrics_path))?;
        on_iter(&stats);
        // The cloned actor of the warm start's end is kept too.
        let due = is_last || demo_end || it.is_multiple_of(cfg.checkpoint_every.max(1));
        if due {
            self.model.save(&self.ckpt, &self.meta)?;
            for (opt, name) in [(&self.opt_a, ADAM_ACTOR), (&self.opt_c, ADAM_CRITIC)] {
                write_atomic(&self.ckpt.join(name), |tmp| opt.save(tmp))?;
            }
            // The state is written last: it names a complete checkpoint.
            write_json_atomic(&self.ckpt.join("train_state.json"), &self.state)?;
        }
        Ok(due)
    }
}

impl TrainState {
    fn new(seed: u64) -> Self {
        Self {
            iteration: 0,
            env_steps: 0,
            value_norm: ValueNorm::default(),
            wall_s: 0.0,
            seed,
        }
    }
}

fn load_state(ckpt: &Path) -> PolicyResult<TrainState> {
    let p = ckpt.join("train_state.json");
    let text = std::fs::read_to_string(&p).map_err(io_err(&p))?;
    serde_json::from_str(&text).map_err(|e| PolicyError::BadFile {
        path: p.clone(),
        reason: e.to_string(),
    })
}

fn ent_of(model: &MappoModel) -> PolicyResult<f64> {
    let ls = model.actor.log_std.to_vec1::<f32>()?;
    Ok(ls
        .iter()
        .map(|&l| 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + l as f64)
        .sum())
}
