//! The paper's Fig. 4 (multi-modal oracle actions and what each student
//! makes of them) and Fig. 5 (five rollouts from one initial state).

use std::path::Path;

use anyhow::{Context, Result};
use codimad_policies::envs::local_env;
use codimad_policies::student::dataset::Dataset;
use codimad_policies::student::StudentPolicy;
use codimad_sim::{View, ViewSet, CELLS};

use crate::chart::{self, ArenaFigure, ArenaPanel, Layer, ScatterFigure, ScatterPanel};
use crate::images::{arena_shapes, xy};

/// Student observations pooled to 4 x 8 x 8 (mean of 4 x 4 cells): the
/// space the nearest-neighbour search runs in.
fn pooled(obs: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0f32; 4 * 64];
    for c in 0..4 {
        for y in 0..32 {
            for x in 0..32 {
                out[c * 64 + (y / 4) * 8 + x / 4] += obs[c * CELLS + y * 32 + x] / 16.0;
            }
        }
    }
    out
}

/// Two-means on 2D points: (labels, centres), started from the two points
/// farthest apart along the first principal direction.
fn two_means(p: &[[f32; 2]]) -> (Vec<usize>, [[f32; 2]; 2]) {
    let n = p.len() as f32;
    let m = p
        .iter()
        .fold([0.0, 0.0], |a, q| [a[0] + q[0] / n, a[1] + q[1] / n]);
    let far = |from: [f32; 2]| {
        *p.iter()
            .max_by(|a, b| {
                let da = (a[0] - from[0]).powi(2) + (a[1] - from[1]).powi(2);
                let db = (b[0] - from[0]).powi(2) + (b[1] - from[1]).powi(2);
                da.total_cmp(&db)
            })
            .expect("points")
    };
    let a = far(m);
    let mut c = [a, far(a)];
    let mut lab = vec![0usize; p.len()];
    for _ in 0..20 {
        for (i, q) in p.iter().enumerate() {
            let d = |k: usize| (q[0] - c[k][0]).powi(2) + (q[1] - c[k][1]).powi(2);
            lab[i] = usize::from(d(1) < d(0));
        }
        for (k, ck) in c.iter_mut().enumerate() {
            let pts: Vec<&[f32; 2]> = p
                .iter()
                .zip(&lab)
                .filter(|(_, l)| **l == k)
                .map(|(q, _)| q)
                .collect();
            if !pts.is_empty() {
                let l = pts.len() as f32;
                *ck = pts
                    .iter()
                    .fold([0.0, 0.0], |a, q| [a[0] + q[0] / l, a[1] + q[1] / l]);
            }
        }
    }
    (lab, c)
}

/// Ashman's D of a two-means split (separation over pooled spread), and the
/// smaller cluster's share.
fn bimodality(p: &[[f32; 2]]) -> (f32, f32, Vec<usize>, [[f32; 2]; 2]) {
    let (lab, c) = two_means(p);
    let mut var = [0.0f32; 2];
    let mut cnt = [0usize; 2];
    for (q, &l) in p.iter().zip(&lab) {
        var[l] += (q[0] - c[l][0]).powi(2) + (q[1] - c[l][1]).powi(2);
        cnt[l] += 1;
    }
    let v = |k: usize| var[k] / cnt[k].max(1) as f32 / 2.0;
    let sep = ((c[0][0] - c[1][0]).powi(2) + (c[0][1] - c[1][1]).powi(2)).sqrt();
    let d = std::f32::consts::SQRT_2 * sep / (v(0) + v(1)).max(1e-6).sqrt();
    let share = cnt[0].min(cnt[1]) as f32 / p.len() as f32;
    (d, share, lab, c)
}

/// Runs `pol` over the first `upto + 1` rows of a sequence with `copies`
/// copies in a batch; the actions of the last step.
fn act_after_history(
    pol: &mut StudentPolicy,
    hist: &[&[f32]],
    copies: usize,
) -> Result<Vec<[f32; 2]>> {
    let mut last = Vec::new();
    for (t, o) in hist.iter().enumerate() {
        let mut batch = Vec::with_capacity(copies * 4 * CELLS);
        for _ in 0..copies {
            batch.extend_from_slice(o);
        }
        let a = pol.act(&batch, &vec![t == 0; copies])?;
        last = a.chunks(2).map(|c| [c[0], c[1]]).collect();
    }
    Ok(last)
}

/// Fig. 4: finds a dataset observation whose 200 nearest neighbours (in
/// other sequences) have the most bimodal oracle actions, and plots (a)
/// those actions, (b) 200 CoDiMAD samples for that observation (its own
/// history, independent noise), (c) the BC-RNN output. Writes the figure
/// and a JSON of the numbers beside it; returns a one-line summary.
pub fn fig4(data: &Dataset, codimad: &Path, bc: &Path, out: &Path) -> Result<String> {
    let rows = data.rows();
    anyhow::ensure!(
        rows >= 50,
        "the dataset has {rows} rows: too few for Fig. 4"
    );
    let k = 200.min(rows / 4);
    let (score, row, nn) = most_bimodal_neighbourhood(data, k)?;
    let oracle: Vec<[f32; 2]> = nn
        .iter()
        .map(|&j| [data.action[2 * j], data.action[2 * j + 1]])
        .collect();
    let (_, share, lab, centres) = bimodality(&oracle);
    // The row's own history: earlier rows of its sequence, in order.
    let hist: Vec<&[f32]> = (0..=row)
        .filter(|&j| data.seq[j] == data.seq[row])
        .map(|j| &data.obs[j * 4 * CELLS..(j + 1) * 4 * CELLS])
        .collect();
    let mut cd = StudentPolicy::load(codimad, 4)
        .with_context(|| format!("loading {}", codimad.display()))?;
    let samples = act_after_history(&mut cd, &hist, 200)?;
    let mut bcp =
        StudentPolicy::load(bc, 0).with_context(|| format!("loading {}", bc.display()))?;
    let bc_out = act_after_history(&mut bcp, &hist, 1)?[0];
    let nearest = |a: &[f32; 2]| {
        let d = |c: usize| (a[0] - centres[c][0]).powi(2) + (a[1] - centres[c][1]).powi(2);
        usize::from(d(1) < d(0))
    };
    let in1 = samples.iter().filter(|a| nearest(a) == 1).count();
    let vmax = f64::from(data.manifest.env.common.max_speed);
    let fig = fig4_figure(&oracle, &lab, &samples, bc_out, vmax);
    chart::save(&fig, out)?;
    let note = serde_json::json!({
        "row": row, "neighbours": k, "ashman_d": score, "minor_cluster_share": share,
        "cluster_centres": centres, "codimad_samples": samples.len(),
        "codimad_in_cluster": [samples.len() - in1, in1], "bc_rnn_output": bc_out,
        "oracle_in_cluster": [lab.iter().filter(|l| **l == 0).count(), lab.iter().filter(|l| **l == 1).count()],
    });
    std::fs::write(
        out.with_extension("json"),
        serde_json::to_vec_pretty(&note)?,
    )?;
    Ok(format!(
        "row {row}: oracle clusters {}/{} (Ashman's D {score:.2}), CoDiMAD samples {}/{} in them, BC-RNN at ({:.1}, {:.1})",
        note["oracle_in_cluster"][0], note["oracle_in_cluster"][1], samples.len() - in1, in1, bc_out[0], bc_out[1]
    ))
}

/// Fig. 4's three panels: the oracle's neighbours' actions by cluster
/// (`lab`), CoDiMAD's samples and BC-RNN's output over faint clusters,
/// on `[-vmax, vmax]²`.
fn fig4_figure(
    oracle: &[[f32; 2]],
    lab: &[usize],
    samples: &[[f32; 2]],
    bc_out: [f32; 2],
    vmax: f64,
) -> ScatterFigure {
    let pts = |v: &[[f32; 2]]| -> Vec<(f64, f64)> {
        v.iter()
            .map(|a| (f64::from(a[0]), f64::from(a[1])))
            .collect()
    };
    let cluster = |l: usize| -> Vec<[f32; 2]> {
        oracle
            .iter()
            .zip(lab)
            .filter(|x| *x.1 == l)
            .map(|x| *x.0)
            .collect()
    };
    let (c0, c1) = (cluster(0), cluster(1));
    let faint = |a: &[[f32; 2]], color| Layer {
        name: None,
        points: pts(a),
        color,
        radius: 2,
    };
    let background = || vec![faint(&c0, [170, 200, 225]), faint(&c1, [250, 205, 160])];
    let oracle_panel = ScatterPanel {
        title: format!("(a) oracle: {} neighbours", oracle.len()),
        layers: [(&c0, 0), (&c1, 1)]
            .into_iter()
            .map(|(c, l)| Layer {
                name: Some(format!("cluster {}: {} actions", l + 1, c.len())),
                points: pts(c),
                color: chart::palette(l),
                radius: 3,
            })
            .collect(),
    };
    let mut codimad_layers = background();
    codimad_layers.push(Layer {
        name: Some(format!("{} CoDiMAD samples", samples.len())),
        points: pts(samples),
        color: [40, 40, 40],
        radius: 2,
    });
    let mut bc_layers = background();
    bc_layers.push(Layer {
        name: Some("BC-RNN output".into()),
        points: pts(&[bc_out]),
        color: [214, 39, 40],
        radius: 6,
    });
    ScatterFigure {
        panels: vec![
            oracle_panel,
            ScatterPanel {
                title: format!("(b) CoDiMAD: {} samples", samples.len()),
                layers: codimad_layers,
            },
            ScatterPanel {
                title: "(c) BC-RNN output".into(),
                layers: bc_layers,
            },
        ],
        range: vmax,
        x_label: "action vx (units / s)".into(),
        y_label: "action vy (units / s)".into(),
    }
}

/// Among 150 candidate rows, the one whose `k` nearest rows of other
/// sequences (by pooled view) hold the most bimodal oracle actions (a
/// minor cluster of at least 20 %): (Ashman's D, the row, its neighbours).
fn most_bimodal_neighbourhood(data: &Dataset, k: usize) -> Result<(f32, usize, Vec<usize>)> {
    let rows = data.rows();
    let feats: Vec<Vec<f32>> = (0..rows)
        .map(|r| pooled(&data.obs[r * 4 * CELLS..(r + 1) * 4 * CELLS]))
        .collect();
    let n_cand = 150.min(rows);
    let mut best: Option<(f32, usize, Vec<usize>)> = None;
    for ci in 0..n_cand {
        let r = ci * rows / n_cand;
        let mut d: Vec<(f32, usize)> = (0..rows)
            .filter(|&j| data.seq[j] != data.seq[r])
            .map(|j| {
                (
                    feats[j]
                        .iter()
                        .zip(&feats[r])
                        .map(|(a, b)| (a - b) * (a - b))
                        .sum(),
                    j,
                )
            })
            .collect();
        if d.len() < k {
            continue;
        }
        d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
        let nn: Vec<usize> = d[..k].iter().map(|x| x.1).collect();
        let acts: Vec<[f32; 2]> = nn
            .iter()
            .map(|&j| [data.action[2 * j], data.action[2 * j + 1]])
            .collect();
        let (score, share, _, _) = bimodality(&acts);
        if share >= 0.2 && best.as_ref().is_none_or(|b| score > b.0) {
            best = Some((score, r, nn));
        }
    }
    best.context("no observation has neighbours with two balanced action clusters")
}

/// Fig. 5: five rollouts of each student (sampling seeds 0..5) from one
/// initial state (env seed 4_000_000), drawn over that state.
pub fn fig5(codimad: &Path, bc: &Path, out: &Path) -> Result<()> {
    let mut panels = Vec::new();
    for (name, dir) in [("CoDiMAD", codimad), ("BC-RNN", bc)] {
        let env_cfg = StudentPolicy::load(dir, 0)?.meta().env.clone();
        let mut start = local_env(env_cfg.clone(), 1, 4_000_000, ViewSet::of(&[View::Student]))?;
        start.reset(4_000_000)?;
        // The robots' start in dark grey: the colours belong to the rollouts.
        let shapes = arena_shapes(&start.batch().vec_env().envs()[0], None, |_| [60, 60, 60]);
        let mut tracks = Vec::new();
        for k in 0..5u64 {
            let mut pol = StudentPolicy::load(dir, k)?;
            let mut env = local_env(env_cfg.clone(), 1, 4_000_000, ViewSet::of(&[View::Student]))?;
            env.reset(4_000_000)?;
            let n = env.n_robots();
            let mut reset = vec![true; n];
            let mut points = Vec::new();
            let metric = loop {
                let a = pol.act(env.view(View::Student), &reset)?;
                env.step(&a)?;
                reset = vec![false; n];
                if let Some(info) = env.final_info()[0] {
                    break info.metric;
                }
                points.extend(
                    env.batch().vec_env().envs()[0]
                        .robot_positions()
                        .iter()
                        .map(|&p| xy(p)),
                );
            };
            tracks.push(Layer {
                name: Some(format!("sampling seed {k}: metric {metric:.0}")),
                points,
                color: chart::palette(k as usize),
                radius: 1,
            });
        }
        panels.push(ArenaPanel {
            title: format!("{name}: 5 rollouts from one initial state"),
            side: f64::from(env_cfg.common.arena_size),
            shapes,
            tracks,
        });
    }
    chart::save(&ArenaFigure { panels }, out)
}

/// Arguments of `codimad figures`.
#[derive(clap::Args)]
pub struct FiguresArgs {
    /// The dataset the students were trained on.
    #[arg(long)]
    dataset: std::path::PathBuf,
    /// A CoDiMAD student folder.
    #[arg(long)]
    codimad: std::path::PathBuf,
    /// A BC-RNN student folder.
    #[arg(long)]
    bc_rnn: std::path::PathBuf,
    /// Output folder: fig4_modes.png (and .json) and fig5_rollouts.png.
    #[arg(long)]
    out: std::path::PathBuf,
    /// File format of the two figures.
    #[arg(long, value_enum, default_value_t = chart::Format::Png)]
    format: chart::Format,
}

/// `codimad figures`: Fig. 4 and Fig. 5 of two trained students, outside
/// the pipeline.
pub fn run(a: FiguresArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let data =
        Dataset::load(&a.dataset).with_context(|| format!("loading {}", a.dataset.display()))?;
    let ext = a.format.extension();
    let note = fig4(
        &data,
        &a.codimad,
        &a.bc_rnn,
        &a.out.join(format!("fig4_modes.{ext}")),
    )?;
    println!("fig 4: {note}");
    let f5 = a.out.join(format!("fig5_rollouts.{ext}"));
    fig5(&a.codimad, &a.bc_rnn, &f5)?;
    println!("fig 5: {}", f5.display());
    Ok(())
}
