//! The `packed` observation encoding: exact, compact grid planes.
//!
//! A grid view `[M, N, C, 32, 32]` is cut into its `M·N·C` planes of
//! 32 × 32 cells. Each plane is sent in the smallest of five forms that
//! gives back its `f32` bits exactly (the encoder checks every form against
//! the plane before choosing it, so decoding is bitwise by construction):
//!
//! | code | form | bytes | when |
//! |---|---|---|---|
//! | 0 | [`PlaneCode::Zero`] | 0 | every cell is `+0.0` |
//! | 1 | [`PlaneCode::Bits`] | 128 | every cell is `0.0` or `1.0` (cell k: bit k % 8 of byte k / 8) |
//! | 2 | [`PlaneCode::Ternary`] | 256 | every cell is `0.0`, `0.5` or `1.0` (cell k: bits 2 (k % 4) of byte k / 4, values 0 / 1 / 2) |
//! | 3 | [`PlaneCode::Linear`] | 8 | the plane is the ego-velocity field `a·u + b·w` of two `f32`s (a, b) |
//! | 4 | [`PlaneCode::Raw`] | 4096 | anything else, as little-endian `f32` |
//!
//! Cells are row-major (row 0 first). The linear field is computed in `f32`
//! exactly as the simulation renders it: `u = (col + 0.5 − 16) / 16`,
//! `w = (16 − row − 0.5) / 16` (both exact), value `a·u + b·w` with two
//! rounded products and one rounded sum (no fused multiply-add).
//!
//! On the wire a packed view `V` is two `u8` tensors: `V.codes`, shape
//! `[M, N, C]`, one code per plane, and `V.packed`, the planes' bytes back
//! to back in plane order (docs/protocol.md, "Observation encodings").
//!
//! # Layout
//! - [`PlaneCode`]: the five forms.
//! - [`pack`] / [`unpack`]: a whole view's planes (the encoder takes the
//!   renderer's velocity parameters as hints, see [`pack`]).
//! - [`pack_student_bits`]: the same planes from a student view the
//!   simulation rendered straight into bits.
//! - [`linear_plane`]: the field both sides compute.

use codimad_sim::obs::{FIELD_U as U, FIELD_W as W};
use codimad_sim::{BitPlane, StudentBits, VecEnv, CELLS, GRID};

use crate::error::{ApiError, ApiResult, ErrorCode};

/// How one plane is sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum PlaneCode {
    /// All cells `+0.0`: no bytes.
    Zero = 0,
    /// Cells in {0, 1}: one bit each.
    Bits = 1,
    /// Cells in {0, 0.5, 1}: two bits each.
    Ternary = 2,
    /// The linear field of two `f32`s.
    Linear = 3,
    /// `f32` cells.
    Raw = 4,
}

impl PlaneCode {
    /// The code of a byte on the wire.
    pub fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            0 => PlaneCode::Zero,
            1 => PlaneCode::Bits,
            2 => PlaneCode::Ternary,
            3 => PlaneCode::Linear,
            4 => PlaneCode::Raw,
            _ => return None,
        })
    }

    /// Bytes of one plane in this form.
    pub fn bytes(self) -> usize {
        match self {
            PlaneCode::Zero => 0,
            PlaneCode::Bits => CELLS / 8,
            PlaneCode::Ternary => CELLS / 4,
            PlaneCode::Linear => 8,
            PlaneCode::Raw => CELLS * 4,
        }
    }
}

const ONE: u32 = 0x3f80_0000;
const HALF: u32 = 0x3f00_0000;

/// Writes the linear field `a·u + b·w` into `out` (one plane), as the
/// simulation's ego-velocity channel computes it: the simulation's own
/// [`codimad_sim::obs::linear_field`].
pub fn linear_plane(a: f32, b: f32, out: &mut [f32]) {
    codimad_sim::obs::linear_field(a, b, out);
}

/// Whether `plane` is bit for bit the linear field of (a, b).
fn is_linear(plane: &[f32], a: f32, b: f32) -> bool {
    plane.chunks_exact(GRID).enumerate().all(|(row, cells)| {
        let bw = b * W[row];
        cells
            .iter()
            .zip(&U)
            .all(|(c, &uc)| c.to_bits() == (a * uc + bw).to_bits())
    })
}

/// The (a, b) whose field is `plane` bit for bit, if there is one near the
/// least-squares fit (the fit, then its neighbours up to 2 ulps).
fn linear_fit(plane: &[f32]) -> Option<(f32, f32)> {
    let (mut su, mut sw, mut uu) = (0.0f64, 0.0f64, 0.0f64);
    for (row, cells) in plane.chunks_exact(GRID).enumerate() {
        let wr = W[row] as f64;
        for (c, &uc) in cells.iter().zip(&U) {
            let f = *c as f64;
            if !f.is_finite() {
                return None;
            }
            su += f * uc as f64;
            sw += f * wr;
            uu += (uc as f64) * (uc as f64);
        }
    }
    // The u and w bases are orthogonal with equal norms.
    let (a0, b0) = ((su / uu) as f32, (sw / uu) as f32);
    // The fit and its neighbours; -0.0 too where the fit is a zero (its
    // ulp neighbours never reach it, and v = -0.0 renders other bits).
    let near = |x: f32| {
        let mut c: Vec<f32> = [0, 1, -1, 2, -2].map(|k| ulp_step(x, k)).to_vec();
        if x == 0.0 {
            c.push(-x);
        }
        c
    };
    let (ca, cb) = (near(a0), near(b0));
    ca.iter()
        .flat_map(|&a| cb.iter().map(move |&b| (a, b)))
        .find(|&(a, b)| is_linear(plane, a, b))
}

/// `x` moved by `k` representable values (towards +inf for k > 0).
fn ulp_step(x: f32, k: i32) -> f32 {
    let mut y = x;
    for _ in 0..k.unsigned_abs() {
        y = if k > 0 { next_up(y) } else { -next_up(-y) };
    }
    y
}

fn next_up(x: f32) -> f32 {
    if x.is_nan() || x == f32::INFINITY {
        return x;
    }
    if x == 0.0 {
        return f32::from_bits(1);
    }
    let b = x.to_bits();
    f32::from_bits(if x > 0.0 { b + 1 } else { b - 1 })
}

/// The ego-velocity parameters `v / max_speed` of every robot of `env`
/// now, `[M * N]`, computed as the renderer computes them: the hints of
/// [`pack`] for the observations rendered from this state.
pub fn velocity_hints(env: &VecEnv) -> Vec<[f32; 2]> {
    let s = env.config().env.common.max_speed;
    env.envs()
        .iter()
        .flat_map(|e| e.robot_velocities().iter().map(move |v| [v.x / s, v.y / s]))
        .collect()
}

/// The form of one plane and its bytes appended to `out`; `hint` is a
/// first guess at its linear field's (a, b).
fn pack_plane(plane: &[f32], hint: Option<[f32; 2]>, out: &mut Vec<u8>) -> PlaneCode {
    // One pass classifies the plane and builds its bit form on the way; it
    // stops at the first 8 cells that rule out both bits and ternary (a
    // velocity plane at once), which then go to the linear test.
    let (mut any, mut bits, mut ternary) = (false, true, true);
    let mut bit_bytes = [0u8; CELLS / 8];
    for (byte, chunk) in bit_bytes.iter_mut().zip(plane.chunks_exact(8)) {
        let mut b = 0u8;
        for (k, c) in chunk.iter().enumerate() {
            let x = c.to_bits();
            let (z, o, h) = (x == 0, x == ONE, x == HALF);
            any |= !z;
            bits &= z | o;
            ternary &= z | o | h;
            b |= u8::from(o) << k;
        }
        *byte = b;
        if !bits && !ternary {
            break;
        }
    }
    if !any {
        return PlaneCode::Zero;
    }
    if bits {
        out.extend_from_slice(&bit_bytes);
        return PlaneCode::Bits;
    }
    if ternary {
        for chunk in plane.chunks_exact(4) {
            let byte = chunk.iter().enumerate().fold(0u8, |acc, (k, c)| {
                let v = match c.to_bits() {
                    ONE => 2u8,
                    HALF => 1,
                    _ => 0,
                };
                acc | (v << (2 * k))
            });
            out.push(byte);
        }
        return PlaneCode::Ternary;
    }
    let hinted = hint
        .map(|[a, b]| (a, b))
        .filter(|&(a, b)| is_linear(plane, a, b));
    if let Some((a, b)) = hinted.or_else(|| linear_fit(plane)) {
        out.extend_from_slice(&a.to_le_bytes());
        out.extend_from_slice(&b.to_le_bytes());
        return PlaneCode::Linear;
    }
    for c in plane {
        out.extend_from_slice(&c.to_le_bytes());
    }
    PlaneCode::Raw
}

/// Packs the planes of a grid view of `channels` channels (`data.len()` a
/// multiple of 1024): one code per plane and the planes' bytes. `hints`,
/// one (a, b) per robot (`[M * N]`), are tried first on the planes that
/// are neither zero, bits nor ternary: the renderer's own velocity
/// parameters, which a least-squares fit cannot always recover to the bit
/// (a slow axis next to a fast one). Without a hint, or when it does not
/// reproduce the plane, the fit is tried, then the plane goes raw.
///
/// A large view is packed in blocks of planes on rayon's pool (the
/// simulation's), and the blocks joined in order: the same bytes as one
/// pass, about `threads` times sooner.
pub fn pack(data: &[f32], channels: usize, hints: Option<&[[f32; 2]]>) -> (Vec<u8>, Vec<u8>) {
    use rayon::prelude::*;
    let planes = data.len() / CELLS;
    if planes <= PACK_BLOCK {
        return pack_block(data, 0, channels, hints);
    }
    let blocks: Vec<(Vec<u8>, Vec<u8>)> = data
        .par_chunks(PACK_BLOCK * CELLS)
        .enumerate()
        .map(|(i, block)| pack_block(block, i * PACK_BLOCK, channels, hints))
        .collect();
    join_blocks(blocks, planes)
}

/// The codes and bytes of packed blocks, joined in order.
fn join_blocks(blocks: Vec<(Vec<u8>, Vec<u8>)>, planes: usize) -> (Vec<u8>, Vec<u8>) {
    let mut codes = Vec::with_capacity(planes);
    let mut bytes = Vec::with_capacity(blocks.iter().map(|b| b.1.len()).sum());
    for (c, b) in blocks {
        codes.extend_from_slice(&c);
        bytes.extend_from_slice(&b);
    }
    (codes, bytes)
}

/// Planes per block of a parallel [`pack`]: 16 robots of a student view.
const PACK_BLOCK: usize = 64;

/// [`pack`] of the planes in `data`, the first of which is plane `first`
/// of the view (for its robot's hint).
fn pack_block(
    data: &[f32],
    first: usize,
    channels: usize,
    hints: Option<&[[f32; 2]]>,
) -> (Vec<u8>, Vec<u8>) {
    let planes = data.len() / CELLS;
    let mut codes = Vec::with_capacity(planes);
    let mut bytes = Vec::with_capacity(planes * CELLS / 8);
    for (p, plane) in data.chunks_exact(CELLS).enumerate() {
        let hint = hints.and_then(|h| h.get((first + p) / channels.max(1)).copied());
        codes.push(pack_plane(plane, hint, &mut bytes) as u8);
    }
    (codes, bytes)
}

/// Packs a student view held in bits ([`codimad_sim::bits`]): `bits`
/// holds `[M * N]` robots, `n` robots per env, and `rows` (when given, one
/// flag per env) the envs whose planes are sent; the others' planes are
/// all zero, as in zeroed rows of final observations. The codes and bytes
/// are [`pack`]'s of the decoded `f32` view with the robots' velocities as
/// hints (`packed_bits_equal_packed_f32`), written with no `f32` plane in
/// between: a bit plane's words are its bytes, a ternary plane's bytes
/// interleave its two masks.
pub fn pack_student_bits(
    bits: &[StudentBits],
    n: usize,
    rows: Option<&[bool]>,
) -> (Vec<u8>, Vec<u8>) {
    use rayon::prelude::*;
    let robots = PACK_BLOCK / 4;
    if bits.len() <= robots {
        return pack_bits_block(bits, 0, n, rows);
    }
    let blocks: Vec<(Vec<u8>, Vec<u8>)> = bits
        .par_chunks(robots)
        .enumerate()
        .map(|(i, block)| pack_bits_block(block, i * robots, n, rows))
        .collect();
    join_blocks(blocks, bits.len() * 4)
}

/// [`pack_student_bits`] of the robots in `bits`, the first of which is
/// robot `first` of the view (for its env's row flag).
fn pack_bits_block(
    bits: &[StudentBits],
    first: usize,
    n: usize,
    rows: Option<&[bool]>,
) -> (Vec<u8>, Vec<u8>) {
    let mut codes = Vec::with_capacity(bits.len() * 4);
    let mut bytes = Vec::with_capacity(bits.len() * 3 * CELLS / 8);
    for (r, b) in bits.iter().enumerate() {
        let env = (first + r) / n.max(1);
        if rows.is_some_and(|k| !k.get(env).copied().unwrap_or(false)) {
            codes.extend_from_slice(&[PlaneCode::Zero as u8; 4]);
            continue;
        }
        codes.push(pack_bit_plane(&b.lidar, &mut bytes) as u8);
        codes.push(pack_velocity(b.velocity, &mut bytes) as u8);
        codes.push(pack_bit_plane(&b.team, &mut bytes) as u8);
        codes.push(pack_bit_plane(&b.task, &mut bytes) as u8);
    }
    (codes, bytes)
}

/// [`pack_plane`] of a [`BitPlane`]'s cells: zero, bits (no cell at 0.5)
/// or ternary.
fn pack_bit_plane(p: &BitPlane, out: &mut Vec<u8>) -> PlaneCode {
    if p.is_zero() {
        return PlaneCode::Zero;
    }
    if !p.has_halves() {
        for w in &p.one {
            out.extend_from_slice(&w.to_le_bytes());
        }
        return PlaneCode::Bits;
    }
    for (&one, &half) in p.one.iter().zip(&p.half) {
        let half = half & !one;
        for nibble in 0..16 {
            let o = ((one >> (4 * nibble)) & 15) as usize;
            let h = ((half >> (4 * nibble)) & 15) as usize;
            out.push((SPREAD[o] << 1) | SPREAD[h]);
        }
    }
    PlaneCode::Ternary
}

/// Bit k of a nibble moved to bit 2k: a ternary byte's cells from four
/// bits of one mask.
const SPREAD: [u8; 16] = {
    let mut t = [0u8; 16];
    let mut x = 0;
    while x < 16 {
        let mut k = 0;
        while k < 4 {
            t[x] |= (((x >> k) & 1) as u8) << (2 * k);
            k += 1;
        }
        x += 1;
    }
    t
};

/// [`pack_plane`] of the velocity field of (a, b) with (a, b) as its hint:
/// linear, unless the field's cells are all 0, 0.5 or 1 (which its four
/// corners rule out for every (a, b) but degenerate ones, such as values
/// that underflow); then the plane itself is packed.
fn pack_velocity([a, b]: [f32; 2], out: &mut Vec<u8>) -> PlaneCode {
    let plain = |x: f32| matches!(x.to_bits(), 0 | ONE | HALF);
    let corners = [(0, 0), (0, GRID - 1), (GRID - 1, 0), (GRID - 1, GRID - 1)];
    if corners.iter().any(|&(r, c)| !plain(a * U[c] + b * W[r])) {
        out.extend_from_slice(&a.to_le_bytes());
        out.extend_from_slice(&b.to_le_bytes());
        return PlaneCode::Linear;
    }
    let mut plane = vec![0.0f32; CELLS];
    linear_plane(a, b, &mut plane);
    pack_plane(&plane, Some([a, b]), out)
}

fn bad(msg: String) -> ApiError {
    ApiError::new(ErrorCode::BadRequest, msg)
}

/// Most planes one packed view may hold: 4096 envs × 8 robots × 4 channels
/// (512 MiB decoded), so that a few bytes of codes cannot ask for more.
pub const MAX_PLANES: usize = 4096 * 8 * 4;

/// Unpacks `codes` and `bytes` (as [`pack`] wrote them) into `f32` planes
/// (bit and ternary planes through tables of a byte's cells).
/// Unknown codes, a byte count that does not match the codes, a ternary
/// cell of value 3 and more than [`MAX_PLANES`] planes are refused.
pub fn unpack(codes: &[u8], bytes: &[u8]) -> ApiResult<Vec<f32>> {
    if codes.len() > MAX_PLANES {
        return Err(bad(format!(
            "{} packed planes; at most {MAX_PLANES} are accepted",
            codes.len()
        )));
    }
    let mut need = 0usize;
    let mut forms = Vec::with_capacity(codes.len());
    for (i, &c) in codes.iter().enumerate() {
        let code = PlaneCode::from_u8(c)
            .ok_or_else(|| bad(format!("packed plane {i}: unknown code {c} (0..=4)")))?;
        need += code.bytes();
        forms.push(code);
    }
    if need != bytes.len() {
        return Err(bad(format!(
            "the plane codes need {need} packed bytes, {} were sent",
            bytes.len()
        )));
    }
    let mut out = vec![0.0f32; codes.len() * CELLS];
    let mut at = 0usize;
    for (i, (code, plane)) in forms
        .into_iter()
        .zip(out.chunks_exact_mut(CELLS))
        .enumerate()
    {
        let src = &bytes[at..at + code.bytes()];
        at += code.bytes();
        unpack_plane(code, src, plane).map_err(|e| bad(format!("packed plane {i}: {e}")))?;
    }
    Ok(out)
}

/// The eight cells of a [`PlaneCode::Bits`] byte, for each byte value
/// (cell k is bit k).
const BIT_CELLS: [[f32; 8]; 256] = {
    let mut t = [[0.0f32; 8]; 256];
    let mut b = 0;
    while b < 256 {
        let mut k = 0;
        while k < 8 {
            t[b][k] = ((b >> k) & 1) as f32;
            k += 1;
        }
        b += 1;
    }
    t
};

/// The four cells of a [`PlaneCode::Ternary`] byte, for each byte value
/// (cell k is bits 2k, 2k + 1: 0, 1, 2 for 0.0, 0.5, 1.0), or `None` when
/// a cell holds 3.
const TERNARY_CELLS: [Option<[f32; 4]>; 256] = {
    let mut t = [None; 256];
    let mut b = 0;
    while b < 256 {
        let mut cells = [0.0f32; 4];
        let mut ok = true;
        let mut k = 0;
        while k < 4 {
            let v = (b >> (2 * k)) & 3;
            ok &= v < 3;
            cells[k] = v as f32 * 0.5;
            k += 1;
        }
        if ok {
            t[b] = Some(cells);
        }
        b += 1;
    }
    t
};

fn unpack_plane(code: PlaneCode, src: &[u8], plane: &mut [f32]) -> Result<(), String> {
    match code {
        PlaneCode::Zero => {}
        PlaneCode::Bits => {
            for (cells, &byte) in plane.chunks_exact_mut(8).zip(src) {
                cells.copy_from_slice(&BIT_CELLS[usize::from(byte)]);
            }
        }
        PlaneCode::Ternary => {
            for (cells, &byte) in plane.chunks_exact_mut(4).zip(src) {
                let four = TERNARY_CELLS[usize::from(byte)]
                    .ok_or_else(|| "a ternary cell holds 3 (0, 1 or 2 allowed)".to_string())?;
                cells.copy_from_slice(&four);
            }
        }
        PlaneCode::Linear => {
            let a = f32::from_le_bytes([src[0], src[1], src[2], src[3]]);
            let b = f32::from_le_bytes([src[4], src[5], src[6], src[7]]);
            linear_plane(a, b, plane);
        }
        PlaneCode::Raw => {
            for (c, b) in plane.iter_mut().zip(src.chunks_exact(4)) {
                *c = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bits_eq(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
    }

    /// Every byte value of a bits or ternary plane decodes to the cells its
    /// bits name (the tables against the definitions), and each ternary
    /// byte with a 3 in any of its four cells is refused.
    #[test]
    fn every_byte_value_decodes_by_its_bits() {
        let bits: Vec<u8> = (0..128u8).map(|i| i.wrapping_mul(2)).collect();
        let odd: Vec<u8> = (0..128u8).map(|i| i * 2 + 1).collect();
        for src in [bits, odd] {
            let got = unpack(&[PlaneCode::Bits as u8], &src).unwrap();
            for (k, c) in got.iter().enumerate() {
                let want = f32::from((src[k / 8] >> (k % 8)) & 1);
                assert_eq!(c.to_bits(), want.to_bits(), "bit cell {k}");
            }
        }
        let mut checked = 0;
        for b in 0..=255u8 {
            let cells: Vec<u8> = (0..4).map(|k| (b >> (2 * k)) & 3).collect();
            let got = unpack(&[PlaneCode::Ternary as u8], &[b; 256]);
            if cells.contains(&3) {
                assert!(got.is_err(), "byte {b:#04x} holds a 3");
                continue;
            }
            let got = got.unwrap();
            for (k, c) in got.iter().enumerate() {
                let want = [0.0f32, 0.5, 1.0][usize::from(cells[k % 4])];
                assert_eq!(c.to_bits(), want.to_bits(), "byte {b:#04x} cell {k}");
            }
            checked += 1;
        }
        assert_eq!(checked, 81, "3^4 valid ternary bytes");
    }

    #[test]
    fn every_form_round_trips_bit_for_bit() {
        let mut data = vec![0.0f32; 6 * CELLS];
        // plane 0 zero; 1 bits; 2 ternary; 3 linear; 4 raw; 5 negative zeros
        for k in 0..CELLS {
            data[CELLS + k] = (k % 3 == 0) as u8 as f32;
            data[2 * CELLS + k] = [0.0, 0.5, 1.0][k % 3];
            data[4 * CELLS + k] = (k as f32).sin();
            data[5 * CELLS + k] = -0.0;
        }
        linear_plane(0.3712, -0.9001, &mut data[3 * CELLS..4 * CELLS]);
        let (codes, bytes) = pack(&data, 1, None);
        assert_eq!(codes, vec![0, 1, 2, 3, 4, 4]);
        assert_eq!(bytes.len(), 128 + 256 + 8 + 2 * 4096);
        assert!(bits_eq(&unpack(&codes, &bytes).unwrap(), &data));
    }

    #[test]
    fn the_simulations_velocity_fields_pack_as_two_numbers() {
        // The sim's own renderer (through read_velocity's inverse): a = v / max_speed.
        for (vx, vy) in [(0.0f32, 0.0f32), (3.7, -1.25), (-15.0, 15.0), (0.001, 29.9)] {
            let (a, b) = (vx / 15.0, vy / 15.0);
            let mut plane = vec![0.0f32; CELLS];
            let half = GRID as f32 / 2.0;
            for row in 0..GRID {
                let w = (half - row as f32 - 0.5) / half;
                for col in 0..GRID {
                    let u = (col as f32 + 0.5 - half) / half;
                    plane[row * GRID + col] = a * u + b * w;
                }
            }
            // (v = 0 gives -0.0 in some cells: linear, not zero.)
            let (codes, bytes) = pack(&plane, 1, Some(&[[a, b]]));
            assert_eq!(codes, vec![PlaneCode::Linear as u8], "v = ({vx}, {vy})");
            assert!(bits_eq(&unpack(&codes, &bytes).unwrap(), &plane));
            // Without the hint: the fit, or raw; exact either way.
            let (codes, bytes) = pack(&plane, 1, None);
            assert!(bits_eq(&unpack(&codes, &bytes).unwrap(), &plane));
        }
    }

    /// Planes of random forms, raw ones of any bit pattern (NaN, infinities,
    /// subnormals, -0.0): every one comes back bit for bit.
    #[test]
    fn random_planes_round_trip_bit_for_bit() {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        let mut data = vec![0.0f32; 200 * CELLS];
        for plane in data.chunks_exact_mut(CELLS) {
            let form = next() % 5;
            let (a, b) = (
                f32::from_bits(next() as u32 & 0x3fff_ffff),
                -f32::from_bits(next() as u32 & 0x3fff_ffff),
            );
            if form == 3 {
                linear_plane(a, b, plane);
                continue;
            }
            for c in plane.iter_mut() {
                let r = next();
                *c = match form {
                    0 => 0.0,
                    1 => (r & 1) as f32,
                    2 => [0.0, 0.5, 1.0][(r % 3) as usize],
                    _ => f32::from_bits(r as u32),
                };
            }
        }
        let (codes, bytes) = pack(&data, 1, None);
        assert!(bits_eq(&unpack(&codes, &bytes).unwrap(), &data));
        for form in [
            PlaneCode::Bits,
            PlaneCode::Ternary,
            PlaneCode::Linear,
            PlaneCode::Raw,
        ] {
            assert!(
                codes.contains(&(form as u8)),
                "{form:?} never chosen: {codes:?}"
            );
        }
    }

    /// What the simulation renders packs exactly, with no raw plane in the
    /// student and oracle-local views and at least 10x smaller.
    #[test]
    fn rendered_views_of_every_task_pack_small_and_exact() {
        use codimad_sim::{AutoresetMode, BatchConfig, EnvConfig, TaskKind, VecEnv, View, ViewSet};
        for task in [TaskKind::Coverage, TaskKind::Pursuit, TaskKind::BoxPushing] {
            let mut env = VecEnv::new(BatchConfig {
                env: EnvConfig::new(task),
                num_envs: 4,
                seed: 3,
                views: ViewSet::of(&[View::Student, View::OracleLocal]),
                autoreset: AutoresetMode::NextStep,
            })
            .unwrap();
            let n = env.config().env.common.n_robots;
            for t in 0..30 {
                let actions: Vec<f32> = (0..4 * n * 2)
                    .map(|i| (((i * 5 + t * 3) % 13) as f32 - 6.0) * 4.0)
                    .collect();
                env.step(&actions).unwrap();
            }
            for v in [View::Student, View::OracleLocal] {
                let data = env.buffers().view(v);
                let (codes, bytes) = pack(data, v.channels(), Some(&velocity_hints(&env)));
                assert!(
                    codes.iter().all(|&c| c != PlaneCode::Raw as u8),
                    "{task:?} {v:?}: {codes:?}"
                );
                let packed = codes.len() + bytes.len();
                assert!(
                    data.len() * 4 >= 10 * packed,
                    "{task:?} {v:?}: {packed} bytes"
                );
                assert!(bits_eq(&unpack(&codes, &bytes).unwrap(), data));
            }
        }
    }

    /// A view large enough to be packed in parallel blocks gives the bytes
    /// of one sequential pass, each robot's planes with its own hint.
    #[test]
    fn a_parallel_pack_equals_one_pass() {
        use codimad_sim::{AutoresetMode, BatchConfig, EnvConfig, TaskKind, VecEnv, View, ViewSet};
        let mut env = VecEnv::new(BatchConfig {
            env: EnvConfig::new(TaskKind::Pursuit),
            num_envs: 37,
            seed: 11,
            views: ViewSet::student(),
            autoreset: AutoresetMode::NextStep,
        })
        .unwrap();
        let actions: Vec<f32> = (0..37 * 3 * 2)
            .map(|i| ((i % 9) as f32 - 4.0) * 7.0)
            .collect();
        for _ in 0..5 {
            env.step(&actions).unwrap();
        }
        let data = env.buffers().view(View::Student);
        let hints = velocity_hints(&env);
        assert!(
            data.len() / CELLS > 2 * PACK_BLOCK,
            "the view must span several blocks"
        );
        let parallel = pack(data, 4, Some(&hints));
        assert_eq!(parallel, pack_block(data, 0, 4, Some(&hints)));
        // The hints reached every robot: no velocity plane went raw.
        assert!(parallel.0.iter().all(|&c| c != PlaneCode::Raw as u8));
    }

    /// A student view rendered into bits packs to the codes and bytes of
    /// its `f32` view packed with the renderer's hints, on every task,
    /// through autoresets, final observations (unsent rows zero) included,
    /// in parallel blocks as in one.
    #[test]
    fn packed_bits_equal_packed_f32() {
        use codimad_sim::{
            AutoresetMode, BatchConfig, EnvConfig, StudentForm, TaskKind, VecEnv, View, ViewSet,
        };
        let mut seen = [0usize; 5];
        for task in [TaskKind::Coverage, TaskKind::Pursuit, TaskKind::BoxPushing] {
            let mut cfg = EnvConfig::new(task);
            cfg.common.horizon = 30;
            let make = |form| {
                let bc = BatchConfig {
                    env: cfg.clone(),
                    num_envs: 9,
                    seed: 21,
                    views: ViewSet::student(),
                    autoreset: AutoresetMode::SameStep,
                };
                VecEnv::with_student_form(bc, form).unwrap()
            };
            let (mut a, mut b) = (make(StudentForm::F32), make(StudentForm::Bits));
            let n = a.n_robots();
            // 27 robots: two parallel blocks, the row flags across both.
            assert!(9 * n > PACK_BLOCK / 4);
            for t in 0..70 {
                let f32_view = a.buffers().view(View::Student);
                let sb = b.buffers().student_bits().unwrap();
                let want = pack(f32_view, 4, Some(&velocity_hints(&a)));
                let got = pack_student_bits(sb, n, None);
                assert_eq!(got, want, "{task:?} step {t}");
                for &c in &got.0 {
                    seen[usize::from(c)] += 1;
                }
                let ended: Vec<bool> = a.final_info().iter().map(Option::is_some).collect();
                let fb = b.final_obs().student_bits().unwrap();
                let mut fin = a.final_obs().view(View::Student).to_vec();
                for (row, e) in fin.chunks_mut(n * 4 * CELLS).zip(&ended) {
                    if !e {
                        row.fill(0.0);
                    }
                }
                // With the renderer's pairs as hints: the f32 path has none
                // for final observations (their states are gone), so its
                // velocity planes may carry another pair or go raw; they
                // decode to the same bits (the unpack below).
                let hints: Vec<[f32; 2]> = fb.iter().map(|r| r.velocity).collect();
                let (codes, bytes) = pack_student_bits(fb, n, Some(&ended));
                assert_eq!((codes.clone(), bytes.clone()), pack(&fin, 4, Some(&hints)));
                assert!(
                    bits_eq(&unpack(&codes, &bytes).unwrap(), &fin),
                    "{task:?} final"
                );
                let actions: Vec<f32> = (0..9 * n * 2)
                    .map(|i| (((i * 7 + t / 10 * 3) % 11) as f32 - 5.0) * 9.0)
                    .collect();
                a.step(&actions).unwrap();
                b.step(&actions).unwrap();
            }
        }
        let names = ["zero", "bits", "ternary", "linear", "raw"];
        for (k, name) in names.iter().enumerate().take(4) {
            assert!(seen[k] > 0, "no {name} plane: {seen:?}");
        }
        assert_eq!(seen[4], 0, "a raw plane from bits");
    }

    /// Random bit planes, with and without halves, pack as their decoded
    /// cells do; the velocity field of degenerate (a, b) too.
    #[test]
    fn random_bit_planes_pack_as_their_cells() {
        use codimad_sim::bits::{BitPlane, WORDS};
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for case in 0..200 {
            let mut p = BitPlane::default();
            for w in 0..WORDS {
                p.one[w] = if case % 3 == 0 { 0 } else { next() & next() };
                p.half[w] = if case % 2 == 0 { 0 } else { next() };
            }
            let mut cells = vec![0.0f32; CELLS];
            p.decode(&mut cells);
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let code_bits = pack_bit_plane(&p, &mut a);
            let code_f32 = pack_plane(&cells, None, &mut b);
            assert_eq!((code_bits, &a), (code_f32, &b), "case {case}");
        }
        let tiny = f32::from_bits(1);
        for ab in [
            [0.0, 0.0],
            [-0.0, -0.0],
            [tiny, 0.0],
            [0.0, -tiny],
            [3.0, -2.0],
        ] {
            let mut plane = vec![0.0f32; CELLS];
            linear_plane(ab[0], ab[1], &mut plane);
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let got = pack_velocity(ab, &mut a);
            assert_eq!(
                (got, &a),
                (pack_plane(&plane, Some(ab), &mut b), &b),
                "{ab:?}"
            );
        }
    }

    #[test]
    fn bad_packed_data_is_refused_with_a_reason() {
        let refused = |codes: &[u8], bytes: &[u8], why: &str| {
            let e = unpack(codes, bytes).unwrap_err();
            assert!(e.message.contains(why), "{}", e.message);
        };
        refused(&[9], &[], "unknown code 9");
        refused(&[1], &[0; 10], "need 128 packed bytes, 10 were sent");
        refused(&[0], &[0; 3], "need 0 packed bytes, 3 were sent");
        refused(&[2], &[0xff; 256], "ternary cell holds 3");
        refused(&vec![0; MAX_PLANES + 1], &[], "at most");
    }
}
