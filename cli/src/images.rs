//! `codimad render-obs`: every observation channel of one state of each
//! task as heat maps, and a top-down map of that state, as PNG or SVG.
//!
//! # Layout
//! - [`RenderObsArgs`], [`run`]: the subcommand.
//! - [`arena_shapes`]: a state as [`Shape`]s in arena units, also the
//!   background of Fig. 5 (`figures`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use codimad_sim::{
    AutoresetMode, BatchConfig, Env, EnvConfig, ScriptedTeam, TaskKind, TaskParams, TaskState,
    Team, VecEnv, View, ViewSet, CELLS, GRID,
};

use crate::chart::{self, ArenaFigure, ArenaPanel, Channel, ColourMap, Format, GridFigure, Shape};

/// Arguments of `codimad render-obs`.
#[derive(Args)]
pub struct RenderObsArgs {
    /// Folder for the figures.
    #[arg(long, default_value = "docs/img")]
    out: PathBuf,
    /// Episode seed.
    #[arg(long, default_value_t = 3)]
    seed: u64,
    /// Scripted steps taken before the snapshot.
    #[arg(long, default_value_t = 30)]
    steps: usize,
    /// Robot whose views are drawn.
    #[arg(long, default_value_t = 0)]
    robot: usize,
    /// File format of the figures.
    #[arg(long, value_enum, default_value_t = Format::Png)]
    format: Format,
}

/// A point in arena units as the figures' `(x, y)`.
pub(crate) fn xy(v: codimad_sim::Vec2) -> (f64, f64) {
    (f64::from(v.x), f64::from(v.y))
}

/// The state of `env` as shapes in arena units: uncovered coverage cells
/// (green), obstacles (grey), the evader (red, with its capture circle),
/// the goal (green) and the box (brown), robot `i` in `robot_colour(i)`
/// with a 0.5 s velocity segment, and around robot `highlight` its LiDAR
/// range.
pub fn arena_shapes(
    env: &Env,
    highlight: Option<usize>,
    robot_colour: impl Fn(usize) -> [u8; 3],
) -> Vec<Shape> {
    let c = &env.config().common;
    let rect = |centre: codimad_sim::Vec2, half: codimad_sim::Vec2, color| Shape::Rect {
        min: xy(centre - half),
        max: xy(centre + half),
        color,
    };
    let disc = |centre, radius: f32, color, ring| Shape::Disc {
        centre: xy(centre),
        radius: f64::from(radius),
        color,
        ring,
    };
    let mut shapes = Vec::new();
    if let (TaskState::Coverage(cov), TaskParams::Coverage(t)) = (env.task(), &env.config().task) {
        let half = codimad_sim::Vec2::splat(t.cell_size / 2.0);
        shapes.extend(
            cov.uncovered_cells()
                .map(|p| rect(p, half, [205, 230, 205])),
        );
    }
    shapes.extend(
        env.arena()
            .obstacles
            .iter()
            .map(|o| rect(o.center, o.half, [90, 90, 90])),
    );
    match env.task() {
        TaskState::Coverage(_) => {}
        TaskState::Pursuit(p) => {
            shapes.push(disc(p.evader(), p.evader_radius(), [220, 30, 30], false));
            shapes.push(disc(p.evader(), p.capture_radius(), [220, 30, 30], true));
        }
        TaskState::BoxPushing(b) => {
            shapes.push(disc(b.goal(), b.goal_radius(), [60, 170, 60], false));
            let r = b.box_rect();
            shapes.push(rect(r.center, r.half, [160, 100, 40]));
        }
    }
    for (i, (p, v)) in env
        .robot_positions()
        .iter()
        .zip(env.robot_velocities())
        .enumerate()
    {
        let col = robot_colour(i);
        shapes.push(disc(*p, c.robot_radius, col, false));
        if highlight == Some(i) {
            shapes.push(disc(*p, c.lidar_range, col, true));
        }
        shapes.push(Shape::Segment {
            from: xy(*p),
            to: xy(*p + *v * 0.5),
            color: col,
        });
    }
    shapes
}

/// Runs `codimad render-obs`.
pub fn run(a: RenderObsArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    for task in TaskKind::ALL {
        let cfg = EnvConfig::new(task);
        anyhow::ensure!(
            a.robot < cfg.common.n_robots,
            "--robot must be below {}",
            cfg.common.n_robots
        );
        let mut vec = VecEnv::new(BatchConfig {
            env: cfg,
            num_envs: 1,
            seed: a.seed,
            views: ViewSet::all(),
            autoreset: AutoresetMode::Disabled,
        })?;
        let n = vec.n_robots();
        let mut act = vec![0.0f32; 2 * n];
        for _ in 0..a.steps {
            if vec.envs()[0].is_done() {
                break;
            }
            ScriptedTeam::default().act(&vec.envs()[0], &mut act);
            vec.step(&act)?;
        }
        let b = vec.buffers();
        let i = a.robot;
        let ol = &b.view(View::OracleLocal)[i * 2 * CELLS..(i + 1) * 2 * CELLS];
        let og = &b.view(View::OracleGlobal)[i * 3 * CELLS..(i + 1) * 3 * CELLS];
        let st = &b.view(View::Student)[i * 4 * CELLS..(i + 1) * 4 * CELLS];
        let row = |view: &[f32], names: &[(&str, ColourMap)]| -> Vec<Channel> {
            names
                .iter()
                .enumerate()
                .map(|(k, &(title, map))| Channel {
                    title: title.into(),
                    values: view[k * CELLS..(k + 1) * CELLS].to_vec(),
                    map,
                })
                .collect()
        };
        let (seq, div) = (ColourMap::Sequential, ColourMap::Diverging);
        let mut top = row(
            ol,
            &[
                ("oracle local: LiDAR", seq),
                ("oracle local: velocity", div),
            ],
        );
        top.extend(row(
            og,
            &[
                ("oracle global: ego", seq),
                ("oracle global: teammates", seq),
                ("oracle global: task", seq),
            ],
        ));
        let bottom = row(
            st,
            &[
                ("student: LiDAR", seq),
                ("student: velocity", div),
                ("student: teammates", seq),
                ("student: task", seq),
            ],
        );
        let ext = a.format.extension();
        let p = a.out.join(format!("obs_{}.{ext}", task.name()));
        chart::save(
            &GridFigure {
                rows: vec![top, bottom],
                side: GRID,
            },
            &p,
        )?;
        let env = &vec.envs()[0];
        let arena = ArenaFigure {
            panels: vec![ArenaPanel {
                title: format!("{}: seed {}, robot {i} highlighted", task.name(), a.seed),
                side: f64::from(env.config().common.arena_size),
                shapes: arena_shapes(env, Some(i), chart::palette),
                tracks: Vec::new(),
            }],
        };
        let q = a.out.join(format!("arena_{}.{ext}", task.name()));
        chart::save(&arena, &q)?;
        println!("wrote {} and {}", p.display(), q.display());
    }
    Ok(())
}
