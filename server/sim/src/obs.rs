//! Observation views: the 32x32 bird's-eye grids of Table I and the global
//! state vector of the centralised critic.
//!
//! Conventions (documented in `docs/observations.md`): grids are row-major,
//! row 0 is the top (largest y), column 0 the left (smallest x). Egocentric
//! grids are centred on the robot and aligned with the arena axes (robots are
//! holonomic and have no heading); they span `[-r_l, r_l]` on both axes.

use serde::{Deserialize, Serialize};

use crate::arena::Arena;
use crate::arena::Rect;
use crate::bits::{Canvas, Level};
use crate::Vec2;

/// Side of every observation grid (paper: 32).
pub const GRID: usize = 32;
/// Cells per grid channel.
pub const CELLS: usize = GRID * GRID;

/// One observation view a batch can render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum View {
    /// Oracle local stream, 2 channels: LiDAR occupancy, ego-velocity field.
    OracleLocal,
    /// Oracle global stream, 3 channels at arena scale: ego heatmap,
    /// teammates, task state.
    OracleGlobal,
    /// Student view, 4 channels: LiDAR, ego-velocity, teammates within the
    /// sensing radius, task state within the sensing radius (egocentric).
    Student,
    /// The privileged global state vector for a centralised critic (per env).
    State,
}

impl View {
    /// Every view, in wire order.
    pub const ALL: [View; 4] = [
        View::OracleLocal,
        View::OracleGlobal,
        View::Student,
        View::State,
    ];

    /// Grid channels per robot (0 for the state vector).
    pub fn channels(self) -> usize {
        match self {
            View::OracleLocal => 2,
            View::OracleGlobal => 3,
            View::Student => 4,
            View::State => 0,
        }
    }

    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            View::OracleLocal => "oracle_local",
            View::OracleGlobal => "oracle_global",
            View::Student => "student",
            View::State => "state",
        }
    }

    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

impl std::str::FromStr for View {
    type Err = crate::SimError;
    fn from_str(s: &str) -> Result<Self, crate::SimError> {
        View::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| crate::SimError::UnknownName {
                what: "view",
                name: s.to_string(),
                expected: "oracle_local, oracle_global, student or state",
            })
    }
}

/// The set of views a batch renders; the others cost nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct ViewSet(u8);

impl ViewSet {
    /// No view at all (rewards and flags only).
    pub const NONE: ViewSet = ViewSet(0);

    /// A set from a list of views.
    pub fn of(views: &[View]) -> Self {
        ViewSet(views.iter().fold(0, |acc, v| acc | v.bit()))
    }

    /// Every view.
    pub fn all() -> Self {
        Self::of(&View::ALL)
    }

    /// What the student policies need: the student grids.
    pub fn student() -> Self {
        Self::of(&[View::Student])
    }

    /// What the oracle and its critic need.
    pub fn oracle() -> Self {
        Self::of(&[View::OracleLocal, View::OracleGlobal, View::State])
    }

    /// Whether `v` is in the set.
    pub fn contains(self, v: View) -> bool {
        self.0 & v.bit() != 0
    }

    /// The views in the set, in wire order.
    pub fn iter(self) -> impl Iterator<Item = View> {
        View::ALL.into_iter().filter(move |v| self.contains(*v))
    }

    /// The union of two sets.
    pub fn union(self, other: ViewSet) -> ViewSet {
        ViewSet(self.0 | other.0)
    }

    /// The set without `v`.
    pub fn without(self, v: View) -> ViewSet {
        ViewSet(self.0 & !v.bit())
    }
}

/// Maps grid cells to arena coordinates and stamps shapes into a channel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GridMap {
    /// World coordinates of the top-left corner of cell (0, 0).
    top_left: Vec2,
    cell: f32,
}

impl GridMap {
    /// The arena-scale grid of the oracle's global stream.
    pub(crate) fn global(arena_size: f32) -> Self {
        Self {
            top_left: Vec2::new(0.0, arena_size),
            cell: arena_size / GRID as f32,
        }
    }

    /// The egocentric grid centred on `p`, spanning `[-half, half]`.
    pub(crate) fn local(p: Vec2, half: f32) -> Self {
        Self {
            top_left: Vec2::new(p.x - half, p.y + half),
            cell: 2.0 * half / GRID as f32,
        }
    }

    /// Side of one cell in arena units.
    pub(crate) fn cell(&self) -> f32 {
        self.cell
    }

    /// Centre of cell (row, col).
    #[inline]
    pub(crate) fn center(&self, row: usize, col: usize) -> Vec2 {
        Vec2::new(self.col_x(col), self.row_y(row))
    }

    /// The x of every column's cell centres (the x of [`Self::center`]).
    #[inline]
    pub(crate) fn col_x(&self, col: usize) -> f32 {
        self.top_left.x + (col as f32 + 0.5) * self.cell
    }

    /// The y of every row's cell centres (the y of [`Self::center`]).
    #[inline]
    pub(crate) fn row_y(&self, row: usize) -> f32 {
        self.top_left.y - (row as f32 + 0.5) * self.cell
    }

    /// [`Self::col_x`] of every column.
    pub(crate) fn xs(&self) -> [f32; GRID] {
        std::array::from_fn(|col| self.col_x(col))
    }

    /// Range of rows and columns whose cells may intersect the box `[lo, hi]`.
    #[inline]
    fn span(&self, lo: Vec2, hi: Vec2) -> Option<(usize, usize, usize, usize)> {
        let c0 = ((lo.x - self.top_left.x) / self.cell).floor();
        let c1 = ((hi.x - self.top_left.x) / self.cell).floor();
        let r0 = ((self.top_left.y - hi.y) / self.cell).floor();
        let r1 = ((self.top_left.y - lo.y) / self.cell).floor();
        let g = GRID as f32;
        if c1 < 0.0 || r1 < 0.0 || c0 >= g || r0 >= g {
            return None;
        }
        Some((
            r0.max(0.0) as usize,
            (r1.min(g - 1.0)) as usize,
            c0.max(0.0) as usize,
            (c1.min(g - 1.0)) as usize,
        ))
    }

    /// Raises to 1 the cells whose centre lies within `range` of `p` where
    /// the arena is occupied (the LiDAR channel's static part), on a
    /// cleared canvas.
    ///
    /// Only the cells that meet the range disc's bounding box, grown by one
    /// cell so that rounding cannot leave one out, are tested; every other
    /// cell is farther than `range`. Centres, distances and
    /// bitmap indices are separable (x by column, y by row), so each is
    /// computed once per column or row, with the arithmetic of
    /// [`Self::center`], `length_squared` and [`Arena::occupied`]. The result
    /// is the per-cell test's, bit for bit
    /// (`range_occupancy_equals_the_full_test`).
    pub(crate) fn range_occupancy<C: Canvas + ?Sized>(
        &self,
        out: &mut C,
        p: Vec2,
        range: f32,
        arena: &Arena,
    ) {
        let r2 = range * range;
        let reach = Vec2::splat(range + self.cell);
        let Some((r0, r1, c0, c1)) = self.span(p - reach, p + reach) else {
            return;
        };
        let xs = self.xs();
        let dx2: [f32; GRID] = std::array::from_fn(|c| (xs[c] - p.x) * (xs[c] - p.x));
        let xi: [Option<usize>; GRID] = std::array::from_fn(|c| arena.axis_index(xs[c]));
        for row in r0..=r1 {
            let y = self.row_y(row);
            let dy2 = (y - p.y) * (y - p.y);
            let yi = arena.axis_index(y);
            for col in c0..=c1 {
                if dx2[col] + dy2 <= r2 && arena.occupied_index(xi[col], yi) {
                    out.raise(row * GRID + col, Level::One);
                }
            }
        }
    }

    /// Raises cells whose centre lies within `radius` of `c` (at least the
    /// cell holding `c`, so small bodies never vanish) to `level`.
    /// When `clip` is given, only cells within that disc are touched.
    pub(crate) fn stamp_disc<C: Canvas + ?Sized>(
        &self,
        out: &mut C,
        c: Vec2,
        radius: f32,
        level: Level,
        clip: Option<(Vec2, f32)>,
    ) {
        let r = radius.max(0.71 * self.cell);
        let Some((r0, r1, c0, c1)) = self.span(c - Vec2::splat(r), c + Vec2::splat(r)) else {
            return;
        };
        for row in r0..=r1 {
            for col in c0..=c1 {
                let p = self.center(row, col);
                if (p - c).length_squared() > r * r {
                    continue;
                }
                if let Some((cc, cr)) = clip {
                    if (p - cc).length_squared() > cr * cr {
                        continue;
                    }
                }
                out.raise(row * GRID + col, level);
            }
        }
    }

    /// Adds an isotropic Gaussian bump (peak 1, std `sigma`, cut at 3 sigma),
    /// combining with what is there by `max`.
    pub(crate) fn stamp_gaussian(&self, out: &mut [f32], c: Vec2, sigma: f32) {
        let r = 3.0 * sigma;
        let Some((r0, r1, c0, c1)) = self.span(c - Vec2::splat(r), c + Vec2::splat(r)) else {
            return;
        };
        let inv = 1.0 / (2.0 * sigma * sigma);
        for row in r0..=r1 {
            for col in c0..=c1 {
                let d2 = (self.center(row, col) - c).length_squared();
                if d2 <= r * r {
                    let slot = &mut out[row * GRID + col];
                    *slot = slot.max((-d2 * inv).exp());
                }
            }
        }
    }

    /// Raises cells whose centre is inside `rect` (at least the cell holding
    /// its centre) to `level`, optionally clipped to a disc.
    pub(crate) fn stamp_rect<C: Canvas + ?Sized>(
        &self,
        out: &mut C,
        rect: &Rect,
        level: Level,
        clip: Option<(Vec2, f32)>,
    ) {
        let grow = Vec2::splat(0.5 * self.cell);
        let half = rect.half.max(grow);
        let Some((r0, r1, c0, c1)) = self.span(rect.center - half, rect.center + half) else {
            return;
        };
        let grown = Rect {
            center: rect.center,
            half,
        };
        for row in r0..=r1 {
            for col in c0..=c1 {
                let p = self.center(row, col);
                if !grown.contains(p) {
                    continue;
                }
                if let Some((cc, cr)) = clip {
                    if (p - cc).length_squared() > cr * cr {
                        continue;
                    }
                }
                out.raise(row * GRID + col, level);
            }
        }
    }
}

/// The normalised cell-centre offsets of the ego-velocity field: `u` of
/// each column (x right), exact in `f32` and computed at compile time.
pub const FIELD_U: [f32; GRID] = offsets(false);
/// The normalised cell-centre offsets of each row, `w` (y up).
pub const FIELD_W: [f32; GRID] = offsets(true);

const fn offsets(rows: bool) -> [f32; GRID] {
    let half = GRID as f32 / 2.0;
    let mut out = [0.0f32; GRID];
    let mut i = 0;
    while i < GRID {
        out[i] = if rows {
            (half - i as f32 - 0.5) / half
        } else {
            (i as f32 + 0.5 - half) / half
        };
        i += 1;
    }
    out
}

/// Writes the linear field `a·u + b·w` over the grid into `out` (one
/// plane, row-major): the ego-velocity channel with `(a, b) = v / v_max`.
/// The one definition of its arithmetic, which a client rebuilding a
/// packed view must repeat bit for bit (docs/protocol.md).
pub fn linear_field(a: f32, b: f32, out: &mut [f32]) {
    for (cells, &w) in out.chunks_exact_mut(GRID).zip(&FIELD_W) {
        let bw = b * w;
        for (cell, &u) in cells.iter_mut().zip(&FIELD_U) {
            *cell = a * u + bw;
        }
    }
}

/// Writes the ego-velocity field: `f(u, w) = (vx u + vy w) / v_max` with
/// `u, w` the cell centre's normalised offsets in (-1, 1) (x right, y up).
/// The velocity is read back exactly by least squares, see [`read_velocity`].
pub(crate) fn velocity_field(out: &mut [f32], v: Vec2, max_speed: f32) {
    let a = v / max_speed;
    linear_field(a.x, a.y, out);
}

/// Reads `[vx, vy]` back from an ego-velocity channel (least squares on the
/// linear field; exact up to float rounding).
pub fn read_velocity(channel: &[f32], max_speed: f32) -> [f32; 2] {
    let half = GRID as f32 / 2.0;
    let (mut su, mut sw, mut uu) = (0.0f64, 0.0f64, 0.0f64);
    for row in 0..GRID {
        let w = ((half - row as f32 - 0.5) / half) as f64;
        for col in 0..GRID {
            let u = ((col as f32 + 0.5 - half) / half) as f64;
            let f = channel[row * GRID + col] as f64;
            su += f * u;
            sw += f * w;
            uu += u * u;
        }
    }
    // The u and w bases are orthogonal with equal norms over the grid.
    [
        (su / uu * max_speed as f64) as f32,
        (sw / uu * max_speed as f64) as f32,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SimRng;

    /// The bounded, separable loop of `range_occupancy` against the test
    /// on every cell, on random arenas, for grids of several widths and
    /// positions inside, at and beyond the walls.
    #[test]
    fn range_occupancy_equals_the_full_test() {
        let cfg = crate::config::CommonConfig {
            obstacles_min: 8,
            obstacles_max: 12,
            ..Default::default()
        };
        let mut rng = SimRng::new(7);
        // How many cases had occupied cells in range, so that the equality
        // below is not only ever checked on empty grids.
        let mut with_hits = 0;
        for k in 0..400 {
            // A new arena every 40 positions.
            let arena = Arena::generate(&cfg, &mut SimRng::new(k / 40), &[]);
            let p = Vec2::new(rng.range_f32(-20.0, 220.0), rng.range_f32(-20.0, 220.0));
            let half = rng.range_f32(20.0, 130.0);
            let range = rng.range_f32(0.0, 1.5 * half);
            let map = GridMap::local(p, half);
            let mut got = vec![0.0f32; CELLS];
            map.range_occupancy(got.as_mut_slice(), p, range, &arena);
            let want: Vec<f32> = (0..CELLS)
                .map(|k| {
                    let q = map.center(k / GRID, k % GRID);
                    ((q - p).length_squared() <= range * range && arena.occupied(q)) as u8 as f32
                })
                .collect();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "p {p:?} half {half} range {range}"
            );
            with_hits += usize::from(want.contains(&1.0));
        }
        assert!(
            with_hits >= 100,
            "only {with_hits} of 400 cases had an occupied cell in range"
        );
    }
}
