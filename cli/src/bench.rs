//! `codimad bench env|mappo|transport`: throughput benchmarks.

use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};
use codimad_sim::{AutoresetMode, BatchConfig, RandomTeam, TaskKind, Team, VecEnv, ViewSet};

/// Benchmarks.
#[derive(Subcommand)]
pub enum BenchCmd {
    /// Env-steps per second of a batch of M envs (random actions, NextStep autoreset).
    Env(EnvBenchArgs),
    /// MAPPO training throughput: collection, PPO update, and both together.
    Mappo(MappoBenchArgs),
    /// Steps/s and p50/p99 round trip of in-process, HTTP-JSON, HTTP-binary
    /// and zenoh at M = 1 and M = 64 (student view).
    Transport(crate::bench_transport::TransportBenchArgs),
}

/// Arguments of `codimad bench mappo`.
#[derive(Args)]
pub struct MappoBenchArgs {
    /// coverage, pursuit or box.
    #[arg(long, default_value = "pursuit")]
    task: TaskKind,
    /// oracle or local.
    #[arg(long, default_value = "oracle")]
    actor: codimad_policies::mappo::ActorKind,
    /// Timed iterations (after one warm-up iteration), cpu preset sizes.
    #[arg(long, default_value_t = 4)]
    iters: usize,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

/// Arguments of `codimad bench env`.
#[derive(Args)]
pub struct EnvBenchArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// M, envs in the batch.
    #[arg(long, default_value_t = 64)]
    envs: usize,
    /// student, oracle (local + global + state), all, or none.
    #[arg(long, default_value = "student")]
    view: String,
    /// Timed batch steps (after 20 warm-up steps).
    #[arg(long, default_value_t = 400)]
    steps: usize,
    /// Team size N.
    #[arg(long)]
    n_robots: Option<usize>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Env(a) => env_bench(a),
        BenchCmd::Mappo(a) => mappo_bench(a),
        BenchCmd::Transport(a) => crate::bench_transport::run(a),
    }
}

fn mappo_bench(a: MappoBenchArgs) -> Result<()> {
    use codimad_policies::envs::LocalEnv;
    use codimad_policies::mappo::{self, MappoConfig, ObsLayout};
    let env_cfg = crate::env_config(a.task, None, None)?;
    let base = MappoConfig::default();
    let per_iter = (base.num_envs * base.rollout_len) as u64;
    let cfg = MappoConfig {
        total_env_steps: per_iter * (a.iters as u64 + 1),
        eval_every: 0,
        eval_episodes: 1,
        checkpoint_every: 1_000_000,
        ..base
    };
    let views = ObsLayout { kind: a.actor }.views();
    let mut env = LocalEnv::new(env_cfg.clone(), cfg.num_envs, 0, views)?;
    let mut eval_env = LocalEnv::new(env_cfg.clone(), 1, 0, views)?;
    let dir = std::env::temp_dir().join(format!("codimad-bench-mappo-{}", std::process::id()));
    let mut stats = Vec::new();
    mappo::train(
        &mut env,
        &mut eval_env,
        &env_cfg,
        a.actor,
        &cfg,
        0,
        &dir,
        false,
        &mut |s| stats.push(s.clone()),
    )?;
    std::fs::remove_dir_all(&dir).ok();
    let timed = &stats[1..];
    let collect: f64 = timed.iter().map(|s| s.collect_s).sum();
    let update: f64 = timed.iter().map(|s| s.update_s).sum();
    let n = env_cfg.common.n_robots as f64;
    let steps = (per_iter as usize * timed.len()) as f64;
    let env_steps_per_s = steps / (collect + update);
    let collect_agent_steps_per_s = steps * n / collect;
    let update_samples_per_s = steps * n * cfg.ppo_epochs as f64 / update;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    println!(
        "mappo {:?} on {}: {:.0} env-steps/s overall; collection {:.0} agent-steps/s; update {:.0} samples/s ({} epochs); RAYON_NUM_THREADS={}",
        a.actor, a.task, env_steps_per_s, collect_agent_steps_per_s, update_samples_per_s, cfg.ppo_epochs, threads
    );
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "task": a.task.name(),
                "actor": a.actor,
                "env_steps_per_s": env_steps_per_s,
                "collect_agent_steps_per_s": collect_agent_steps_per_s,
                "update_samples_per_s": update_samples_per_s,
                "iters": timed.len(),
                "rayon_threads": threads,
            })
        );
    }
    Ok(())
}

fn env_bench(a: EnvBenchArgs) -> Result<()> {
    let views = match a.view.as_str() {
        "student" => ViewSet::student(),
        "oracle" => ViewSet::oracle(),
        "all" => ViewSet::all(),
        "none" => ViewSet::NONE,
        o => anyhow::bail!("unknown --view `{o}` (student, oracle, all, none)"),
    };
    let cfg = crate::env_config(a.task, a.n_robots, None)?;
    let mut vec = VecEnv::new(BatchConfig {
        env: cfg,
        num_envs: a.envs,
        seed: 0,
        views,
        autoreset: AutoresetMode::NextStep,
    })?;
    let n = vec.n_robots();
    // Pre-draw the actions so the timing is the environment's alone.
    let mut team = RandomTeam::new(1);
    let k = 64;
    let mut pool = vec![0.0f32; k * a.envs * n * 2];
    for chunk in pool.chunks_mut(n * 2) {
        team.act(&vec.envs()[0], chunk);
    }
    let per = a.envs * n * 2;
    for s in 0..20 {
        vec.step(&pool[(s % k) * per..(s % k + 1) * per])?;
    }
    let t0 = Instant::now();
    for s in 0..a.steps {
        vec.step(&pool[(s % k) * per..(s % k + 1) * per])?;
    }
    let secs = t0.elapsed().as_secs_f64();
    let env_steps = (a.steps * a.envs) as f64 / secs;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "task {} envs {} view {} robots {}: {:.0} env-steps/s, {:.0} agent-steps/s ({:.1} us per batch step, {} threads)",
        a.task,
        a.envs,
        a.view,
        n,
        env_steps,
        env_steps * n as f64,
        secs * 1e6 / a.steps as f64,
        threads
    );
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "task": a.task.name(),
                "envs": a.envs,
                "view": a.view,
                "n_robots": n,
                "steps": a.steps,
                "env_steps_per_s": env_steps,
                "agent_steps_per_s": env_steps * n as f64,
                "threads": threads,
            })
        );
    }
    Ok(())
}
