//! `codimad rollout`: scripted and random teams over many seeds.

use anyhow::Result;
use clap::Args;
use codimad_sim::{rollout_team, RolloutSummary, TaskKind, TeamKind};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `codimad rollout`.
#[derive(Args)]
pub struct RolloutArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// scripted or random.
    #[arg(long, default_value = "scripted")]
    policy: TeamKind,
    /// Number of episodes (seeds `seed .. seed + episodes`).
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Team size N (default: the task config's, 3).
    #[arg(long)]
    n_robots: Option<usize>,
    /// Task config overrides as JSON, e.g. '{"task": {"capture_radius": 8}}'.
    #[arg(long)]
    config: Option<String>,
    /// Envs stepped together.
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    scripted: crate::policy::ScriptedArgs,
}

/// Runs `codimad rollout`.
pub fn run(a: RolloutArgs) -> Result<()> {
    let cfg = crate::env_config(a.task, a.n_robots, a.config.as_deref())?;
    let team = a.scripted.spec(a.policy)?;
    let bar = ProgressBar::new(a.episodes as u64);
    bar.set_style(ProgressStyle::with_template(
        "{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}",
    )?);
    bar.set_message(format!("{} {:?}", a.task, a.policy));
    let infos = rollout_team(&cfg, team, a.episodes, a.seed, a.envs, |k| {
        bar.inc(k as u64)
    })?;
    bar.finish_and_clear();
    let s = RolloutSummary::from_infos(&infos);
    println!(
        "task {} team {:?} N={} episodes {}: {} {:.1} ± {:.1} %, success {:.1} %, collisions/episode {:.2}, length {:.1}, return {:.2}",
        a.task,
        a.policy,
        cfg.common.n_robots,
        s.episodes,
        a.task.metric_name(),
        s.metric_mean,
        s.metric_std,
        s.success_rate,
        s.collisions_mean,
        s.length_mean,
        s.return_mean
    );
    if a.json {
        let mut v = serde_json::to_value(&s)?;
        v["task"] = serde_json::json!(a.task.name());
        v["policy"] = serde_json::json!(a.policy);
        v["n_robots"] = serde_json::json!(cfg.common.n_robots);
        if a.policy == TeamKind::Scripted {
            v["clearance"] = serde_json::json!(team.scripted.clearance());
        }
        v["metric"] = serde_json::json!(a.task.metric_name());
        println!("{}", serde_json::to_string(&v)?);
    }
    Ok(())
}
