//! `codimad eval`: a policy over seeds × episodes, per seed and mean ± std.

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};
use codimad_policies::eval::{evaluate_on, Controller};
use codimad_policies::student::NoiseMode;
use codimad_sim::{rollout_team, EnvConfig, EpisodeInfo, RolloutSummary, TaskKind};
use indicatif::{ProgressBar, ProgressStyle};

use crate::backend::{Backend, ServerSpec};
use crate::policy::PolicySpec;

/// Arguments of `codimad eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// coverage, pursuit or box.
    #[arg(long)]
    task: TaskKind,
    /// KIND:PATH with KIND in oracle, mappo-local (a train-mappo checkpoint
    /// folder), codimad, bc-rnn, codimad-no-rnn (a train-student folder);
    /// or `scripted` / `random`.
    #[arg(long)]
    policy: String,
    /// Evaluation seeds (each: its own episodes and sampling noise).
    #[arg(long, default_value_t = 3)]
    seeds: usize,
    /// Episodes per seed.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Envs stepped together.
    #[arg(long, default_value_t = 50)]
    envs: usize,
    /// Print one JSON object as the last line.
    #[arg(long)]
    json: bool,
    /// Run a student on the fused inference path (`codimad agent`'s) rather
    /// than candle's: the same actions up to float rounding
    /// (docs/student.md), and bit for bit those of `codimad deploy --clock
    /// lockstep` with the same seed and `--envs 1`.
    #[arg(long)]
    fused: bool,
    /// When a diffusion student draws its initial DDIM noise: at every step
    /// (the paper's) or once per robot and episode (docs/student.md, "Noise
    /// per episode").
    #[arg(long, value_enum, default_value_t = StudentNoise::PerStep)]
    student_noise: StudentNoise,
    /// What a diffusion student's initial DDIM noise is multiplied by: 1 is
    /// the paper's sampler, below 1 samples nearer the modes, 0 is
    /// deterministic (docs/student.md, "Sampling temperature").
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f32,
    /// The first evaluation seed: seeds first-seed .. first-seed + seeds
    /// (docs/results.md keeps 0, 1, 2 for tables and 10, 11, 12 for
    /// choosing settings).
    #[arg(long, default_value_t = 0)]
    first_seed: usize,
    /// Where the envs run: in-process (default), embedded, http://HOST:PORT
    /// or zenoh:tcp/HOST:PORT[?server=ID]. Same seeds, same figures on each.
    #[arg(long, default_value = "in-process")]
    server: ServerSpec,
    /// Bearer token of the server named by --server.
    #[arg(long)]
    server_token: Option<String>,
    #[command(flatten)]
    save: crate::replay::SaveArgs,
    #[command(flatten)]
    scripted: crate::policy::ScriptedArgs,
}

/// `--student-noise`: [`NoiseMode`] by its command-line names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum StudentNoise {
    /// Fresh noise at every control step (the paper's Algorithm 1).
    PerStep,
    /// One draw per robot and episode.
    PerEpisode,
}

impl From<StudentNoise> for NoiseMode {
    fn from(n: StudentNoise) -> Self {
        match n {
            StudentNoise::PerStep => NoiseMode::PerStep,
            StudentNoise::PerEpisode => NoiseMode::PerEpisode,
        }
    }
}

/// The first episode seed of evaluation seed `s` (episode e of a round of
/// one env: `seed_base(s) + e`).
pub fn seed_base(s: usize) -> u64 {
    // Wrapping: any index is a seed (an index past 1.8e14 wraps around).
    (s as u64).wrapping_mul(100_000).wrapping_add(3_000_000)
}

/// Runs `codimad eval`.
pub fn run(a: EvalArgs) -> Result<()> {
    let spec: PolicySpec = a.policy.parse()?;
    // The team (with its settings) of `--policy scripted|random`; a
    // clearance without a scripted team is refused here, once.
    let team = match &spec {
        PolicySpec::Team(kind) => Some(a.scripted.spec(*kind)?),
        _ => a.scripted.team(false).map(|_| None)?,
    };
    let diffusion = spec.is_diffusion();
    let mode = NoiseMode::from(a.student_noise);
    let noise = crate::policy::student_noise(diffusion, &a.policy, mode, a.noise_scale)?;
    let bar = ProgressBar::new((a.seeds * a.episodes) as u64);
    bar.set_style(ProgressStyle::with_template(
        "{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}",
    )?);
    bar.set_message(format!("{} {}", a.task, a.policy));
    let mut saver = a.save.saver("codimad eval", &a.policy)?;
    anyhow::ensure!(
        saver.is_none() || a.server.is_in_process(),
        "--save-episodes reads the simulation itself: use it with --server in-process"
    );
    let backend = Backend::new(&a.server, a.server_token.clone())?;
    let mut per_seed: Vec<RolloutSummary> = Vec::new();
    let seeds = a.first_seed..a.first_seed.saturating_add(a.seeds);
    anyhow::ensure!(
        seeds.len() == a.seeds,
        "--first-seed {} is too large",
        a.first_seed
    );
    for s in seeds {
        let loaded = spec.load_as(a.task, s as u64, a.fused, noise)?;
        let infos = match (team, loaded) {
            (Some(team), _) => {
                anyhow::ensure!(
                    a.server.is_in_process(),
                    "the {:?} team reads the simulation's state: use it with --server in-process",
                    team.kind
                );
                let cfg = EnvConfig::new(a.task);
                let progress = |k: usize| bar.inc(k as u64);
                let (m, seed) = (a.episodes, seed_base(s));
                match saver.as_mut() {
                    Some(sv) => crate::replay::rollout_team_saving(
                        &cfg, team, m, seed, a.envs, sv, progress,
                    )?,
                    None => rollout_team(&cfg, team, m, seed, a.envs, progress)?,
                }
            }
            (_, Some(mut l)) => run_ctrl(
                l.controller.as_mut(),
                &l.env,
                &a,
                &backend,
                s,
                &bar,
                saver.as_mut(),
            )?,
            (_, None) => bail!("{} loaded no policy", a.policy),
        };
        per_seed.push(RolloutSummary::from_infos(&infos));
    }
    bar.finish_and_clear();
    if let (Some(sv), Some(dir)) = (&saver, &a.save.save_episodes) {
        println!("saved {} episodes to {}", sv.saved().len(), dir.display());
    }
    let mut json = report(a.task, &a.policy, &per_seed, a.episodes, a.first_seed);
    if let Some(o) = json.as_object_mut() {
        o.insert("first_seed".into(), a.first_seed.into());
        o.insert("student_noise".into(), serde_json::to_value(noise.mode())?);
        o.insert("noise_scale".into(), noise.scale().into());
    }
    if a.json {
        println!("{json}");
    }
    Ok(())
}

/// Prints each seed's figures (evaluation seeds `first_seed`, ...) and the
/// mean ± std line (as `codimad eval` does); returns the JSON object
/// `--json` prints.
pub fn report(
    task: TaskKind,
    policy: &str,
    per_seed: &[RolloutSummary],
    episodes: usize,
    first_seed: usize,
) -> serde_json::Value {
    for (i, r) in per_seed.iter().enumerate() {
        let s = first_seed + i;
        println!(
            "seed {s}: {} {:.1} %, success {:.1} %, collisions/episode {:.2} ({} episodes)",
            task.metric_name(),
            r.metric_mean,
            r.success_rate,
            r.collisions_mean,
            r.episodes
        );
    }
    let e = crate::pipeline::MethodEval::of(per_seed.to_vec());
    println!(
        "{task} {policy}: {} {:.1} ± {:.1}, collisions {:.2} ± {:.2} over {} seeds × {episodes} episodes",
        task.metric_name(),
        e.metric_mean,
        e.metric_std,
        e.collisions_mean,
        e.collisions_std,
        per_seed.len(),
    );
    serde_json::json!({
        "task": task.name(),
        "policy": policy,
        "metric": task.metric_name(),
        "metric_mean": e.metric_mean,
        "metric_std": e.metric_std,
        "collisions_mean": e.collisions_mean,
        "collisions_std": e.collisions_std,
        "episodes": episodes,
        "seeds": per_seed.len(),
        "per_seed": per_seed,
    })
}

fn run_ctrl(
    c: &mut dyn Controller,
    env: &EnvConfig,
    a: &EvalArgs,
    backend: &Backend,
    s: usize,
    bar: &ProgressBar,
    saver: Option<&mut crate::replay::EpisodeSaver>,
) -> Result<Vec<EpisodeInfo>> {
    let progress = &mut |k: usize| bar.inc(k as u64);
    // The batch evaluate_controller would build.
    let m = a.envs.min(a.episodes).max(1);
    Ok(match saver {
        None => {
            let mut benv = backend.env(env, m, seed_base(s), c.views())?;
            evaluate_on(c, benv.as_mut(), a.episodes, seed_base(s), progress)?
        }
        Some(sv) => {
            let views = c.views();
            let mut renv =
                crate::replay::recording_env(env, m, seed_base(s), views, a.episodes, sv)?;
            evaluate_on(c, &mut renv, a.episodes, seed_base(s), progress)?
        }
    })
}
