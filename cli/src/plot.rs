//! `codimad plot-training RUN_DIR`: learning curves of a MAPPO run as PNG.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use crate::font::{draw_text, text_width};
use crate::images::Image;

/// Arguments of `codimad plot-training`.
#[derive(Args)]
pub struct PlotArgs {
    /// Run folders holding `metrics.jsonl`; several runs share each panel.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Output PNG (default: RUN_DIR/training.png of the first run).
    #[arg(long)]
    out: Option<PathBuf>,
}

const COLORS: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

/// One panel: several (x, y) series with a title.
pub struct Panel<'a> {
    /// The figure's title.
    pub title: &'a str,
    /// The curves: a legend name and its (x, y) points.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
}

/// Draws panels in a grid of `cols` columns with axes, ticks and legends.
pub fn draw_panels(panels: &[Panel<'_>], cols: usize, xlabel: &str) -> Image {
    let (pw, ph) = (460usize, 300usize);
    let rows = panels.len().div_ceil(cols);
    let mut img = Image::new(cols * pw, rows * ph, [255, 255, 255]);
    for (k, p) in panels.iter().enumerate() {
        let (ox, oy) = ((k % cols) * pw, (k / cols) * ph);
        draw_panel(&mut img, p, (ox, oy), (pw, ph), xlabel);
    }
    img
}

/// The plot area of a panel in pixels (left, right, top, bottom) and its
/// data ranges (x0, x1, y0, y1).
struct Frame {
    px: (usize, usize, usize, usize),
    data: (f64, f64, f64, f64),
}

impl Frame {
    fn sx(&self, x: f64) -> f64 {
        let (l, r, _, _) = self.px;
        let (x0, x1, _, _) = self.data;
        l as f64 + (x - x0) / (x1 - x0) * (r - l) as f64
    }

    fn sy(&self, y: f64) -> f64 {
        let (_, _, t, b) = self.px;
        let (_, _, y0, y1) = self.data;
        b as f64 - (y - y0) / (y1 - y0) * (b - t) as f64
    }
}

/// One panel at `(ox, oy)` of size `(pw, ph)`: title, axes, series, legend.
fn draw_panel(
    img: &mut Image,
    p: &Panel<'_>,
    (ox, oy): (usize, usize),
    (pw, ph): (usize, usize),
    xlabel: &str,
) {
    let (l, r, t, b) = (ox + 62, ox + pw - 16, oy + 30, oy + ph - 40);
    draw_text(
        img,
        ox + (pw - text_width(p.title, 2)) / 2,
        oy + 8,
        p.title,
        2,
        [0, 0, 0],
    );
    let pts: Vec<(f64, f64)> = p
        .series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .filter(|(_, y)| y.is_finite())
        .collect();
    if pts.is_empty() {
        draw_text(img, l + 20, (t + b) / 2, "no data", 2, [120, 120, 120]);
        return;
    }
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in &pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let f = Frame {
        px: (l, r, t, b),
        data: (x0, x1, y0, y1),
    };
    draw_axes(img, &f, xlabel);
    for (si, (name, s)) in p.series.iter().enumerate() {
        let c = COLORS[si % COLORS.len()];
        let mut prev: Option<(f64, f64)> = None;
        for &(x, y) in s.iter().filter(|(_, y)| y.is_finite()) {
            let q = (f.sx(x), f.sy(y));
            if let Some(pp) = prev {
                line(img, pp, q, c);
            }
            img.disc(q.0 as f32, q.1 as f32, 1.5, c, false);
            prev = Some(q);
        }
        if p.series.len() > 1 {
            let ly = t + 4 + si * 12;
            img.fill_rect(
                (r - 110) as f32,
                (ly + 2) as f32,
                (r - 98) as f32,
                (ly + 5) as f32,
                c,
            );
            draw_text(img, r - 94, ly, name, 1, [0, 0, 0]);
        }
    }
}

/// The axes, grid lines, ticks with their labels, and the x label.
fn draw_axes(img: &mut Image, f: &Frame, xlabel: &str) {
    let (l, r, t, b) = f.px;
    let (x0, x1, y0, y1) = f.data;
    img.fill_rect(l as f32, t as f32, (l + 1) as f32, b as f32, [0, 0, 0]);
    img.fill_rect(l as f32, b as f32, r as f32, (b + 1) as f32, [0, 0, 0]);
    for i in 0..=4 {
        let fy = y0 + (y1 - y0) * i as f64 / 4.0;
        let py = f.sy(fy) as usize;
        img.fill_rect(
            (l + 1) as f32,
            py as f32,
            r as f32,
            (py + 1) as f32,
            [230, 230, 230],
        );
        let label = fmt_tick(fy, (y1 - y0) / 4.0);
        draw_text(
            img,
            l.saturating_sub(text_width(&label, 1) + 4),
            py.saturating_sub(3),
            &label,
            1,
            [60, 60, 60],
        );
        let fx = x0 + (x1 - x0) * i as f64 / 4.0;
        let px = f.sx(fx) as usize;
        img.fill_rect(
            px as f32,
            b as f32,
            (px + 1) as f32,
            (b + 4) as f32,
            [0, 0, 0],
        );
        let label = fmt_tick(fx, (x1 - x0) / 4.0);
        draw_text(
            img,
            px.saturating_sub(text_width(&label, 1) / 2),
            b + 7,
            &label,
            1,
            [60, 60, 60],
        );
    }
    draw_text(
        img,
        (l + r - text_width(xlabel, 1)) / 2,
        b + 22,
        xlabel,
        1,
        [0, 0, 0],
    );
}

fn line(img: &mut Image, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let f = i as f64 / n as f64;
        let x = a.0 + (b.0 - a.0) * f;
        let y = a.1 + (b.1 - a.1) * f;
        img.fill_rect(x as f32, y as f32, x as f32 + 2.0, y as f32 + 2.0, c);
    }
}

/// A tick label with as many decimals as the tick spacing `step` needs.
fn fmt_tick(v: f64, step: f64) -> String {
    let a = v.abs().max(step.abs());
    if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}K", v / 1e3)
    } else {
        let decimals = (-(step.abs().max(1e-12)).log10()).ceil().clamp(0.0, 4.0) as usize;
        format!("{v:.decimals$}")
    }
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

/// Each run folder's name and the rows of its `metrics.jsonl` (at least one).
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
        let name = dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        runs.push((name, rows));
    }
    Ok(runs)
}

/// The learning curves of the runs in `dirs` (their metrics.jsonl) as one PNG.
pub fn training_figure(dirs: &[PathBuf], out: &Path) -> Result<()> {
    let runs = load_runs(dirs)?;
    let get = |rows: &[serde_json::Value], key: &str, eval: bool| -> Vec<(f64, f64)> {
        rows.iter()
            .filter_map(|r| {
                let x = r["env_steps"].as_f64()?;
                let v = if eval {
                    r.get("eval")?.get(key)?
                } else {
                    r.get(key)?
                };
                Some((x, v.as_f64().unwrap_or(f64::NAN)))
            })
            .collect()
    };
    // Smooth the noisy per-iteration training metrics over 10 iterations.
    let smooth = |s: Vec<(f64, f64)>| -> Vec<(f64, f64)> {
        (0..s.len())
            .map(|i| {
                let w: Vec<f64> = s[i.saturating_sub(9)..=i]
                    .iter()
                    .map(|p| p.1)
                    .filter(|y| y.is_finite())
                    .collect();
                (
                    s[i].0,
                    if w.is_empty() {
                        f64::NAN
                    } else {
                        w.iter().sum::<f64>() / w.len() as f64
                    },
                )
            })
            .collect()
    };
    let panel = |title: &'static str, key: &str, eval: bool, sm: bool| Panel {
        title,
        series: runs
            .iter()
            .map(|(n, rows)| {
                let s = get(rows, key, eval);
                (n.clone(), if sm { smooth(s) } else { s })
            })
            .collect(),
    };
    let panels = [
        panel("mean return (train)", "mean_return", false, true),
        panel("task metric (train)", "metric_mean", false, true),
        panel("eval metric (deterministic)", "metric_mean", true, false),
        panel("collisions / episode", "collisions_mean", false, true),
        panel("value loss", "value_loss", false, true),
        panel("entropy", "entropy", false, false),
        panel("approx kl", "approx_kl", false, true),
        panel("env steps / s", "steps_per_s", false, true),
    ];
    draw_panels(&panels, 4, "env steps").save(out)
}

/// Arguments of `codimad plot-students`.
#[derive(Args)]
pub struct StudentPlotArgs {
    /// train-student output folders (their metrics.jsonl); several share each panel.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

/// `codimad plot-students`: training loss, held-out loss and held-out loss
/// with the velocity channel blanked, per epoch.
pub fn students(a: StudentPlotArgs) -> Result<()> {
    let runs = load_runs(&a.runs)?;
    let panel = |title: &'static str, key: &'static str| Panel {
        title,
        series: runs
            .iter()
            .map(|(n, rows)| {
                let pts = rows
                    .iter()
                    .filter_map(|r| Some((r["epoch"].as_f64()?, r.get(key)?.as_f64()?)))
                    .collect();
                (n.clone(), pts)
            })
            .collect(),
    };
    let panels = [
        panel("training loss", "loss"),
        panel("held-out loss", "heldout_loss"),
        panel("held-out loss, velocity blanked", "heldout_loss_blank_vel"),
    ];
    draw_panels(&panels, 3, "epoch").save(&a.out)?;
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
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

/// One point of the sensitivity figure: (task, kind, radius, metric, collisions).
fn sensitivity_point(p: &Path) -> Result<(String, String, f64, f64, f64)> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let last = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .with_context(|| format!("{}: no JSON line", p.display()))?;
    let v: serde_json::Value = serde_json::from_str(last)?;
    let policy = v["policy"].as_str().context("no `policy`")?;
    let (kind, dir) = policy.split_once(':').context("policy is not KIND:PATH")?;
    let meta = codimad_policies::student::StudentMeta::load(Path::new(dir))?;
    Ok((
        meta.env.kind().name().to_string(),
        kind.to_string(),
        meta.env.common.sensing_radius as f64,
        v["metric_mean"].as_f64().context("no metric_mean")?,
        v["collisions_mean"]
            .as_f64()
            .context("no collisions_mean")?,
    ))
}

/// `codimad plot-sensitivity`: each student's task metric and collisions
/// against its sensing radius, one panel pair per task.
pub fn sensitivity(a: SensitivityArgs) -> Result<()> {
    let mut pts = a
        .evals
        .iter()
        .map(|p| sensitivity_point(p))
        .collect::<Result<Vec<_>>>()?;
    pts.sort_by(|x, y| x.2.total_cmp(&y.2));
    let mut tasks: Vec<String> = pts.iter().map(|p| p.0.clone()).collect();
    tasks.sort();
    tasks.dedup();
    let mut kinds: Vec<String> = pts.iter().map(|p| p.1.clone()).collect();
    kinds.sort();
    kinds.dedup();
    let titles: Vec<(String, String)> = tasks
        .iter()
        .map(|t| {
            (
                format!("{t}: task metric % vs radius"),
                format!("{t}: collisions vs radius"),
            )
        })
        .collect();
    let mut panels = Vec::new();
    for (t, (mt, ct)) in tasks.iter().zip(&titles) {
        let series = |col: usize| -> Vec<(String, Vec<(f64, f64)>)> {
            kinds
                .iter()
                .map(|k| {
                    let s = pts
                        .iter()
                        .filter(|p| &p.0 == t && &p.1 == k)
                        .map(|p| (p.2, if col == 0 { p.3 } else { p.4 }))
                        .collect();
                    (k.clone(), s)
                })
                .collect()
        };
        panels.push(Panel {
            title: mt,
            series: series(0),
        });
        panels.push(Panel {
            title: ct,
            series: series(1),
        });
    }
    draw_panels(&panels, 2, "sensing radius").save(&a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
