//! `codimad record`: Stage 2, the oracle dataset.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use codimad_policies::student::dataset;
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `codimad record`.
#[derive(Args)]
pub struct RecordArgs {
    /// Oracle checkpoint folder (the `checkpoint/` of a train-mappo run).
    #[arg(long, required_unless_present = "scripted")]
    oracle: Option<PathBuf>,
    /// Record the scripted team of this task (coverage, pursuit or box:
    /// greedy frontier coverage, encirclement, get-behind-and-push, which
    /// read the privileged simulation state) instead of an oracle, on the
    /// task's default config; in-process only.
    #[arg(long, conflicts_with = "oracle")]
    scripted: Option<codimad_sim::TaskKind>,
    /// Episodes to roll out (--keep says which are kept).
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Output dataset folder.
    #[arg(long)]
    out: PathBuf,
    /// The student view's sensing radius (the half-width of its window);
    /// default: the task's (96 on pursuit and box, 48 on coverage), whatever
    /// the oracle was trained at. The oracle's own inputs do not depend on it.
    #[arg(long)]
    sensing_radius: Option<f32>,
    /// Which episodes to keep: `clean` (the paper's: successful and
    /// collision-free), `cut-at-collision` (also successful episodes with
    /// collisions, cut before the action that led to the first) or `all`
    /// (every episode in full: DAgger's, with --driver).
    #[arg(long, default_value = "clean")]
    keep: dataset::Keep,
    /// DAgger: this policy (KIND:PATH, a student or a MAPPO checkpoint
    /// trained on the recording's config) steers the envs, and the teacher
    /// (--oracle or --scripted) only labels the states it visits
    /// (docs/dataset.md, "DAgger"). Use with --keep all and --append.
    #[arg(long)]
    driver: Option<String>,
    /// The initial DDIM noise scale of a diffusion --driver (1: the paper's
    /// sampler; docs/student.md, "Sampling temperature").
    #[arg(long, default_value_t = 1.0)]
    driver_noise_scale: f32,
    /// Add the kept episodes to the dataset already in --out (same teacher,
    /// same config; DAgger's aggregation) instead of replacing it. Give new
    /// --seed values, so that no episode is recorded twice.
    #[arg(long)]
    append: bool,
    /// First episode seed.
    #[arg(long, default_value_t = 2_000_000)]
    seed: u64,
    /// Envs rolled out together.
    #[arg(long, default_value_t = 32)]
    envs: usize,
    /// Kept episodes per shard file.
    #[arg(long, default_value_t = 50)]
    episodes_per_shard: usize,
    /// Where the envs run: in-process (default), embedded, http://HOST:PORT
    /// or zenoh:tcp/HOST:PORT[?server=ID]. Same seeds, same dataset on each.
    #[arg(long, default_value = "in-process")]
    server: crate::backend::ServerSpec,
    /// Bearer token of the server named by --server.
    #[arg(long)]
    server_token: Option<String>,
    #[command(flatten)]
    save: crate::replay::SaveArgs,
    #[command(flatten)]
    scripted_team: crate::policy::ScriptedArgs,
}

/// Runs `codimad record`.
pub fn run(a: RecordArgs) -> Result<()> {
    let bar = ProgressBar::new(a.episodes as u64);
    bar.set_style(ProgressStyle::with_template(
        "{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}",
    )?);
    let mut progress = |done: usize, kept: usize| {
        bar.set_position(done as u64);
        bar.set_message(format!("kept {kept}"));
    };
    anyhow::ensure!(
        !a.append || a.out.join("manifest.json").exists(),
        "--append adds to a dataset, and {} holds none (no manifest.json); leave --append out to record a new one",
        a.out.display()
    );
    anyhow::ensure!(
        a.driver.is_some() || a.driver_noise_scale == 1.0,
        "--driver-noise-scale scales a --driver's noise; give --driver KIND:PATH"
    );
    let run = dataset::Recording {
        keep: a.keep,
        episodes: a.episodes,
        seed: a.seed,
        num_envs: a.envs,
        episodes_per_shard: a.episodes_per_shard,
        append: a.append,
    };
    let team = a.scripted_team.team(a.scripted.is_some())?;
    let (m, saved) = match (&a.oracle, a.scripted) {
        (Some(oracle), _) => record_oracle(&a, oracle, &run, &mut progress)?,
        (None, Some(task)) => {
            anyhow::ensure!(
                a.server.is_in_process(),
                "--scripted reads the simulation's state: use it with --server in-process"
            );
            anyhow::ensure!(
                a.save.save_episodes.is_none(),
                "--save-episodes records an oracle's episodes, not --scripted ones"
            );
            let env_cfg =
                dataset::student_env(&codimad_sim::EnvConfig::new(task), a.sensing_radius)?;
            let mut driver = load_driver(&a, task)?;
            let drive = as_driver(&mut driver, &env_cfg)?;
            (
                dataset::record_scripted(team, &env_cfg, &run, drive, &a.out, &mut progress)?,
                None,
            )
        }
        (None, None) => anyhow::bail!("give --oracle PATH or --scripted TASK"),
    };
    bar.finish_and_clear();
    if let Some(p) = m.parts.last().filter(|_| m.parts.len() > 1) {
        println!(
            "added {} of {} episodes ({} rows, driver {}) to the {} parts in {}",
            p.episodes_kept,
            p.episodes_run,
            p.rows,
            p.driver,
            m.parts.len() - 1,
            a.out.display()
        );
    }
    println!(
        "{}: {} episodes, kept {} ({} of them cut before a collision; {} failed, {} successful with collisions), {} rows in {} shards; action mean {:?} std {:?} -> {}",
        m.task,
        m.episodes_run,
        m.episodes_kept,
        m.kept_cut,
        m.discarded_failed,
        m.discarded_collision,
        m.rows,
        m.shards.len(),
        m.action_stats.mean,
        m.action_stats.std,
        a.out.display()
    );
    if let (Some(n), Some(dir)) = (saved, &a.save.save_episodes) {
        println!("saved {n} episodes to {}", dir.display());
    }
    Ok(())
}

/// Records the oracle at `oracle` on the backend `--server` names; with
/// `--save-episodes`, also how many episodes were saved.
fn record_oracle(
    a: &RecordArgs,
    oracle: &std::path::Path,
    run: &dataset::Recording,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<(dataset::Manifest, Option<usize>)> {
    let policy = format!("oracle:{}", oracle.display());
    let mut saver = a.save.saver("codimad record", &policy)?;
    anyhow::ensure!(
        saver.is_none() || a.server.is_in_process(),
        "--save-episodes reads the simulation itself: use it with --server in-process"
    );
    // The batch dataset::record builds, on the chosen backend.
    let (model, meta) = codimad_policies::mappo::MappoModel::load(oracle)
        .with_context(|| format!("loading {}", oracle.display()))?;
    let m = a.envs.min(a.episodes).max(1);
    let env_cfg = dataset::student_env(&meta.env, a.sensing_radius)?;
    let mut loaded = load_driver(a, env_cfg.kind())?;
    let driver = as_driver(&mut loaded, &env_cfg)?;
    anyhow::ensure!(
        saver.is_none() || driver.is_none(),
        "--save-episodes saves the oracle's own episodes, not a --driver's"
    );
    let views = dataset::record_views(&model).union(dataset::driver_views(&driver));
    let backend = crate::backend::Backend::new(&a.server, a.server_token.clone())?;
    let mut env: Box<codimad_policies::envs::WorkerEnv<'_>> = match saver.as_mut() {
        None => backend.env(&env_cfg, m, a.seed, views)?,
        Some(sv) => Box::new(crate::replay::recording_env(
            &env_cfg, m, a.seed, views, a.episodes, sv,
        )?),
    };
    let manifest = dataset::record_on(
        env.as_mut(),
        &env_cfg,
        oracle,
        run,
        driver,
        &a.out,
        progress,
    )?;
    // (the recording env borrows the saver)
    drop(env);
    Ok((manifest, saver.map(|sv| sv.saved().len())))
}

/// The `--driver` policy (none without one), loaded for `task` on the fused
/// inference path with its noise seeded by `--seed`, and its name.
fn load_driver(
    a: &RecordArgs,
    task: codimad_sim::TaskKind,
) -> Result<Option<(crate::policy::Loaded, String)>> {
    let Some(spec) = a.driver.as_deref() else {
        return Ok(None);
    };
    let parsed: crate::policy::PolicySpec = spec.parse()?;
    let noise = crate::policy::student_noise(
        parsed.is_diffusion(),
        spec,
        codimad_policies::student::NoiseMode::PerStep,
        a.driver_noise_scale,
    )?;
    let loaded = parsed
        .load_as(task, a.seed, true, noise)?
        .context("--driver takes a learned policy (KIND:PATH), not a scripted or random team")?;
    Ok(Some((loaded, spec.to_string())))
}

/// The recorder's view of a loaded driver, refused if it was trained on
/// another config than the recording's.
fn as_driver<'a>(
    loaded: &'a mut Option<(crate::policy::Loaded, String)>,
    env_cfg: &codimad_sim::EnvConfig,
) -> Result<Option<dataset::Driver<'a>>> {
    let Some((d, name)) = loaded else {
        return Ok(None);
    };
    anyhow::ensure!(
        &d.env == env_cfg,
        "--driver {name} was trained on another config than the recording's (its sensing radius or task parameters differ)"
    );
    Ok(Some(dataset::Driver {
        controller: d.controller.as_mut(),
        name: name.clone(),
    }))
}

/// Arguments of `codimad dataset-stats`.
#[derive(Args)]
pub struct StatsArgs {
    /// Dataset folders written by `codimad record`.
    #[arg(required = true)]
    datasets: Vec<PathBuf>,
    /// One JSON object per dataset instead of the table.
    #[arg(long)]
    json: bool,
}

/// `codimad dataset-stats`: what the student view of each dataset carries.
pub fn stats(a: StatsArgs) -> Result<()> {
    if !a.json {
        println!("| dataset | sensing radius | episodes | rows | object in view | goal in view | object at t=0 | never sees object | |vel(o_t+1) - a_t| / v_max | |a_t| / v_max |");
        println!("|---|---|---|---|---|---|---|---|---|---|");
    }
    for d in &a.datasets {
        let data = dataset::Dataset::load(d).with_context(|| format!("loading {}", d.display()))?;
        let s = dataset::view_stats(&data);
        let r = data.manifest.env.common.sensing_radius;
        if a.json {
            let mut v = serde_json::to_value(&s)?;
            v["dataset"] = d.display().to_string().into();
            v["sensing_radius"] = r.into();
            v["episodes"] = data.manifest.episodes_kept.into();
            println!("{v}");
        } else {
            let pc = |x: f64| format!("{:.1} %", 100.0 * x);
            println!(
                "| {} | {r} | {} | {} | {} | {} | {} | {} | {:.4} | {:.3} |",
                d.display(),
                data.manifest.episodes_kept,
                s.rows,
                pc(s.object_in_view),
                pc(s.goal_in_view),
                pc(s.object_at_start),
                pc(s.never_object),
                s.vel_copy_error,
                s.action_norm
            );
        }
    }
    Ok(())
}
