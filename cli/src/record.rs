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
    #[arg(long)]
    oracle: PathBuf,
    /// Episodes to roll out (only successful collision-free ones are kept).
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Output dataset folder.
    #[arg(long)]
    out: PathBuf,
    /// First episode seed.
    #[arg(long, default_value_t = 2_000_000)]
    seed: u64,
    /// Envs rolled out together.
    #[arg(long, default_value_t = 32)]
    envs: usize,
    /// Kept episodes per shard file.
    #[arg(long, default_value_t = 50)]
    episodes_per_shard: usize,
    #[command(flatten)]
    save: crate::replay::SaveArgs,
}

pub fn run(a: RecordArgs) -> Result<()> {
    let bar = ProgressBar::new(a.episodes as u64);
    bar.set_style(ProgressStyle::with_template(
        "{msg} [{bar:30}] {pos}/{len} episodes, eta {eta}",
    )?);
    let mut progress = |done: usize, kept: usize| {
        bar.set_position(done as u64);
        bar.set_message(format!("kept {kept}"));
    };
    let policy = format!("oracle:{}", a.oracle.display());
    let mut saver = a.save.saver("codimad record", &policy)?;
    let m = match saver.as_mut() {
        None => dataset::record(
            &a.oracle,
            a.episodes,
            a.seed,
            a.envs,
            a.episodes_per_shard.max(1),
            &a.out,
            &mut progress,
        )?,
        Some(sv) => {
            // The batch dataset::record would build, saving episodes.
            let (model, meta) = codimad_policies::mappo::MappoModel::load(&a.oracle)
                .with_context(|| format!("loading {}", a.oracle.display()))?;
            let m = a.envs.min(a.episodes).max(1);
            let views = dataset::record_views(&model);
            let mut env =
                crate::replay::RecordingEnv::new(&meta.env, m, a.seed, views, a.episodes, sv)?;
            dataset::record_on(
                &mut env,
                &a.oracle,
                a.episodes,
                a.seed,
                a.episodes_per_shard.max(1),
                &a.out,
                &mut progress,
            )?
        }
    };
    bar.finish_and_clear();
    println!(
        "{}: {} episodes, kept {} ({} failed, {} successful with collisions), {} rows in {} shards; action mean {:?} std {:?} -> {}",
        m.task,
        m.episodes_run,
        m.episodes_kept,
        m.discarded_failed,
        m.discarded_collision,
        m.rows,
        m.shards.len(),
        m.action_stats.mean,
        m.action_stats.std,
        a.out.display()
    );
    if let (Some(sv), Some(dir)) = (&saver, &a.save.save_episodes) {
        println!("saved {} episodes to {}", sv.saved().len(), dir.display());
    }
    Ok(())
}
