//! The learning-curve and sensitivity figures, as PNG or SVG (by the
//! output's extension), drawn by [`crate::chart`].
//!
//! # Layout
//! - `codimad plot-training RUN_DIR...`: a MAPPO run's curves
//!   ([`training_figure`], also the pipeline's `training.png`).
//! - `codimad plot-students DIR...`: train-student loss curves per epoch.
//! - `codimad plot-sensitivity EVAL...`: student metric and collisions
//!   against the sensing radius.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use codimad_policies::student::StudentKind;
use codimad_sim::TaskKind;

use crate::chart::{self, LineFigure, LinePanel, Series};

/// Arguments of `codimad plot-training`.
#[derive(Args)]
pub struct PlotArgs {
    /// Run folders holding `metrics.jsonl`; several runs share each panel.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Output PNG or SVG (default: RUN_DIR/training.png of the first run).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Runs `codimad plot-training`.
pub fn run(a: PlotArgs) -> Result<()> {
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| a.runs[0].join("training.png"));
    training_figure(&a.runs, &out)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// The last `parts` components of `dir`, joined by `/` (the whole path
/// where it has no named component, as `.` or `/`).
fn legend_name(dir: &Path, parts: usize) -> String {
    let comps: Vec<String> = dir
        .components()
        .filter(|c| matches!(c, std::path::Component::Normal(_)))
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if comps.is_empty() {
        return dir.display().to_string();
    }
    comps[comps.len().saturating_sub(parts)..].join("/")
}

/// Each run's legend name (its folder, or with its parent where two
/// folders share a name) and the rows of its `metrics.jsonl` (at least one).
fn load_runs(dirs: &[PathBuf]) -> Result<Vec<(String, Vec<serde_json::Value>)>> {
    let mut runs = Vec::new();
    for dir in dirs {
        let p = dir.join("metrics.jsonl");
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let rows: Vec<serde_json::Value> = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .map(|(i, l)| {
                serde_json::from_str(l).with_context(|| format!("{} line {}", p.display(), i + 1))
            })
            .collect::<Result<_>>()?;
        anyhow::ensure!(!rows.is_empty(), "{} has no rows", p.display());
        runs.push((legend_name(dir, 1), rows));
    }
    // Runs of the same folder name (`pursuit/oracle`, `box/oracle`) are
    // told apart by their parent folders.
    let names: Vec<&String> = runs.iter().map(|r| &r.0).collect();
    if (1..names.len()).any(|i| names[..i].contains(&names[i])) {
        for (run, dir) in runs.iter_mut().zip(dirs) {
            run.0 = legend_name(dir, 2);
        }
    }
    Ok(runs)
}

/// Where a training panel's values come from in a metrics.jsonl row.
#[derive(Clone, Copy)]
enum Source {
    /// The per-iteration training figure, smoothed over 10 iterations.
    TrainSmoothed,
    /// The per-iteration training figure as logged.
    Train,
    /// The deterministic evaluation's figure (rows with an `eval`).
    Eval,
}

/// The panels of `plot-training`: title, y axis label, metrics key, source.
const TRAINING_PANELS: [(&str, &str, &str, Source); 8] = [
    (
        "mean return (train, smoothed)",
        "return / episode",
        "mean_return",
        Source::TrainSmoothed,
    ),
    (
        "task metric (train, smoothed)",
        "task metric (%)",
        "metric_mean",
        Source::TrainSmoothed,
    ),
    (
        "task metric (deterministic eval)",
        "task metric (%)",
        "metric_mean",
        Source::Eval,
    ),
    (
        "collisions (train, smoothed)",
        "collisions / episode",
        "collisions_mean",
        Source::TrainSmoothed,
    ),
    (
        "value loss (smoothed)",
        "Huber loss, normalised returns",
        "value_loss",
        Source::TrainSmoothed,
    ),
    ("policy entropy", "entropy (nats)", "entropy", Source::Train),
    (
        "approximate KL (smoothed)",
        "KL (nats)",
        "approx_kl",
        Source::TrainSmoothed,
    ),
    (
        "throughput (smoothed)",
        "env steps / s",
        "steps_per_s",
        Source::TrainSmoothed,
    ),
];

/// The (env steps, value) points of `key` in `rows`, from `source`.
fn training_points(rows: &[serde_json::Value], key: &str, source: Source) -> Vec<(f64, f64)> {
    let points: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| {
            let x = r["env_steps"].as_f64()?;
            let v = match source {
                Source::Eval => r.get("eval")?.get(key)?,
                Source::Train | Source::TrainSmoothed => r.get(key)?,
            };
            Some((x, v.as_f64().unwrap_or(f64::NAN)))
        })
        .collect();
    match source {
        Source::TrainSmoothed => smooth(&points, 10),
        Source::Train | Source::Eval => points,
    }
}

/// Each point's value averaged with the `window - 1` before it (the
/// non-finite ones left out; NaN where none is finite).
fn smooth(s: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    (0..s.len())
        .map(|i| {
            let w: Vec<f64> = s[(i + 1).saturating_sub(window)..=i]
                .iter()
                .map(|p| p.1)
                .filter(|y| y.is_finite())
                .collect();
            let mean = if w.is_empty() {
                f64::NAN
            } else {
                w.iter().sum::<f64>() / w.len() as f64
            };
            (s[i].0, mean)
        })
        .collect()
}

/// The learning curves of the runs in `dirs` (their metrics.jsonl) as one PNG.
pub fn training_figure(dirs: &[PathBuf], out: &Path) -> Result<()> {
    let runs = load_runs(dirs)?;
    let panels = TRAINING_PANELS
        .iter()
        .map(|&(title, y_label, key, source)| LinePanel {
            title: title.into(),
            y_label: y_label.into(),
            series: runs
                .iter()
                .map(|(name, rows)| Series {
                    name: name.clone(),
                    points: training_points(rows, key, source),
                })
                .collect(),
        })
        .collect();
    let fig = LineFigure {
        panels,
        cols: 4,
        x_label: "env steps".into(),
    };
    chart::save(&fig, out)
}

/// Arguments of `codimad plot-students`.
#[derive(Args)]
pub struct StudentPlotArgs {
    /// train-student output folders (their metrics.jsonl); several share each panel.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Output PNG or SVG.
    #[arg(long)]
    out: PathBuf,
}

/// `codimad plot-students`: training loss, held-out loss and held-out loss
/// with the velocity channel blanked, per epoch.
pub fn students(a: StudentPlotArgs) -> Result<()> {
    let runs = load_runs(&a.runs)?;
    let panel = |title: &str, key: &str| LinePanel {
        title: title.into(),
        y_label: "loss (mean squared error)".into(),
        series: runs
            .iter()
            .map(|(n, rows)| Series {
                name: n.clone(),
                points: rows
                    .iter()
                    .filter_map(|r| Some((r["epoch"].as_f64()?, r.get(key)?.as_f64()?)))
                    .collect(),
            })
            .collect(),
    };
    let fig = LineFigure {
        panels: vec![
            panel("training loss", "loss"),
            panel("held-out loss", "heldout_loss"),
            panel(
                "held-out loss, velocity channel blanked",
                "heldout_loss_blank_vel",
            ),
        ],
        cols: 3,
        x_label: "epoch".into(),
    };
    chart::save(&fig, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// Arguments of `codimad plot-sensitivity`.
#[derive(Args)]
pub struct SensitivityArgs {
    /// Files whose last line is the `codimad eval --json` object of a
    /// student; its `student.json` gives the task, the kind and the radius.
    #[arg(required = true)]
    evals: Vec<PathBuf>,
    /// Output PNG or SVG.
    #[arg(long)]
    out: PathBuf,
}

/// One point of the sensitivity figure: a student's evaluation at its
/// sensing radius.
struct SensitivityPoint {
    task: TaskKind,
    kind: StudentKind,
    radius: f64,
    metric: f64,
    collisions: f64,
}

/// The sensitivity point of one `codimad eval --json` output; the task, the
/// kind and the radius come from the student's `student.json`.
fn sensitivity_point(p: &Path) -> Result<SensitivityPoint> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let last = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .with_context(|| format!("{}: no JSON line", p.display()))?;
    let v: serde_json::Value = serde_json::from_str(last)?;
    let policy = v["policy"].as_str().context("no `policy`")?;
    let (kind, dir) = policy.split_once(':').context("policy is not KIND:PATH")?;
    let kind: StudentKind = kind.parse()?;
    let meta = codimad_policies::student::StudentMeta::load(Path::new(dir))?;
    Ok(SensitivityPoint {
        task: meta.env.kind(),
        kind,
        radius: meta.env.common.sensing_radius as f64,
        metric: v["metric_mean"].as_f64().context("no metric_mean")?,
        collisions: v["collisions_mean"]
            .as_f64()
            .context("no collisions_mean")?,
    })
}

/// `codimad plot-sensitivity`: each student's task metric and collisions
/// against its sensing radius, one panel pair per task.
pub fn sensitivity(a: SensitivityArgs) -> Result<()> {
    let mut pts = a
        .evals
        .iter()
        .map(|p| sensitivity_point(p))
        .collect::<Result<Vec<_>>>()?;
    pts.sort_by(|x, y| x.radius.total_cmp(&y.radius));
    let mut tasks: Vec<TaskKind> = pts.iter().map(|p| p.task).collect();
    tasks.sort_by_key(|t| t.name());
    tasks.dedup();
    let mut kinds: Vec<StudentKind> = pts.iter().map(|p| p.kind).collect();
    kinds.sort_by_key(|k| k.name());
    kinds.dedup();
    let series = |t: TaskKind, value: fn(&SensitivityPoint) -> f64| -> Vec<Series> {
        kinds
            .iter()
            .map(|&k| Series {
                name: k.name().to_string(),
                points: pts
                    .iter()
                    .filter(|p| p.task == t && p.kind == k)
                    .map(|p| (p.radius, value(p)))
                    .collect(),
            })
            .collect()
    };
    let mut panels = Vec::new();
    for &t in &tasks {
        panels.push(LinePanel {
            title: format!("{}: task metric", t.name()),
            y_label: "task metric (%)".into(),
            series: series(t, |p| p.metric),
        });
        panels.push(LinePanel {
            title: format!("{}: collisions", t.name()),
            y_label: "collisions / episode".into(),
            series: series(t, |p| p.collisions),
        });
    }
    let fig = LineFigure {
        panels,
        cols: 2,
        x_label: "sensing radius (arena units)".into(),
    };
    chart::save(&fig, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn legend_names_take_the_last_components_or_the_whole_path() {
        assert_eq!(legend_name(Path::new("runs/a/bc-rnn-s0"), 2), "a/bc-rnn-s0");
        assert_eq!(legend_name(Path::new("runs/a/bc-rnn-s0"), 1), "bc-rnn-s0");
        assert_eq!(legend_name(Path::new("."), 1), ".");
        assert_eq!(legend_name(Path::new("/"), 1), "/");
    }

    #[test]
    fn smoothing_averages_the_window_and_skips_non_finite_values() {
        let s = [(0.0, 1.0), (1.0, f64::NAN), (2.0, 3.0), (3.0, 5.0)];
        let got = smooth(&s, 2);
        assert_eq!(got[0], (0.0, 1.0));
        assert_eq!(got[1], (1.0, 1.0));
        assert_eq!(got[2], (2.0, 3.0));
        assert_eq!(got[3], (3.0, 4.0));
        assert!(smooth(&[(0.0, f64::NAN)], 10)[0].1.is_nan());
    }

    #[test]
    fn the_eval_panel_reads_only_rows_with_an_evaluation() {
        let rows: Vec<serde_json::Value> = vec![
            serde_json::json!({"env_steps": 100, "metric_mean": 10.0}),
            serde_json::json!({"env_steps": 200, "metric_mean": 20.0, "eval": {"metric_mean": 50.0}}),
        ];
        assert_eq!(
            training_points(&rows, "metric_mean", Source::Eval),
            [(200.0, 50.0)]
        );
        assert_eq!(
            training_points(&rows, "metric_mean", Source::Train),
            [(100.0, 10.0), (200.0, 20.0)]
        );
        assert_eq!(
            training_points(&rows, "metric_mean", Source::TrainSmoothed),
            [(100.0, 10.0), (200.0, 15.0)]
        );
    }
}
