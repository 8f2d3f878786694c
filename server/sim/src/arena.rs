//! The static part of an episode: walls, random rectangular obstacles and the
//! occupancy bitmap that the LiDAR channel samples.
//!
//! Sampling a per-episode bitmap instead of ray-casting keeps the LiDAR
//! channel at a few microseconds per robot (see `docs/benchmarks.md`).

use crate::config::{CommonConfig, MAX_OBSTACLES};
use crate::rng::SimRng;
use crate::Vec2;

/// An axis-aligned rectangle (obstacles and the box).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    /// Centre in arena coordinates.
    pub center: Vec2,
    /// Half extents along x and y.
    pub half: Vec2,
}

impl Rect {
    /// Euclidean distance from `p` to the rectangle (0 inside).
    #[inline]
    pub fn distance(&self, p: Vec2) -> f32 {
        let d = (p - self.center).abs() - self.half;
        d.max(Vec2::ZERO).length()
    }

    /// The point of the rectangle closest to `p`.
    #[inline]
    pub fn closest_point(&self, p: Vec2) -> Vec2 {
        p.clamp(self.center - self.half, self.center + self.half)
    }

    /// Whether `p` lies inside (borders included).
    #[inline]
    pub fn contains(&self, p: Vec2) -> bool {
        let d = (p - self.center).abs();
        d.x <= self.half.x && d.y <= self.half.y
    }
}

/// Something already placed that a new entity must keep clear of.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Footprint {
    Disc(Vec2, f32),
    Rect(Rect),
    /// A capsule: segment from a to b with a radius (the box's path to the goal).
    Capsule(Vec2, Vec2, f32),
}

impl Footprint {
    /// Distance from the footprint to a rectangle, conservatively (via the
    /// rectangle's closest point for discs; corners and centre for capsules).
    pub(crate) fn distance_to_rect(&self, r: &Rect) -> f32 {
        match *self {
            Footprint::Disc(c, rad) => r.distance(c) - rad,
            Footprint::Rect(o) => {
                let d = (o.center - r.center).abs() - o.half - r.half;
                d.max(Vec2::ZERO).length()
            }
            Footprint::Capsule(a, b, rad) => {
                // Sample the segment densely enough for the sizes involved.
                let n = ((b - a).length() / 2.0).ceil().max(1.0) as usize;
                (0..=n)
                    .map(|k| r.distance(a.lerp(b, k as f32 / n as f32)))
                    .fold(f32::INFINITY, f32::min)
                    - rad
            }
        }
    }

    /// Distance from the footprint to a disc.
    pub(crate) fn distance_to_disc(&self, c: Vec2, rad: f32) -> f32 {
        match *self {
            Footprint::Disc(c2, r2) => (c - c2).length() - r2 - rad,
            Footprint::Rect(o) => o.distance(c) - rad,
            Footprint::Capsule(a, b, r2) => segment_distance(c, a, b) - r2 - rad,
        }
    }
}

/// Distance from `p` to the segment `ab`.
pub(crate) fn segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f32 {
    let ab = b - a;
    let len2 = ab.length_squared();
    let t = if len2 > 0.0 {
        ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p - (a + ab * t)).length()
}

/// Walls, obstacles and their rasterised occupancy.
#[derive(Debug, Clone)]
pub struct Arena {
    /// Side of the square arena.
    pub size: f32,
    /// Rectangular obstacles of this episode.
    pub obstacles: Vec<Rect>,
    /// One bit per unit cell, row-major from (0, 0); 1 = obstacle. Bits,
    /// not bytes: the LiDAR channel samples it at scattered cells, and a
    /// batch's bitmaps (5 KB per env) then stay in the cache.
    occupancy: Vec<u64>,
    width: usize,
}

impl Arena {
    /// Places between `obstacles_min` and `obstacles_max` rectangles at random,
    /// clear of `keep_clear` and of each other by `spawn_clearance`, and at least
    /// that far from the walls. Placement gives up on an obstacle after 200 tries,
    /// so an episode can have fewer obstacles than drawn (never overlapping ones).
    pub(crate) fn generate(cfg: &CommonConfig, rng: &mut SimRng, keep_clear: &[Footprint]) -> Self {
        let size = cfg.arena_size;
        let want = rng
            .range_usize(cfg.obstacles_min, cfg.obstacles_max)
            .min(MAX_OBSTACLES);
        let gap = cfg.spawn_clearance.max(2.0 * cfg.robot_radius + 1.0);
        let mut obstacles: Vec<Rect> = Vec::with_capacity(want);
        for _ in 0..want {
            for _try in 0..200 {
                let half = Vec2::new(
                    rng.range_f32(cfg.obstacle_half_min, cfg.obstacle_half_max),
                    rng.range_f32(cfg.obstacle_half_min, cfg.obstacle_half_max),
                );
                let lo = half + Vec2::splat(gap);
                let hi = Vec2::splat(size) - half - Vec2::splat(gap);
                if lo.x >= hi.x || lo.y >= hi.y {
                    continue;
                }
                let center = Vec2::new(rng.range_f32(lo.x, hi.x), rng.range_f32(lo.y, hi.y));
                let r = Rect { center, half };
                let clear_of_entities = keep_clear.iter().all(|f| f.distance_to_rect(&r) >= gap);
                let clear_of_obstacles = obstacles
                    .iter()
                    .all(|o| Footprint::Rect(*o).distance_to_rect(&r) >= gap);
                if clear_of_entities && clear_of_obstacles {
                    obstacles.push(r);
                    break;
                }
            }
        }
        let width = size.ceil() as usize;
        let mut occupancy = vec![0u64; (width * width).div_ceil(64)];
        for o in &obstacles {
            let x0 = (o.center.x - o.half.x).floor().max(0.0) as usize;
            let x1 = ((o.center.x + o.half.x).ceil() as usize).min(width);
            let y0 = (o.center.y - o.half.y).floor().max(0.0) as usize;
            let y1 = ((o.center.y + o.half.y).ceil() as usize).min(width);
            for y in y0..y1 {
                for x in x0..x1 {
                    if o.contains(Vec2::new(x as f32 + 0.5, y as f32 + 0.5)) {
                        let k = y * width + x;
                        occupancy[k / 64] |= 1 << (k % 64);
                    }
                }
            }
        }
        Self {
            size,
            obstacles,
            occupancy,
            width,
        }
    }

    /// Whether a point is inside an obstacle or outside the walls.
    #[inline]
    pub fn occupied(&self, p: Vec2) -> bool {
        self.occupied_index(self.axis_index(p.x), self.axis_index(p.y))
    }

    /// The bitmap column (or row) of coordinate `v`, `None` outside the
    /// walls (NaN included). Separable, so that a grid computes it once per
    /// column and once per row.
    #[inline]
    pub(crate) fn axis_index(&self, v: f32) -> Option<usize> {
        (v >= 0.0 && v < self.size).then(|| (v as usize).min(self.width - 1))
    }

    /// Whether the bitmap cell (x, y) is an obstacle; outside the walls
    /// (either index `None`) is occupied.
    #[inline]
    pub(crate) fn occupied_index(&self, x: Option<usize>, y: Option<usize>) -> bool {
        let (Some(x), Some(y)) = (x, y) else {
            return true;
        };
        let k = y * self.width + x;
        self.occupancy
            .get(k / 64)
            .is_some_and(|w| (w >> (k % 64)) & 1 != 0)
    }

    /// The distance from `c` to the nearest wall or obstacle (negative
    /// outside the walls).
    pub(crate) fn free_distance(&self, c: Vec2) -> f32 {
        let walls = c.x.min(c.y).min(self.size - c.x).min(self.size - c.y);
        self.obstacles
            .iter()
            .map(|o| o.distance(c))
            .fold(walls, f32::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rect_distance_reference_values() {
        let r = Rect {
            center: Vec2::new(10.0, 10.0),
            half: Vec2::new(2.0, 1.0),
        };
        assert_eq!(r.distance(Vec2::new(10.0, 10.0)), 0.0);
        assert!((r.distance(Vec2::new(15.0, 10.0)) - 3.0).abs() < 1e-6);
        // Corner (12, 11) to (15, 15): 3-4-5 triangle.
        assert!((r.distance(Vec2::new(15.0, 15.0)) - 5.0).abs() < 1e-6);
    }

    /// The occupancy bits say, for every unit cell, whether an obstacle
    /// holds the cell's centre; points outside the walls are occupied.
    #[test]
    fn the_occupancy_bits_match_the_obstacles() {
        let cfg = CommonConfig::default();
        for seed in 0..20 {
            let a = Arena::generate(&cfg, &mut SimRng::new(seed), &[]);
            let w = cfg.arena_size.ceil() as usize;
            for y in 0..w {
                for x in 0..w {
                    let c = Vec2::new(x as f32 + 0.5, y as f32 + 0.5);
                    let want = a.obstacles.iter().any(|o| o.contains(c));
                    assert_eq!(a.occupied(c), want, "seed {seed} cell ({x}, {y})");
                }
            }
            for p in [
                Vec2::new(-0.1, 5.0),
                Vec2::new(5.0, 200.0),
                Vec2::new(f32::NAN, 1.0),
            ] {
                assert!(a.occupied(p), "{p:?}");
            }
        }
    }

    #[test]
    fn obstacles_keep_clear_and_rasterise() {
        let cfg = CommonConfig::default();
        for seed in 0..50 {
            let mut rng = SimRng::new(seed);
            let keep = [Footprint::Disc(Vec2::new(100.0, 100.0), 10.0)];
            let a = Arena::generate(&cfg, &mut rng, &keep);
            assert!(a.obstacles.len() <= cfg.obstacles_max);
            for (i, o) in a.obstacles.iter().enumerate() {
                assert!(keep[0].distance_to_rect(o) >= cfg.spawn_clearance - 1e-3);
                assert!(a.occupied(o.center));
                for o2 in &a.obstacles[i + 1..] {
                    assert!(Footprint::Rect(*o).distance_to_rect(o2) >= cfg.spawn_clearance - 1e-3);
                }
            }
            assert!(!a.occupied(Vec2::new(100.0, 100.0)));
            assert!(a.occupied(Vec2::new(-1.0, 50.0)));
            assert!(a.occupied(Vec2::new(50.0, 200.0)));
        }
    }
}
