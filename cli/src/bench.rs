//! `codimad bench env|mappo|transport|student|deploy`: throughput and latency benchmarks.

use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};
use codimad_sim::{
    AutoresetMode, BatchConfig, EnvConfig, RandomTeam, StudentForm, TaskKind, Team, VecEnv, View,
    ViewSet,
};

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
    /// One control step of a trained student (encoder + DDIM): p50/mean
    /// latency of the candle and the fused path at a few robots, and
    /// robots/s of both at a large batch.
    Student(StudentBenchArgs),
    /// Three agent processes in real time (10 Hz) for a while: observation
    /// to command latency p50/p99, deadline misses, CPU per agent.
    Deploy(crate::deploy::DeployBenchArgs),
}

/// Arguments of `codimad bench student`.
#[derive(Args)]
pub struct StudentBenchArgs {
    /// A `train-student` checkpoint folder.
    #[arg(long, default_value = "checkpoints/pursuit/codimad-s0")]
    checkpoint: std::path::PathBuf,
    /// Robots per control step for the latency figures.
    #[arg(long, default_value_t = 3)]
    robots: usize,
    /// Robots per control step for the throughput figures.
    #[arg(long, default_value_t = 192)]
    batch_robots: usize,
    /// Timed control steps at `--robots` (after 10 warm-up steps); a tenth
    /// of them (at least 5) at `--batch-robots`.
    #[arg(long, default_value_t = 300)]
    steps: usize,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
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
    /// The views rendered: the student's, the oracle's (local + global +
    /// state), all, or none (physics alone).
    #[arg(long, value_enum, default_value_t = BenchView::Student)]
    view: BenchView,
    /// `packed`: after every step, also encode the rendered views as a
    /// server does for a session with `obs_encoding: packed` (the server's
    /// codec: blocks of 64 planes in parallel), and print the bytes per
    /// env-step (the packed grids, plus the state as the `f32` it stays).
    /// Needs a view to pack (not `--view none`).
    #[arg(long, value_enum, default_value_t = BenchEncoding::F32)]
    encoding: BenchEncoding,
    /// Timed batch steps (after 20 warm-up steps).
    #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u32).range(1..))]
    steps: u32,
    /// Team size N.
    #[arg(long)]
    n_robots: Option<usize>,
    /// Task config overrides as JSON, e.g. '{"common": {"sensing_radius": 96}}'.
    #[arg(long)]
    config: Option<String>,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
}

/// The views `bench env` renders.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchView {
    /// The student's four channels.
    Student,
    /// The oracle's local and global streams and the state.
    Oracle,
    /// Every view.
    All,
    /// None: the physics and the task alone.
    None,
}

impl BenchView {
    fn views(self) -> ViewSet {
        match self {
            Self::Student => ViewSet::student(),
            Self::Oracle => ViewSet::oracle(),
            Self::All => ViewSet::all(),
            Self::None => ViewSet::NONE,
        }
    }

    /// Its name on the command line (clap's).
    fn name(self) -> String {
        value_name(self)
    }
}

/// A `ValueEnum` value's name on the command line.
fn value_name(v: impl clap::ValueEnum) -> String {
    v.to_possible_value()
        .map(|p| p.get_name().to_string())
        .unwrap_or_default()
}

/// The observation encoding `bench env` produces.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchEncoding {
    /// The rendered `f32` grids, as a session with `obs_encoding: f32` sends them.
    F32,
    /// The student view rendered straight into bits (`StudentForm::Bits`),
    /// not packed: the simulation's own rate, to set beside `f32`.
    Bits,
    /// The grids packed as for `obs_encoding: packed` (docs/protocol.md),
    /// the way the server does it: the student view rendered into bits and
    /// packed from them (from `f32` where bits would not be exact), the
    /// other views packed from their `f32` grids.
    Packed,
    /// The grids rendered in `f32` and then packed (the server's path before
    /// the student view was rendered into bits), for comparison.
    PackedFromF32,
}

impl BenchEncoding {
    /// How the batch holds its student view.
    fn form(self) -> StudentForm {
        match self {
            Self::Bits | Self::Packed => StudentForm::Bits,
            Self::F32 | Self::PackedFromF32 => StudentForm::F32,
        }
    }

    /// Whether every step's views are packed too.
    fn packs(self) -> bool {
        matches!(self, Self::Packed | Self::PackedFromF32)
    }
}

/// Packs every grid view of `vec` as the server's codec does (a student
/// view held in bits from its bits); returns the bytes a packed session
/// sends for them: codes and planes of the grids, and the state (which has
/// no planes) as its `f32`s.
fn pack_views(vec: &VecEnv, views: ViewSet) -> usize {
    let hints = codimad_proto::pack::velocity_hints(vec);
    let b = vec.buffers();
    views
        .iter()
        .map(|v| {
            if let (View::Student, Some(bits)) = (v, b.student_bits()) {
                let (codes, bytes) =
                    codimad_proto::pack::pack_student_bits(bits, vec.n_robots(), None);
                return codes.len() + bytes.len();
            }
            let data = b.view(v);
            if v.channels() == 0 {
                return std::mem::size_of_val(data);
            }
            let (codes, bytes) = codimad_proto::pack::pack(data, v.channels(), Some(&hints));
            codes.len() + bytes.len()
        })
        .sum()
}

/// Runs `codimad bench ...`.
pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Env(a) => env_bench(a),
        BenchCmd::Mappo(a) => mappo_bench(a),
        BenchCmd::Transport(a) => crate::bench_transport::run(a),
        BenchCmd::Student(a) => student_bench(a),
        BenchCmd::Deploy(a) => crate::deploy::bench(a),
    }
}

fn mappo_bench(a: MappoBenchArgs) -> Result<()> {
    use codimad_policies::envs::local_env;
    use codimad_policies::mappo::{self, MappoConfig, ObsLayout};
    let env_cfg = crate::env_config(a.task, None, None)?;
    // The cpu preset as training uses it for this task (the box oracle reads the state).
    let base = MappoConfig::preset_for("cpu", a.task).map_err(anyhow::Error::msg)?;
    let per_iter = (base.num_envs * base.rollout_len) as u64;
    let cfg = MappoConfig {
        total_env_steps: per_iter * (a.iters as u64 + 1),
        eval_every: 0,
        eval_episodes: 1,
        checkpoint_every: 1_000_000,
        ..base
    };
    let views = ObsLayout::new(a.actor).views();
    let mut env = local_env(env_cfg.clone(), cfg.num_envs, 0, views)?;
    let mut eval_env = local_env(env_cfg.clone(), 1, 0, views)?;
    let dir = std::env::temp_dir().join(format!("codimad-bench-mappo-{}", std::process::id()));
    let mut stats = Vec::new();
    let spec = mappo::RunSpec {
        env_cfg: &env_cfg,
        kind: a.actor,
        cfg: &cfg,
        seed: 0,
        out_dir: &dir,
        resume: false,
    };
    mappo::train(&mut env, &mut eval_env, &spec, &mut |s| {
        stats.push(s.clone())
    })?;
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
    let views = a.view.views();
    let packed = a.encoding.packs();
    anyhow::ensure!(
        a.encoding != BenchEncoding::Bits || views.contains(View::Student),
        "--encoding bits renders the student view in bits: pick --view student or all"
    );
    anyhow::ensure!(
        !(packed && a.view == BenchView::None),
        "--encoding {} needs a view to pack: pick --view student, oracle or all",
        value_name(a.encoding)
    );
    let steps = a.steps as usize;
    let cfg = crate::env_config(a.task, a.n_robots, a.config.as_deref())?;
    // `packed` falls back to f32 where bits would not be exact, as the
    // server does; `bits` refuses such a config.
    let exact = codimad_sim::Env::student_bits_exact(&cfg);
    let form = match a.encoding.form() {
        StudentForm::Bits if !views.contains(View::Student) => StudentForm::F32,
        StudentForm::Bits if a.encoding == BenchEncoding::Packed && !exact => StudentForm::F32,
        f => f,
    };
    let batch = BatchConfig {
        env: cfg,
        num_envs: a.envs,
        seed: 0,
        views,
        autoreset: AutoresetMode::NextStep,
    };
    let mut vec = VecEnv::with_student_form(batch, form)?;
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
    let mut packed_bytes = 0usize;
    let t0 = Instant::now();
    for s in 0..steps {
        vec.step(&pool[(s % k) * per..(s % k + 1) * per])?;
        if packed {
            packed_bytes += pack_views(&vec, views);
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let packed_per_env_step = packed_bytes as f64 / (steps * a.envs) as f64;
    let env_steps = (steps * a.envs) as f64 / secs;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let encoding = if packed {
        format!(
            "{} ({packed_per_env_step:.0} bytes per env-step)",
            value_name(a.encoding)
        )
    } else {
        value_name(a.encoding)
    };
    println!(
        "task {} envs {} view {} robots {} encoding {encoding}: {:.0} env-steps/s, {:.0} agent-steps/s ({:.1} us per batch step, {} threads)",
        a.task,
        a.envs,
        a.view.name(),
        n,
        env_steps,
        env_steps * n as f64,
        secs * 1e6 / steps as f64,
        threads
    );
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "task": a.task.name(),
                "envs": a.envs,
                "view": a.view.name(),
                "encoding": value_name(a.encoding),
                "packed_bytes_per_env_step": packed.then_some(packed_per_env_step),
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

/// Timings of one student path at one batch size.
struct StudentTiming {
    p50_ms: f64,
    mean_ms: f64,
    robots_per_s: f64,
}

/// Times `steps` control steps of the candle and the fused path on `b`
/// robots, alternating call by call so that a load change on a shared
/// machine hits both alike; the views cycle through the recorded `frames`
/// (`[robots, 4, 32, 32]` each, the first `b` robots used) and every robot
/// resets on the first call. Returns both timings and the largest
/// difference between their actions.
fn time_both<C, F>(
    mut candle: C,
    mut fused: F,
    frames: &[Vec<f32>],
    b: usize,
    steps: usize,
) -> Result<([StudentTiming; 2], f32)>
where
    C: FnMut(&[f32], &[bool]) -> codimad_policies::PolicyResult<Vec<f32>>,
    F: FnMut(&[f32], &[bool]) -> codimad_policies::PolicyResult<Vec<f32>>,
{
    let per = 4 * codimad_sim::CELLS;
    let mut reset = vec![true; b];
    for s in 0..10 {
        let obs = &frames[s % frames.len()][..b * per];
        candle(obs, &reset)?;
        fused(obs, &reset)?;
        reset.fill(false);
    }
    let mut times = [Vec::with_capacity(steps), Vec::with_capacity(steps)];
    let mut max_diff = 0.0f32;
    for s in 0..steps {
        let obs = &frames[s % frames.len()][..b * per];
        let t = Instant::now();
        let ac = candle(obs, &reset)?;
        times[0].push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let af = fused(obs, &reset)?;
        times[1].push(t.elapsed().as_secs_f64());
        // Same seed, same views, same resets: the two paths must agree.
        for (x, y) in ac.iter().zip(&af) {
            max_diff = max_diff.max((x - y).abs());
        }
    }
    let timing = |t: &mut Vec<f64>| {
        t.sort_by(f64::total_cmp);
        let total: f64 = t.iter().sum();
        StudentTiming {
            p50_ms: t[t.len() / 2] * 1e3,
            mean_ms: total / t.len() as f64 * 1e3,
            robots_per_s: (t.len() * b) as f64 / total,
        }
    };
    let [tc, tf] = &mut times;
    Ok(([timing(tc), timing(tf)], max_diff))
}

/// Eight steps of real student views of at least `robots` robots: a batch
/// of `env` driven by a random team, recorded before any timing.
fn student_frames(env: EnvConfig, robots: usize) -> Result<Vec<Vec<f32>>> {
    let n = env.common.n_robots;
    let mut vec = VecEnv::new(BatchConfig {
        env,
        num_envs: robots.div_ceil(n),
        seed: 0,
        views: ViewSet::student(),
        autoreset: AutoresetMode::NextStep,
    })?;
    let mut team = RandomTeam::new(1);
    let mut actions = vec![0.0f32; vec.num_envs() * n * 2];
    let mut frames = Vec::new();
    for _ in 0..8 {
        for chunk in actions.chunks_mut(n * 2) {
            team.act(&vec.envs()[0], chunk);
        }
        vec.step(&actions)?;
        frames.push(vec.buffers().view(codimad_sim::View::Student).to_vec());
    }
    Ok(frames)
}

fn student_bench(a: StudentBenchArgs) -> Result<()> {
    use codimad_policies::student::{FusedStudent, StudentPolicy};
    anyhow::ensure!(
        a.robots >= 1 && a.batch_robots >= 1 && a.steps >= 1,
        "--robots, --batch-robots and --steps must be positive"
    );
    let seed = 0;
    let mut candle = StudentPolicy::load(&a.checkpoint, seed)?;
    let mut fused = FusedStudent::load(&a.checkpoint, seed)?;
    let kind = candle.meta().kind;
    // Real student views: a batch of the checkpoint's task driven by a
    // random team, recorded before any timing.
    let frames = student_frames(candle.meta().env.clone(), a.robots.max(a.batch_robots))?;
    let big_steps = (a.steps / 10).max(5);
    let ([c_small, f_small], max_diff) = time_both(
        |o, r| candle.act(o, r),
        |o, r| fused.act(o, r),
        &frames,
        a.robots,
        a.steps,
    )?;
    let b = a.batch_robots;
    let ([c_big, f_big], _) = time_both(
        |o, r| candle.act(o, r),
        |o, r| fused.act(o, r),
        &frames,
        b,
        big_steps,
    )?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_default();
    println!(
        "student {} ({}), {} robots, {} steps: candle p50 {:.3} ms mean {:.3} ms; fused p50 {:.3} ms mean {:.3} ms ({:.1}x); max |candle - fused| {:.2e}",
        kind.name(),
        a.checkpoint.display(),
        a.robots,
        a.steps,
        c_small.p50_ms,
        c_small.mean_ms,
        f_small.p50_ms,
        f_small.mean_ms,
        c_small.mean_ms / f_small.mean_ms,
        max_diff,
    );
    println!(
        "student {}, {} robots, {} steps: candle {:.0} robots/s ({:.2} ms/step); fused {:.0} robots/s ({:.2} ms/step) ({:.1}x); RAYON_NUM_THREADS={}",
        kind.name(),
        b,
        big_steps,
        c_big.robots_per_s,
        c_big.mean_ms,
        f_big.robots_per_s,
        f_big.mean_ms,
        f_big.robots_per_s / c_big.robots_per_s,
        threads
    );
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "kind": kind.name(),
                "checkpoint": a.checkpoint.display().to_string(),
                "robots": a.robots,
                "steps": a.steps,
                "candle_p50_ms": c_small.p50_ms,
                "candle_mean_ms": c_small.mean_ms,
                "fused_p50_ms": f_small.p50_ms,
                "fused_mean_ms": f_small.mean_ms,
                "max_abs_diff": max_diff,
                "batch_robots": b,
                "batch_steps": big_steps,
                "candle_robots_per_s": c_big.robots_per_s,
                "fused_robots_per_s": f_big.robots_per_s,
                "candle_batch_p50_ms": c_big.p50_ms,
                "candle_batch_mean_ms": c_big.mean_ms,
                "fused_batch_p50_ms": f_big.p50_ms,
                "fused_batch_mean_ms": f_big.mean_ms,
                "rayon_threads": threads,
            })
        );
    }
    Ok(())
}
