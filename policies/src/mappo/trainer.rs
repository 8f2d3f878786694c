//! Collection, the recurrent PPO update, deterministic evaluation, metrics
//! and checkpoints.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use codimad_sim::rng::SimRng;
use codimad_sim::{EnvConfig, EpisodeInfo, View, CELLS};
use serde::{Deserialize, Serialize};

use crate::envs::TrainEnv;
use crate::error::{io_err, PolicyError, PolicyResult};
use crate::mappo::config::{ActorKind, MappoConfig};
use crate::mappo::gae::gae;
use crate::mappo::model::{write_json_atomic, MappoModel, ModelMeta};
use crate::mappo::value_norm::ValueNorm;
use crate::nn::{clip_grad_norm, gaussian_log_prob};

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
    env: &mut dyn TrainEnv,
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

/// Trains a MAPPO actor of `kind` on `env` (which must render
/// `ObsLayout::views`), writing checkpoints and `metrics.jsonl` into
/// `out_dir`; with `resume`, continues from `out_dir/checkpoint`.
#[allow(clippy::too_many_arguments)]
pub fn train(
    env: &mut dyn TrainEnv,
    eval_env: &mut dyn TrainEnv,
    env_cfg: &EnvConfig,
    kind: ActorKind,
    cfg: &MappoConfig,
    seed: u64,
    out_dir: &Path,
    resume: bool,
    on_iter: &mut dyn FnMut(&IterStats),
) -> PolicyResult<MappoModel> {
    cfg.validate().map_err(PolicyError::Config)?;
    let dev = Device::Cpu;
    let (m, n, s) = (env.num_envs(), env.n_robots(), env.state_dim());
    let k = m * n;
    let t_len = cfg.rollout_len;
    let ckpt = out_dir.join("checkpoint");
    std::fs::create_dir_all(out_dir).map_err(io_err(out_dir))?;
    let meta = ModelMeta {
        kind,
        config: cfg.clone(),
        state_dim: s,
        n_robots: n,
        env: env_cfg.clone(),
    };
    let (mut model, mut state) = if resume && ckpt.join("model.json").exists() {
        let (model, _) = MappoModel::load(&ckpt)?;
        let p = ckpt.join("train_state.json");
        let text = std::fs::read_to_string(&p).map_err(io_err(&p))?;
        let st: TrainState = serde_json::from_str(&text).map_err(|e| PolicyError::BadFile {
            path: p.clone(),
            reason: e.to_string(),
        })?;
        (model, st)
    } else {
        let model = MappoModel::new(kind, cfg, s, n, seed)?;
        (
            model,
            TrainState {
                iteration: 0,
                env_steps: 0,
                value_norm: ValueNorm::default(),
                wall_s: 0.0,
                seed,
            },
        )
    };
    model.max_speed = env_cfg.common.max_speed;
    let adam = |lr: f64| ParamsAdamW {
        lr,
        eps: cfg.adam_eps,
        weight_decay: 0.0,
        ..ParamsAdamW::default()
    };
    let actor_vars: Vec<Var> = model.actor_vars.all_vars();
    let critic_vars: Vec<Var> = model.critic_vars.all_vars();
    let mut opt_a = AdamW::new(actor_vars.clone(), adam(cfg.actor_lr))?;
    let mut opt_c = AdamW::new(critic_vars.clone(), adam(cfg.critic_lr))?;
    let metrics_path = out_dir.join("metrics.jsonl");
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(resume)
        .write(true)
        .truncate(!resume)
        .open(&metrics_path)
        .map_err(io_err(&metrics_path))?;

    let c = model.layout.channels();
    let obs_len = c * CELLS;
    let hdim = model.actor.hidden();
    let ci = model.critic_in;
    let vmax = model.max_speed;
    let mut rng = SimRng::new(seed ^ (state.iteration as u64).wrapping_mul(0x9E37_79B9));
    env.reset(seed.wrapping_add(1_000_003 * state.iteration as u64))?;
    let mut h = vec![0.0f32; k * hdim];
    let mut mask = vec![0.0f32; k];
    let mut buf_obs = Vec::new();
    let mut buf_ci = Vec::new();
    let total_iters = cfg.total_env_steps.div_ceil((m * t_len) as u64) as usize;
    let run_start = Instant::now() - std::time::Duration::from_secs_f64(state.wall_s);

    while state.iteration < total_iters {
        let it_start = Instant::now();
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
        let log_std: Vec<f32> = model.actor.log_std.to_vec1::<f32>()?;
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        for _t in 0..t_len {
            model.layout.assemble(&*env, &mut buf_obs);
            critic_input(env.view(View::State), m, n, s, &mut buf_ci);
            let x =
                Tensor::from_slice(&buf_obs, (k, c, codimad_sim::GRID, codimad_sim::GRID), &dev)?;
            let ht = Tensor::from_slice(&h, (k, hdim), &dev)?;
            let mk = Tensor::from_slice(&mask, (k, 1), &dev)?;
            let (mean, h2) = model.actor.step(&x, &ht, &mk)?;
            let v = model
                .critic
                .forward(&Tensor::from_slice(&buf_ci, (k, ci), &dev)?)?
                .to_vec1::<f32>()?;
            let mean = mean.flatten_all()?.to_vec1::<f32>()?;
            let mut u = vec![0.0f32; k * 2];
            let mut lp = vec![0.0f32; k];
            let ln2pi = (2.0 * std::f32::consts::PI).ln();
            for i in 0..k {
                for d in 0..2 {
                    let eps = rng.normal_f32();
                    u[2 * i + d] = mean[2 * i + d] + std[d] * eps;
                    lp[i] += -0.5 * eps * eps - log_std[d] - 0.5 * ln2pi;
                }
            }
            ro.obs.extend_from_slice(&buf_obs);
            ro.h0.extend_from_slice(&h);
            ro.masks.extend_from_slice(&mask);
            ro.actions.extend_from_slice(&u);
            ro.logp.extend_from_slice(&lp);
            ro.values.extend_from_slice(&v);
            ro.critic_in.extend_from_slice(&buf_ci);
            h = h2.flatten_all()?.to_vec1::<f32>()?;
            let act: Vec<f32> = u.iter().map(|x| x * vmax).collect();
            env.step(&act)?;
            // Truncated episodes bootstrap from the value of their final state.
            let trunc: Vec<usize> = (0..m)
                .filter(|&e| env.truncated()[e] && !env.terminated()[e])
                .collect();
            let mut boot = vec![0.0f32; m];
            if !trunc.is_empty() {
                let fin = env.final_view(View::State);
                let mut fci = Vec::new();
                critic_input(fin, m, n, s, &mut fci);
                let fv = model
                    .critic
                    .forward(&Tensor::from_slice(&fci, (k, ci), &dev)?)?
                    .to_vec1::<f32>()?;
                for &e in &trunc {
                    // All robots share the state; use robot 0's id row.
                    let v = fv[e * n];
                    boot[e] = cfg.gamma
                        * if cfg.value_norm {
                            state.value_norm.denormalize(v)
                        } else {
                            v
                        };
                }
            }
            for e in 0..m {
                let done = env.terminated()[e] || env.truncated()[e];
                for a in 0..n {
                    ro.rewards.push(env.reward()[e] + boot[e]);
                    ro.dones.push(done);
                    mask[e * n + a] = if done { 0.0 } else { 1.0 };
                }
                if let Some(info) = env.final_info()[e] {
                    ended.push(info);
                }
            }
        }
        let collect_s = it_start.elapsed().as_secs_f64();
        let update_start = Instant::now();
        // Bootstrap values after the last step.
        critic_input(env.view(View::State), m, n, s, &mut buf_ci);
        let last = model
            .critic
            .forward(&Tensor::from_slice(&buf_ci, (k, ci), &dev)?)?
            .to_vec1::<f32>()?;
        let denorm = |v: f32, vn: &ValueNorm| if cfg.value_norm { vn.denormalize(v) } else { v };
        let values_d: Vec<f32> = ro
            .values
            .iter()
            .map(|&v| denorm(v, &state.value_norm))
            .collect();
        let last_d: Vec<f32> = last.iter().map(|&v| denorm(v, &state.value_norm)).collect();
        let mut adv = vec![0.0f32; t_len * k];
        let mut ret = vec![0.0f32; t_len * k];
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
            state.value_norm.update(&ret);
        }
        let ret_n: Vec<f32> = if cfg.value_norm {
            ret.iter().map(|&r| state.value_norm.normalize(r)).collect()
        } else {
            ret.clone()
        };
        let am = adv.iter().sum::<f32>() / adv.len() as f32;
        let asd = (adv.iter().map(|a| (a - am).powi(2)).sum::<f32>() / adv.len() as f32).sqrt();
        let adv_n: Vec<f32> = adv.iter().map(|a| (a - am) / (asd + 1e-5)).collect();

        // PPO epochs over chunks of `chunk_len` steps of one robot's sequence.
        let l = cfg.chunk_len;
        let chunks: Vec<(usize, usize)> = (0..k)
            .flat_map(|j| (0..t_len / l).map(move |q| (j, q)))
            .collect();
        let mut order: Vec<usize> = (0..chunks.len()).collect();
        let (mut pl_sum, mut vl_sum, mut kl_sum, mut cf_sum, mut nb) = (0.0, 0.0, 0.0, 0.0, 0usize);
        let mut grad_norm = 0.0;
        for epoch in 0..cfg.ppo_epochs {
            // Fisher-Yates with the run's generator.
            for i in (1..order.len()).rev() {
                let j = (rng.next_u64() % (i as u64 + 1)) as usize;
                order.swap(i, j);
            }
            let per = order.len().div_ceil(cfg.num_mini_batch);
            for mb in order.chunks(per) {
                let b = mb.len();
                let mut h0 = Vec::with_capacity(b * hdim);
                for &ci_ in mb {
                    let (j, q) = chunks[ci_];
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
                    for &ci_ in mb {
                        let (j, q) = chunks[ci_];
                        let i = (q * l + step) * k + j;
                        xo.extend_from_slice(&ro.obs[i * obs_len..(i + 1) * obs_len]);
                        mk.push(ro.masks[i]);
                        g_act.extend_from_slice(&ro.actions[2 * i..2 * i + 2]);
                        g_lp.push(ro.logp[i]);
                        g_adv.push(adv_n[i]);
                        g_ret.push(ret_n[i]);
                        g_v.push(ro.values[i]);
                        g_ci.extend_from_slice(&ro.critic_in[i * ci..(i + 1) * ci]);
                    }
                    let x =
                        Tensor::from_vec(xo, (b, c, codimad_sim::GRID, codimad_sim::GRID), &dev)?;
                    let mk = Tensor::from_vec(mk, (b, 1), &dev)?;
                    let (mu, h2) = model.actor.step(&x, &hh, &mk)?;
                    means.push(mu);
                    hh = h2;
                }
                let rows = b * l;
                let mean = Tensor::cat(&means, 0)?;
                let act = Tensor::from_vec(g_act, (rows, 2), &dev)?;
                let old_lp = Tensor::from_vec(g_lp, rows, &dev)?;
                let advt = Tensor::from_vec(g_adv, rows, &dev)?;
                let lp = gaussian_log_prob(&act, &mean, &model.actor.log_std)?;
                let (policy_loss, ratio) = ppo_policy_loss(&lp, &old_lp, &advt, cfg.clip)?;
                let ent_const = 2.0 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
                let entropy = (model.actor.log_std.sum_all()? + ent_const)?;
                let actor_loss = (&policy_loss - (&entropy * cfg.entropy_coef as f64)?)?;
                let mut ga = actor_loss.backward()?;
                grad_norm = clip_grad_norm(&mut ga, &actor_vars, cfg.max_grad_norm)?;
                opt_a.step(&ga)?;

                let v = model
                    .critic
                    .forward(&Tensor::from_vec(g_ci, (rows, ci), &dev)?)?;
                let old_v = Tensor::from_vec(g_v, rows, &dev)?;
                let rett = Tensor::from_vec(g_ret, rows, &dev)?;
                let value_loss =
                    clipped_value_loss(&v, &old_v, &rett, cfg.value_clip, cfg.huber_delta)?;
                let mut gc = value_loss.backward()?;
                clip_grad_norm(&mut gc, &critic_vars, cfg.max_grad_norm)?;
                opt_c.step(&gc)?;

                if epoch + 1 == cfg.ppo_epochs {
                    pl_sum += scalar(&policy_loss)?;
                    vl_sum += scalar(&value_loss)?;
                    kl_sum += scalar(&(&old_lp - &lp)?.mean_all()?)?;
                    let clipped = ((&ratio - 1.0)?.abs()?.gt(cfg.clip as f64)?)
                        .to_dtype(DType::F32)?
                        .mean_all()?;
                    cf_sum += scalar(&clipped)?;
                    nb += 1;
                }
            }
        }
        let update_s = update_start.elapsed().as_secs_f64();
        state.iteration += 1;
        state.env_steps += (m * t_len) as u64;
        state.wall_s = run_start.elapsed().as_secs_f64();
        let es = codimad_sim::RolloutSummary::from_infos(&ended);
        let nan_if_none = |x: f64| if ended.is_empty() { f64::NAN } else { x };
        let is_last = state.iteration == total_iters;
        let eval = if is_last || (cfg.eval_every > 0 && state.iteration % cfg.eval_every == 0) {
            Some(EvalSummary::from_infos(&evaluate(
                &model,
                eval_env,
                cfg.eval_episodes,
                1_000_000_007 ^ seed,
            )?))
        } else {
            None
        };
        let stats = IterStats {
            iteration: state.iteration,
            env_steps: state.env_steps,
            steps_per_s: (m * t_len) as f64 / it_start.elapsed().as_secs_f64(),
            episodes: ended.len(),
            mean_return: nan_if_none(es.return_mean),
            metric_mean: nan_if_none(es.metric_mean),
            success_rate: nan_if_none(es.success_rate),
            collisions_mean: nan_if_none(es.collisions_mean),
            policy_loss: pl_sum / nb.max(1) as f64,
            value_loss: vl_sum / nb.max(1) as f64,
            entropy: ent_of(&model)?,
            approx_kl: kl_sum / nb.max(1) as f64,
            clip_frac: cf_sum / nb.max(1) as f64,
            actor_grad_norm: grad_norm,
            collect_s,
            update_s,
            wall_s: state.wall_s,
            eval,
        };
        let line = serde_json::to_string(&stats).map_err(|e| PolicyError::Config(e.to_string()))?;
        writeln!(metrics, "{line}").map_err(io_err(&metrics_path))?;
        on_iter(&stats);
        if is_last || state.iteration % cfg.checkpoint_every.max(1) == 0 {
            model.save(&ckpt, &meta)?;
            write_json_atomic(&ckpt.join("train_state.json"), &state)?;
        }
    }
    Ok(model)
}

fn ent_of(model: &MappoModel) -> PolicyResult<f64> {
    let ls = model.actor.log_std.to_vec1::<f32>()?;
    Ok(ls
        .iter()
        .map(|&l| 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + l as f64)
        .sum())
}
