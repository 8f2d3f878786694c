//! `codimad train-student`: Stage 3, a student distilled from a dataset.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use codimad_policies::student::dataset::Dataset;
use codimad_policies::student::{train_student, StudentConfig, StudentKind};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `codimad train-student`.
#[derive(Args)]
pub struct TrainStudentArgs {
    /// Dataset folder written by `codimad record`.
    #[arg(long)]
    dataset: PathBuf,
    /// codimad, bc-rnn or codimad-no-rnn.
    #[arg(long, default_value = "codimad")]
    model: StudentKind,
    /// Training seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder: student.safetensors (EMA weights), student.json, metrics.jsonl.
    #[arg(long)]
    out: PathBuf,
    /// Epochs (paper: 50).
    #[arg(long)]
    epochs: Option<usize>,
    /// Student config overrides as JSON, e.g. '{"batch": 64}'.
    #[arg(long)]
    config: Option<String>,
    /// Continue from `OUT/train-state/` when it holds a checkpoint of the
    /// same dataset, model, seed and config (written after every epoch).
    #[arg(long)]
    resume: bool,
}

/// Runs `codimad train-student`.
pub fn run(a: TrainStudentArgs) -> Result<()> {
    let mut cfg = StudentConfig::default();
    if let Some(s) = a.config.as_deref() {
        cfg = crate::patch_config(cfg, s, "--config")?;
    }
    if let Some(e) = a.epochs {
        cfg.epochs = e;
    }
    let data = Dataset::load(&a.dataset)?;
    println!(
        "{}: {} rows from {} kept episodes",
        a.dataset.display(),
        data.rows(),
        data.manifest.episodes_kept
    );
    let bar = ProgressBar::new(cfg.epochs as u64);
    bar.set_style(ProgressStyle::with_template(
        "{msg:36} [{bar:30}] {pos}/{len} epochs, eta {eta}",
    )?);
    train_student(
        &data,
        &a.dataset,
        a.model,
        &cfg,
        a.seed,
        &a.out,
        a.resume,
        &mut |s| {
            bar.set_position(s.epoch as u64);
            let held = s
                .heldout_loss
                .map_or(String::new(), |h| format!(", held-out {h:.4}"));
            bar.set_message(format!(
                "loss {:.4}{held}, {:.0} samples/s",
                s.loss, s.samples_per_s
            ));
            if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
                eprintln!(
                    "epoch {}: loss {:.4}{held}, {:.0} samples/s",
                    s.epoch, s.loss, s.samples_per_s
                );
            }
        },
    )?;
    bar.finish();
    println!("student in {}", a.out.display());
    Ok(())
}
