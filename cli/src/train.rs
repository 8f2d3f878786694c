//! `codimad train-mappo`: Stage 1 (the oracle) and the MAPPO-Local baseline.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use codimad_policies::mappo::{self, ActorKind, MappoConfig, ObsLayout};
use codimad_sim::TaskKind;
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `codimad train-mappo`.
#[derive(Args)]
pub struct TrainArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// oracle (privileged, dual-branch) or local (MAPPO-Local on the student view).
    #[arg(long, default_value = "oracle")]
    actor: ActorKind,
    /// demo, cpu or paper.
    #[arg(long, value_enum, default_value_t = crate::pipeline::Preset::Cpu)]
    preset: crate::pipeline::Preset,
    /// Override the preset's training budget (env steps).
    #[arg(long)]
    steps: Option<u64>,
    /// MAPPO config overrides as JSON, e.g. '{"entropy_coef": 0.005}'.
    #[arg(long)]
    mappo: Option<String>,
    /// Task config overrides as JSON.
    #[arg(long)]
    config: Option<String>,
    /// Run seed (weights, sampling, env seeds).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run folder: metrics.jsonl, checkpoint/.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint: on the task config
    /// of the checkpoint (its `model.json`) with --config on top, and on its
    /// network (encoder, GRU and critic widths, `ego_global`, `state_input`);
    /// the hyperparameters are this command's (--preset, --mappo, --steps).
    #[arg(long)]
    resume: bool,
    /// Where the envs run: in-process (default), embedded, http://HOST:PORT
    /// or zenoh:tcp/HOST:PORT[?server=ID]. Same seed, same run on each.
    #[arg(long, default_value = "in-process")]
    server: crate::backend::ServerSpec,
    /// Bearer token of the server named by --server.
    #[arg(long)]
    server_token: Option<String>,
}

/// Runs `codimad train-mappo`.
pub fn run(a: TrainArgs) -> Result<()> {
    let env_cfg = run_env_config(&a)?;
    let mut cfg = MappoConfig::preset_for(a.preset.name(), a.task).map_err(anyhow::Error::msg)?;
    if let Some(s) = a.mappo.as_deref() {
        cfg = crate::patch_config(cfg, s, "--mappo")?;
    }
    if let Some(s) = a.steps {
        cfg.total_env_steps = s;
    }
    cfg.validate().map_err(anyhow::Error::msg)?;
    let layout = ObsLayout::new(a.actor);
    let backend = crate::backend::Backend::new(&a.server, a.server_token.clone())?;
    let mut env = backend.env(
        &env_cfg,
        cfg.num_envs,
        a.seed.wrapping_mul(7919),
        layout.views(),
    )?;
    let mut eval_env = backend.env(&env_cfg, cfg.eval_episodes.min(100), 0, layout.views())?;
    let iters = cfg
        .total_env_steps
        .div_ceil((cfg.num_envs * cfg.rollout_len) as u64);
    let bar = ProgressBar::new(iters);
    bar.set_style(ProgressStyle::with_template(
        "{msg:40} [{bar:30}] {pos}/{len} iters, {elapsed_precise} elapsed, eta {eta_precise}",
    )?);
    let metric = a.task.metric_name();
    let mut on_iter = |s: &mappo::IterStats| {
        bar.set_position(s.iteration as u64);
        let phase = if s.demo { "warm start: " } else { "" };
        bar.set_message(format!(
            "{phase}{:.0} steps/s, {metric} {:.1}, ret {:.1}",
            s.steps_per_s, s.metric_mean, s.mean_return
        ));
        if let Some(e) = &s.eval {
            bar.println(format!(
                "iter {} ({} env steps): deterministic eval over {} episodes: {metric} {:.1} ± {:.1}, success {:.1} %, collisions {:.2}",
                s.iteration, s.env_steps, e.episodes, e.metric_mean, e.metric_std, e.success_rate, e.collisions_mean
            ));
        }
    };
    println!("training on {}", backend.describe());
    let spec = mappo::RunSpec {
        env_cfg: &env_cfg,
        kind: a.actor,
        cfg: &cfg,
        seed: a.seed,
        out_dir: &a.out,
        resume: a.resume,
    };
    mappo::train(env.as_mut(), eval_env.as_mut(), &spec, &mut on_iter)?;
    bar.finish();
    println!("checkpoint in {}", a.out.join("checkpoint").display());
    Ok(())
}

/// The run's task config: the task's defaults with --config on top, or, when
/// resuming a checkpoint, the checkpoint's own config with --config on top
/// (so that a run goes on with the task it was trained on, whatever this
/// version's defaults are).
fn run_env_config(a: &TrainArgs) -> Result<codimad_sim::EnvConfig> {
    let ckpt = a.out.join("checkpoint");
    if !(a.resume && ckpt.join("model.json").exists()) {
        return crate::env_config(a.task, None, a.config.as_deref());
    }
    let meta = mappo::model::ModelMeta::read(&ckpt)?;
    if meta.env.kind() != a.task {
        anyhow::bail!(
            "--resume: the checkpoint in {} was trained on {}, not {}",
            ckpt.display(),
            meta.env.kind(),
            a.task
        );
    }
    crate::env_config_on(&meta.env, None, a.config.as_deref())
}
