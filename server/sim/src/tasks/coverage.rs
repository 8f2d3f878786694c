//! Cooperative coverage: visit the free space with a coverage radius r_c.

use crate::arena::Arena;
use crate::bits::{Canvas, Level};
use crate::config::{CommonConfig, CoverageConfig};
use crate::obs::{GridMap, GRID};
use crate::tasks::{Ctx, TaskStep};
use crate::Vec2;

/// The coverage grid of one episode.
#[derive(Debug, Clone)]
pub struct Coverage {
    cfg: CoverageConfig,
    /// Cells per side.
    side: usize,
    /// Cell centre inside no obstacle.
    free: Vec<bool>,
    covered: Vec<bool>,
    n_free: u32,
    n_covered: u32,
}

impl Coverage {
    /// Builds the grid over the free space of `arena` and covers what the
    /// robots see at their spawn points (no reward for those cells).
    pub(crate) fn new(cfg: &CoverageConfig, arena: &Arena, robot_pos: &[Vec2]) -> Self {
        let side = (arena.size / cfg.cell_size).ceil() as usize;
        let mut free = vec![false; side * side];
        let mut n_free = 0;
        for gy in 0..side {
            for gx in 0..side {
                let c = Vec2::new(
                    (gx as f32 + 0.5) * cfg.cell_size,
                    (gy as f32 + 0.5) * cfg.cell_size,
                );
                let ok = c.x < arena.size
                    && c.y < arena.size
                    && arena.obstacles.iter().all(|o| !o.contains(c));
                free[gy * side + gx] = ok;
                n_free += ok as u32;
            }
        }
        let mut s = Self {
            cfg: cfg.clone(),
            side,
            free,
            covered: vec![false; side * side],
            n_free: n_free.max(1),
            n_covered: 0,
        };
        s.cover(robot_pos);
        s
    }

    /// Marks cells within r_c of any robot; returns how many were new.
    fn cover(&mut self, robot_pos: &[Vec2]) -> u32 {
        let cs = self.cfg.cell_size;
        let rc = self.cfg.coverage_radius;
        let mut new = 0;
        for &p in robot_pos {
            let x0 = ((p.x - rc) / cs).floor().max(0.0) as usize;
            let x1 = (((p.x + rc) / cs).floor() as usize).min(self.side - 1);
            let y0 = ((p.y - rc) / cs).floor().max(0.0) as usize;
            let y1 = (((p.y + rc) / cs).floor() as usize).min(self.side - 1);
            for gy in y0..=y1 {
                for gx in x0..=x1 {
                    let i = gy * self.side + gx;
                    if !self.free[i] || self.covered[i] {
                        continue;
                    }
                    let c = Vec2::new((gx as f32 + 0.5) * cs, (gy as f32 + 0.5) * cs);
                    if (c - p).length_squared() <= rc * rc {
                        self.covered[i] = true;
                        new += 1;
                    }
                }
            }
        }
        self.n_covered += new;
        new
    }

    pub(crate) fn step(&mut self, ctx: &Ctx<'_>) -> TaskStep {
        let new = self.cover(ctx.robot_pos);
        let mut reward = new as f32 * self.cfg.reward_per_cell;
        let terminated = self.fraction() >= self.cfg.completion_fraction;
        if terminated {
            reward += self.cfg.completion_bonus;
        }
        TaskStep { reward, terminated }
    }

    /// Covered share of the free cells, in [0, 1].
    pub fn fraction(&self) -> f32 {
        self.n_covered as f32 / self.n_free as f32
    }

    /// Metric: coverage rate in percent.
    pub(crate) fn metric(&self) -> f32 {
        100.0 * self.fraction()
    }

    pub(crate) fn success(&self) -> bool {
        self.fraction() >= self.cfg.success_fraction
    }

    /// 1 where a free cell is still uncovered, 0 where covered, blocked or outside.
    #[inline]
    pub fn uncovered_at(&self, p: Vec2) -> f32 {
        f32::from(u8::from(
            self.uncovered_index(self.axis_cell(p.x), self.axis_cell(p.y)),
        ))
    }

    /// Centres of the free cells still uncovered (for scripted teams and plots).
    pub fn uncovered_cells(&self) -> impl Iterator<Item = Vec2> + '_ {
        let cs = self.cfg.cell_size;
        (0..self.side * self.side)
            .filter(|&i| self.free[i] && !self.covered[i])
            .map(move |i| {
                Vec2::new(
                    ((i % self.side) as f32 + 0.5) * cs,
                    ((i / self.side) as f32 + 0.5) * cs,
                )
            })
    }

    /// The coverage radius r_c.
    pub fn coverage_radius(&self) -> f32 {
        self.cfg.coverage_radius
    }

    /// Uncovered cells into `out`, a cleared channel. A grid finer than the
    /// coverage cells (the student's, 3 units) samples the cell under each
    /// centre; a coarser one (the arena-scale global map, 6.25 units) takes
    /// the uncovered share of its area, since sampling at its centres would
    /// never show two of every eight coverage columns and rows (36 % of the
    /// cells).
    pub(crate) fn render(&self, map: &GridMap, clip: Option<(Vec2, f32)>, out: &mut [f32]) {
        // A cell is skipped only when it is outside the clip disc (so a NaN
        // distance writes, on both maps).
        if !self.is_fine(map) {
            for (k, slot) in out.iter_mut().enumerate() {
                let p = map.center(k / GRID, k % GRID);
                if !clip.is_some_and(|(c, r)| (p - c).length_squared() > r * r) {
                    *slot = self.uncovered_share(p, map.cell());
                }
            }
            return;
        }
        self.render_fine(map, clip, out);
    }

    /// Whether `map` is fine enough for [`Self::render_fine`]: its cells
    /// are no larger than the coverage cells.
    pub(crate) fn is_fine(&self, map: &GridMap) -> bool {
        map.cell() <= self.cfg.cell_size
    }

    /// [`Self::render`] on a fine map (see [`Self::is_fine`]), into a
    /// cleared canvas: the uncovered cells raised to 1.
    pub(crate) fn render_fine<C: Canvas + ?Sized>(
        &self,
        map: &GridMap,
        clip: Option<(Vec2, f32)>,
        out: &mut C,
    ) {
        // Centres, clip distances and coverage indices are
        // separable (x by column, y by row), computed once per column and
        // row with the arithmetic of `map.center`, `length_squared` and
        // `uncovered_at`, so the channel is the per-cell one bit for bit.
        // Without a clip the disc is infinite, and no cell is outside it.
        let xs = map.xs();
        let (cx, cy, r2) = clip.map_or((0.0, 0.0, f32::INFINITY), |(c, r)| (c.x, c.y, r * r));
        let dx2: [f32; GRID] = std::array::from_fn(|c| (xs[c] - cx) * (xs[c] - cx));
        let gx: [Option<usize>; GRID] = std::array::from_fn(|c| self.axis_cell(xs[c]));
        for row in 0..GRID {
            let y = map.row_y(row);
            let dy2 = (y - cy) * (y - cy);
            let gy = self.axis_cell(y);
            for col in 0..GRID {
                let outside = dx2[col] + dy2 > r2;
                if !outside && self.uncovered_index(gx[col], gy) {
                    out.raise(row * GRID + col, Level::One);
                }
            }
        }
    }

    /// The coverage column (or row) of coordinate `v`, `None` outside.
    #[inline]
    fn axis_cell(&self, v: f32) -> Option<usize> {
        if v < 0.0 {
            return None;
        }
        let g = (v / self.cfg.cell_size) as usize;
        (g < self.side).then_some(g)
    }

    /// 1 where coverage cell (gx, gy) is free and uncovered, else 0.
    #[inline]
    fn uncovered_index(&self, gx: Option<usize>, gy: Option<usize>) -> bool {
        let (Some(gx), Some(gy)) = (gx, gy) else {
            return false;
        };
        let i = gy * self.side + gx;
        self.free[i] && !self.covered[i]
    }

    /// Share of the square of side `side` centred on `p` that is free and
    /// still uncovered.
    fn uncovered_share(&self, p: Vec2, side: f32) -> f32 {
        let cs = self.cfg.cell_size;
        let (lo, hi) = (p - Vec2::splat(side * 0.5), p + Vec2::splat(side * 0.5));
        let range = |a: f32, b: f32| {
            let first = (a.max(0.0) / cs) as usize;
            let last = ((b / cs).ceil().max(0.0) as usize).min(self.side);
            first..last
        };
        let mut sum = 0.0;
        for gy in range(lo.y, hi.y) {
            let oy = (hi.y.min((gy + 1) as f32 * cs) - lo.y.max(gy as f32 * cs)).max(0.0);
            for gx in range(lo.x, hi.x) {
                let i = gy * self.side + gx;
                if self.free[i] && !self.covered[i] {
                    let ox = (hi.x.min((gx + 1) as f32 * cs) - lo.x.max(gx as f32 * cs)).max(0.0);
                    sum += ox * oy;
                }
            }
        }
        sum / (side * side)
    }

    pub(crate) const STATE_COARSE: usize = 8;

    pub(crate) fn state_dim() -> usize {
        1 + Self::STATE_COARSE * Self::STATE_COARSE
    }

    /// Coverage fraction, then an 8x8 map of the uncovered share of each block.
    pub(crate) fn write_state(&self, common: &CommonConfig, out: &mut [f32]) {
        out[0] = self.fraction();
        let k = Self::STATE_COARSE;
        let mut free = vec![0u32; k * k];
        let mut unc = vec![0u32; k * k];
        let scale = k as f32 / common.arena_size;
        for gy in 0..self.side {
            for gx in 0..self.side {
                let i = gy * self.side + gx;
                if !self.free[i] {
                    continue;
                }
                let bx = (((gx as f32 + 0.5) * self.cfg.cell_size * scale) as usize).min(k - 1);
                let by = (((gy as f32 + 0.5) * self.cfg.cell_size * scale) as usize).min(k - 1);
                free[by * k + bx] += 1;
                unc[by * k + bx] += !self.covered[i] as u32;
            }
        }
        for b in 0..k * k {
            out[1 + b] = if free[b] > 0 {
                unc[b] as f32 / free[b] as f32
            } else {
                0.0
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::config::{EnvConfig, TaskKind};
    use crate::env::Env;
    use crate::obs::GridMap;
    use crate::tasks::TaskState;
    use std::sync::Arc;

    #[test]
    fn the_global_map_shows_every_uncovered_cell() {
        let env = Env::new(Arc::new(EnvConfig::new(TaskKind::Coverage)), 5);
        let TaskState::Coverage(c) = env.task() else {
            panic!("not coverage");
        };
        let map = GridMap::global(env.config().common.arena_size);
        let mut out = vec![0.0f32; crate::obs::CELLS];
        c.render(&map, None, &mut out);
        // The map's total equals the uncovered free area in global cells.
        let cs = c.cfg.cell_size;
        let uncovered = c.uncovered_cells().count() as f32 * cs * cs;
        let total: f32 = out.iter().sum::<f32>() * map.cell() * map.cell();
        assert!(
            (total - uncovered).abs() < 1e-2 * uncovered,
            "{total} vs {uncovered}"
        );
        assert!(out.iter().all(|v| (0.0..=1.0).contains(v)));
        // Every uncovered cell lies under a non-zero map cell.
        for q in c.uncovered_cells() {
            let col = (q.x / map.cell()) as usize;
            let row = ((env.config().common.arena_size - q.y) / map.cell()) as usize;
            assert!(
                out[row * crate::obs::GRID + col] > 0.0,
                "cell at {q:?} not shown"
            );
        }
    }

    /// The fine (student) map, rendered with separable columns and rows,
    /// equals `uncovered_at` at every cell centre inside the clip disc, bit
    /// for bit, for windows inside and beyond the walls.
    #[test]
    fn the_fine_map_equals_the_per_cell_lookup() {
        use crate::rng::SimRng;
        use crate::Vec2;
        let env = Env::new(Arc::new(EnvConfig::new(TaskKind::Coverage)), 9);
        let TaskState::Coverage(c) = env.task() else {
            panic!("not coverage");
        };
        let mut rng = SimRng::new(3);
        for _ in 0..300 {
            let p = Vec2::new(rng.range_f32(-30.0, 230.0), rng.range_f32(-30.0, 230.0));
            let half = rng.range_f32(10.0, 70.0);
            let map = GridMap::local(p, half);
            let clip = (rng.range_f32(0.0, 1.0) < 0.8).then(|| (p, rng.range_f32(0.0, 1.6 * half)));
            let mut got = vec![0.0f32; crate::obs::CELLS];
            c.render(&map, clip, &mut got);
            for (k, g) in got.iter().enumerate() {
                let q = map.center(k / crate::obs::GRID, k % crate::obs::GRID);
                let inside = clip.is_none_or(|(cc, r)| (q - cc).length_squared() <= r * r);
                let want = if inside { c.uncovered_at(q) } else { 0.0 };
                assert_eq!(g.to_bits(), want.to_bits(), "p {p:?} half {half} cell {k}");
            }
        }
    }
}
