//! The student view rendered straight into bits: the exact compact form of
//! its four channels, with no `f32` grid in between.
//!
//! Every student channel but the ego-velocity field holds only the values
//! 0, 0.5 and 1 (LiDAR occupancy, teammates and the coverage and evader
//! maps 0 / 1; the box map 0 / 0.5 / 1), and the velocity field is the
//! linear field of two numbers ([`crate::obs::linear_field`]). So one robot's
//! view is three [`BitPlane`]s and the two numbers, 776 bytes instead of
//! 16 KiB, and [`StudentBits::decode`] gives back the `f32` view bit for bit
//! (the renderer draws both forms with the same code, generic over
//! [`Canvas`]). A batch holds its student view this way when asked
//! ([`crate::VecEnv::with_student_form`]); the server does so for sessions
//! with the `packed` observation encoding, whose planes it then writes from
//! these bits (docs/protocol.md, "Observation encodings").
//!
//! # Layout
//! - [`Level`], [`Canvas`]: what a stamp draws, and into what (`[f32]` or
//!   a [`BitPlane`]).
//! - [`BitPlane`]: one channel as two masks of 1024 cells (`one`, `half`).
//! - [`StudentBits`]: one robot's student view; [`decode_student`] for a
//!   whole batch's.
//! - [`StudentForm`]: how a batch holds its student view.

use serde::{Deserialize, Serialize};

use crate::obs::{linear_field, CELLS};

/// Words of one channel's mask (64 cells each).
pub const WORDS: usize = CELLS / 64;

/// A value a stamp draws: the student channels hold only these (and 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// 0.5: the box task's goal zone.
    Half,
    /// 1.0: everything else.
    One,
}

impl Level {
    /// The value as an `f32`.
    pub fn value(self) -> f32 {
        match self {
            Level::Half => 0.5,
            Level::One => 1.0,
        }
    }
}

/// A channel a stamp draws into. Cell `k` is row-major (row 0 at the top).
pub trait Canvas {
    /// Raises cell `k` to `level`: the cell becomes `max(cell, level)`.
    fn raise(&mut self, k: usize, level: Level);
}

impl Canvas for [f32] {
    #[inline]
    fn raise(&mut self, k: usize, level: Level) {
        if let Some(c) = self.get_mut(k) {
            *c = c.max(level.value());
        }
    }
}

/// One channel of values in {0, 0.5, 1} as two masks: bit `k` of `one`
/// is set where cell `k` is 1; bit `k` of `half` where it was raised to 0.5
/// (a cell with both is 1). Bit `k` is bit `k % 64` of word `k / 64`, so
/// the masks' little-endian bytes hold cell `k` at bit `k % 8` of byte
/// `k / 8`, the `packed` encoding's bit order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BitPlane {
    /// Cells at 1.
    pub one: [u64; WORDS],
    /// Cells raised to 0.5 (those also in `one` are 1).
    pub half: [u64; WORDS],
}

impl Canvas for BitPlane {
    #[inline]
    fn raise(&mut self, k: usize, level: Level) {
        let (w, b) = (k / 64, 1u64 << (k % 64));
        let mask = match level {
            Level::One => &mut self.one,
            Level::Half => &mut self.half,
        };
        if let Some(word) = mask.get_mut(w) {
            *word |= b;
        }
    }
}

impl BitPlane {
    /// Whether every cell is 0.
    pub fn is_zero(&self) -> bool {
        self.one.iter().chain(&self.half).all(|&w| w == 0)
    }

    /// Whether some cell is 0.5 (raised to a half and not to one).
    pub fn has_halves(&self) -> bool {
        self.half.iter().zip(&self.one).any(|(&h, &o)| h & !o != 0)
    }

    /// Writes the plane's `f32` cells (`+0.0`, 0.5 or 1.0) into `out`
    /// (1024 cells).
    pub fn decode(&self, out: &mut [f32]) {
        for (k, c) in out.iter_mut().enumerate().take(CELLS) {
            let (w, b) = (k / 64, 1u64 << (k % 64));
            *c = if self.one[w] & b != 0 {
                1.0
            } else if self.half[w] & b != 0 {
                0.5
            } else {
                0.0
            };
        }
    }
}

/// One robot's student view in bits: the four channels of
/// [`crate::View::Student`] in their order.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StudentBits {
    /// Channel 0: LiDAR occupancy.
    pub lidar: BitPlane,
    /// Channel 1: the ego-velocity field's parameters `v / v_max`, whose
    /// field is [`linear_field`]`(a, b)`.
    pub velocity: [f32; 2],
    /// Channel 2: teammates within the sensing radius.
    pub team: BitPlane,
    /// Channel 3: the task map within the sensing radius.
    pub task: BitPlane,
}

impl StudentBits {
    /// Writes the view's four `f32` channels into `out` (`4 * 1024`
    /// cells): the renderer's `f32` view, bit for bit.
    pub fn decode(&self, out: &mut [f32]) {
        let mut planes = out.chunks_exact_mut(CELLS);
        if let Some(p) = planes.next() {
            self.lidar.decode(p);
        }
        if let Some(p) = planes.next() {
            linear_field(self.velocity[0], self.velocity[1], p);
        }
        if let Some(p) = planes.next() {
            self.team.decode(p);
        }
        if let Some(p) = planes.next() {
            self.task.decode(p);
        }
    }
}

/// The `f32` student view `[M, N, 4, 32, 32]` of a batch's bits `[M * N]`.
pub fn decode_student(bits: &[StudentBits]) -> Vec<f32> {
    let mut out = vec![0.0f32; bits.len() * 4 * CELLS];
    for (b, o) in bits.iter().zip(out.chunks_exact_mut(4 * CELLS)) {
        b.decode(o);
    }
    out
}

/// How a batch holds its student view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StudentForm {
    /// `f32` grids, rendered at every step (the default).
    #[default]
    F32,
    /// [`StudentBits`], rendered at every step; the `f32` grids are decoded
    /// from them only when something reads them.
    Bits,
}
