//! `codimad render-obs`: PNG pictures of every observation channel of one
//! state of each task, and a top-down picture of that state.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use codimad_sim::{
    AutoresetMode, BatchConfig, Env, EnvConfig, ScriptedTeam, TaskKind, TaskState, Team, VecEnv,
    View, ViewSet, CELLS, GRID,
};

/// Arguments of `codimad render-obs`.
#[derive(Args)]
pub struct RenderObsArgs {
    /// Folder for the PNG files.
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
}

/// An RGB image.
pub struct Image {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Image {
    /// A `w` × `h` image filled with `bg`.
    pub fn new(w: usize, h: usize, bg: [u8; 3]) -> Self {
        Self {
            w,
            h,
            px: bg.iter().copied().cycle().take(w * h * 3).collect(),
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.w
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.h
    }

    /// Copies `src` with its top-left corner at (x, y), clipped.
    pub fn blit(&mut self, src: &Image, x: usize, y: usize) {
        for sy in 0..src.h {
            for sx in 0..src.w {
                let k = (sy * src.w + sx) * 3;
                self.set(x + sx, y + sy, [src.px[k], src.px[k + 1], src.px[k + 2]]);
            }
        }
    }

    /// Sets pixel (x, y) to `c` (outside the image: nothing).
    pub fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let k = (y * self.w + x) * 3;
            self.px[k..k + 3].copy_from_slice(&c);
        }
    }

    /// Fills the rectangle [x0, x1) × [y0, y1) with `c`.
    pub fn fill_rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, c: [u8; 3]) {
        let (xa, xb) = (x0.max(0.0) as usize, (x1.max(0.0) as usize).min(self.w));
        let (ya, yb) = (y0.max(0.0) as usize, (y1.max(0.0) as usize).min(self.h));
        for y in ya..yb {
            for x in xa..xb {
                self.set(x, y, c);
            }
        }
    }

    /// A disc (or, with `ring`, its outline) of radius `r` at (cx, cy).
    pub fn disc(&mut self, cx: f32, cy: f32, r: f32, c: [u8; 3], ring: bool) {
        let (x0, x1) = ((cx - r - 1.0).max(0.0) as usize, (cx + r + 1.0) as usize);
        let (y0, y1) = ((cy - r - 1.0).max(0.0) as usize, (cy + r + 1.0) as usize);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)).sqrt();
                if (ring && (d - r).abs() < 0.8) || (!ring && d <= r) {
                    self.set(x, y, c);
                }
            }
        }
    }

    /// Writes the image as PNG.
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("png.tmp");
        let f =
            std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()?.write_image_data(&self.px)?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}

/// Sequential colour map for values in [0, 1] (dark blue to yellow).
fn seq(v: f32) -> [u8; 3] {
    let v = v.clamp(0.0, 1.0);
    let stops = [
        [13.0, 8.0, 135.0],
        [126.0, 3.0, 168.0],
        [204.0, 71.0, 120.0],
        [248.0, 149.0, 64.0],
        [240.0, 249.0, 33.0],
    ];
    let x = v * 4.0;
    let i = (x.floor() as usize).min(3);
    let f = x - i as f32;
    let mut c = [0u8; 3];
    for k in 0..3 {
        c[k] = (stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) as u8;
    }
    c
}

/// Diverging colour map for values in [-1, 1] (blue, white, red).
fn div(v: f32) -> [u8; 3] {
    let v = v.clamp(-1.0, 1.0);
    if v < 0.0 {
        let f = 1.0 + v;
        [(255.0 * f) as u8, (255.0 * f) as u8, 255]
    } else {
        let f = 1.0 - v;
        [255, (255.0 * f) as u8, (255.0 * f) as u8]
    }
}

const SCALE: usize = 8;
const PAD: usize = 6;

/// Draws channels left to right at `row`; `signed[k]` picks the diverging map.
fn draw_channels(img: &mut Image, row: usize, chans: &[&[f32]], signed: &[bool]) {
    for (k, ch) in chans.iter().enumerate() {
        let ox = PAD + k * (GRID * SCALE + PAD);
        let oy = PAD + row * (GRID * SCALE + PAD);
        for r in 0..GRID {
            for c in 0..GRID {
                let v = ch[r * GRID + c];
                let col = if signed[k] { div(v) } else { seq(v) };
                img.fill_rect(
                    (ox + c * SCALE) as f32,
                    (oy + r * SCALE) as f32,
                    (ox + (c + 1) * SCALE) as f32,
                    (oy + (r + 1) * SCALE) as f32,
                    col,
                );
            }
        }
    }
}

/// Top-down picture of an env state, 3 pixels per arena unit.
pub fn draw_arena(env: &Env, highlight: Option<usize>) -> Image {
    let c = &env.config().common;
    let s = 3.0;
    let side = (c.arena_size * s) as usize;
    let mut img = Image::new(side, side, [250, 250, 250]);
    let y = |wy: f32| (c.arena_size - wy) * s;
    if let TaskState::Coverage(cov) = env.task() {
        // Uncovered free cells shaded; covered ones stay white.
        let cs = c.arena_size / (c.arena_size / 5.0).ceil();
        for p in cov.uncovered_cells() {
            img.fill_rect(
                (p.x - cs / 2.0) * s,
                y(p.y + cs / 2.0),
                (p.x + cs / 2.0) * s,
                y(p.y - cs / 2.0),
                [205, 230, 205],
            );
        }
    }
    for o in &env.arena().obstacles {
        img.fill_rect(
            (o.center.x - o.half.x) * s,
            y(o.center.y + o.half.y),
            (o.center.x + o.half.x) * s,
            y(o.center.y - o.half.y),
            [90, 90, 90],
        );
    }
    match env.task() {
        TaskState::Coverage(_) => {}
        TaskState::Pursuit(p) => {
            img.disc(
                p.evader().x * s,
                y(p.evader().y),
                p.evader_radius() * s,
                [220, 30, 30],
                false,
            );
            img.disc(
                p.evader().x * s,
                y(p.evader().y),
                p.capture_radius() * s,
                [220, 30, 30],
                true,
            );
        }
        TaskState::BoxPushing(b) => {
            img.disc(
                b.goal().x * s,
                y(b.goal().y),
                b.goal_radius() * s,
                [60, 170, 60],
                false,
            );
            let r = b.box_rect();
            img.fill_rect(
                (r.center.x - r.half.x) * s,
                y(r.center.y + r.half.y),
                (r.center.x + r.half.x) * s,
                y(r.center.y - r.half.y),
                [160, 100, 40],
            );
        }
    }
    let colors = [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [23, 190, 207],
    ];
    for (i, (p, v)) in env
        .robot_positions()
        .iter()
        .zip(env.robot_velocities())
        .enumerate()
    {
        let col = colors[i % colors.len()];
        img.disc(p.x * s, y(p.y), c.robot_radius * s, col, false);
        if highlight == Some(i) {
            img.disc(p.x * s, y(p.y), c.lidar_range * s, col, true);
        }
        // Velocity arrow: a dotted line over 0.5 s of motion.
        for k in 0..20 {
            let q = *p + *v * (0.5 * k as f32 / 20.0);
            img.disc(q.x * s, y(q.y), 1.0, col, false);
        }
    }
    img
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
            ScriptedTeam.act(&vec.envs()[0], &mut act);
            vec.step(&act)?;
        }
        let b = vec.buffers();
        let i = a.robot;
        let ol = &b.view(View::OracleLocal)[i * 2 * CELLS..(i + 1) * 2 * CELLS];
        let og = &b.view(View::OracleGlobal)[i * 3 * CELLS..(i + 1) * 3 * CELLS];
        let st = &b.view(View::Student)[i * 4 * CELLS..(i + 1) * 4 * CELLS];
        let cell = |s: &[f32], k: usize| -> Vec<f32> { s[k * CELLS..(k + 1) * CELLS].to_vec() };
        let w = PAD + 5 * (GRID * SCALE + PAD);
        let h = PAD + 2 * (GRID * SCALE + PAD);
        let mut img = Image::new(w, h, [255, 255, 255]);
        let (l0, l1) = (cell(ol, 0), cell(ol, 1));
        let (g0, g1, g2) = (cell(og, 0), cell(og, 1), cell(og, 2));
        draw_channels(
            &mut img,
            0,
            &[&l0, &l1, &g0, &g1, &g2],
            &[false, true, false, false, false],
        );
        let (s0, s1, s2, s3) = (cell(st, 0), cell(st, 1), cell(st, 2), cell(st, 3));
        draw_channels(
            &mut img,
            1,
            &[&s0, &s1, &s2, &s3],
            &[false, true, false, false],
        );
        let p = a.out.join(format!("obs_{}.png", task.name()));
        img.save(&p)?;
        let q = a.out.join(format!("arena_{}.png", task.name()));
        draw_arena(&vec.envs()[0], Some(i)).save(&q)?;
        println!("wrote {} and {}", p.display(), q.display());
    }
    Ok(())
}
