//! A fused inference path for trained students: the network of
//! [`StudentPolicy`] evaluated over plain `f32` arrays in one call per
//! control step, instead of about 30 candle ops per DDIM step.
//!
//! At batch 3 the candle path spends nearly all of its time in per-op
//! overhead (allocation, dispatch, shape checks): the arithmetic of one
//! control step is a few MFLOP. [`FusedStudent`] loads the same
//! `student.safetensors` + `student.json`, packs every weight matrix into
//! output panels (`Dense`) whose inner loops the compiler vectorises
//! with the baseline instruction set (no `unsafe`, no run-time feature
//! detection), and precomputes what does not depend on the observation:
//! the step embedding `t_k` of each DDIM step and its projection
//! `U t_k + b` in every residual block, so a DDIM step costs six 128x128
//! products per robot instead of nine.
//!
//! It draws the same initial noise from the same seeded stream
//! ([`InitialNoise`], either [`NoiseMode`]) in the same order as
//! [`StudentPolicy::act`], so for the same seed it gives the
//! same actions up to float rounding (`policies/tests/fused.rs`).
//!
//! ```no_run
//! use codimad_policies::student::FusedStudent;
//! # fn main() -> codimad_policies::PolicyResult<()> {
//! let mut student = FusedStudent::load("checkpoints/pursuit/codimad-s0".as_ref(), 0)?;
//! let views = vec![0.0f32; 3 * 4 * 32 * 32]; // [B, 4, 32, 32] student views
//! let actions = student.act(&views, &[true; 3])?; // [B, 2], arena units
//! # Ok(()) }
//! ```

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use codimad_sim::{View, ViewSet, CELLS, GRID};

use crate::envs::WorkerEnv;
use crate::error::{PolicyError, PolicyResult};
use crate::eval::Controller;
use crate::student::model::{InitialNoise, NoiseMode, NoiseSpec, StudentKind, StudentObs};
use crate::student::schedule::Schedule;
use crate::student::train::StudentMeta;
#[cfg(doc)]
use crate::student::train::StudentPolicy;

/// Outputs per weight panel: the accumulators of one panel for [`ROWS`]
/// inputs (4 x 8 floats) fit in SSE registers with room for the loads.
const PANEL: usize = 8;
/// Input rows (robots, or patches) that share one pass over a panel.
const ROWS: usize = 4;

/// A linear layer `y = W x + b` with its weights packed in panels of
/// [`PANEL`] outputs: panel `p` holds, input by input, the weights
/// `W[p PANEL + j][i]` (j < PANEL) contiguously, so one pass over the
/// inputs streams the panel once and updates `ROWS x PANEL` accumulators
/// that stay in registers. The last panel is padded with zero weights.
#[derive(Clone)]
struct Dense {
    inp: usize,
    out: usize,
    panels: Vec<f32>,
    /// `out` rounded up to whole panels; zero past `out`.
    bias: Vec<f32>,
}

impl Dense {
    /// From a row-major `[out, inp]` weight (candle/PyTorch layout) and an
    /// optional bias.
    fn new(w: &[f32], b: Option<&[f32]>, out: usize, inp: usize) -> Self {
        debug_assert_eq!(w.len(), out * inp);
        let np = out.div_ceil(PANEL);
        let mut panels = vec![0.0f32; np * inp * PANEL];
        for o in 0..out {
            let (p, j) = (o / PANEL, o % PANEL);
            for i in 0..inp {
                panels[(p * inp + i) * PANEL + j] = w[o * inp + i];
            }
        }
        let mut bias = vec![0.0f32; np * PANEL];
        if let Some(b) = b {
            bias[..out].copy_from_slice(b);
        }
        Self {
            inp,
            out,
            panels,
            bias,
        }
    }

    /// `y [rows, out] = x [rows, inp] Wᵀ + b`; `xt` is scratch.
    fn forward(&self, x: &[f32], y: &mut [f32], xt: &mut Vec<f32>) {
        let rows = x.len() / self.inp;
        debug_assert_eq!(y.len(), rows * self.out);
        xt.resize(ROWS * self.inp, 0.0);
        let mut r0 = 0;
        while r0 < rows {
            let r = (rows - r0).min(ROWS);
            let xs = &x[r0 * self.inp..(r0 + r) * self.inp];
            let ys = &mut y[r0 * self.out..(r0 + r) * self.out];
            match r {
                4 => self.group::<4>(xs, ys, xt),
                3 => self.group::<3>(xs, ys, xt),
                2 => self.group::<2>(xs, ys, xt),
                _ => self.group::<1>(xs, ys, xt),
            }
            r0 += r;
        }
    }

    /// `R` rows at once. The rows are first interleaved input-major
    /// (`xt[i R + r]`) so the inner loop walks two slices of known chunk
    /// length and needs no bounds checks.
    #[inline(always)]
    fn group<const R: usize>(&self, x: &[f32], y: &mut [f32], xt: &mut [f32]) {
        let (inp, out) = (self.inp, self.out);
        let xt = &mut xt[..R * inp];
        for r in 0..R {
            for (i, &v) in x[r * inp..(r + 1) * inp].iter().enumerate() {
                xt[i * R + r] = v;
            }
        }
        let panels = self.panels.chunks_exact(inp * PANEL);
        for (p, (panel, bias)) in panels.zip(self.bias.chunks_exact(PANEL)).enumerate() {
            let mut acc = [[0.0f32; PANEL]; R];
            for a in acc.iter_mut() {
                a.copy_from_slice(bias);
            }
            for (w, xs) in panel.chunks_exact(PANEL).zip(xt.chunks_exact(R)) {
                // Copying the panel row into a local array first is what
                // lets LLVM keep `acc` in vector registers for R = 4 (with
                // the slice read in place it scalarised that case: 2.3
                // instead of 15 GMAC/s here).
                let w: [f32; PANEL] = std::array::from_fn(|j| w[j]);
                for (a, &xi) in acc.iter_mut().zip(xs) {
                    for j in 0..PANEL {
                        a[j] += xi * w[j];
                    }
                }
            }
            let o0 = p * PANEL;
            let n = PANEL.min(out - o0);
            for (r, a) in acc.iter().enumerate() {
                y[r * out + o0..r * out + o0 + n].copy_from_slice(&a[..n]);
            }
        }
    }
}

/// `e^x` without a libm call, so the activation loops vectorise: Cephes'
/// `expf` (range reduction `x = n ln 2 + r` with a two-part ln 2, degree-6
/// polynomial on `|r| ≤ ln 2 / 2`, `2^n` built in the exponent bits).
/// Within 1e-7 relative of `f64::exp` on [−80, 80] (`tests` below); `x` is
/// clamped to that range, where `1 / (e^x + 1)` is already 1 or below
/// 2e−35, and NaN stays NaN. About 2x faster than `f32::exp` here, which
/// took a fifth of a fused control step.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const SHIFT: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let x = x.clamp(-80.0, 80.0);
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    // `t`'s low mantissa bits hold n (|n| ≤ 116 here).
    let k = t.to_bits() as i32 - 0x4B40_0000;
    y * f32::from_bits(((k + 127) << 23) as u32)
}

/// candle's `sigmoid` for f32: `1 / (exp(−x) + 1)`.
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (exp(-x) + 1.0)
}

/// `x ⊙ σ(x)` in place (the noise predictor's activation).
fn silu_in_place(x: &mut [f32]) {
    for v in x {
        *v *= sigmoid(*v);
    }
}

fn relu_in_place(x: &mut [f32]) {
    for v in x {
        *v = v.max(0.0);
    }
}

/// One residual block `h ← h + W₂ SiLU(W₁ SiLU(h) + U (c + t_k))`; `cond`
/// is `U` without its bias (the bias is folded into the per-step term).
#[derive(Clone)]
struct Block {
    l1: Dense,
    cond: Dense,
    l2: Dense,
}

/// One DDIM evaluation of the sampler: from `tau` to `prev`, with
/// `U_b t_tau + bias_b` of every block `b` (`[blocks, H]`).
#[derive(Clone)]
struct DdimStep {
    tau: usize,
    prev: usize,
    cond_t: Vec<f32>,
}

/// The diffusion head with its precomputed step terms.
#[derive(Clone)]
struct Diffusion {
    /// `inp` (2 -> H), row-major `[H, 2]`, evaluated directly.
    inp_w: Vec<f32>,
    inp_b: Vec<f32>,
    blocks: Vec<Block>,
    out: Dense,
    steps: Vec<DdimStep>,
}

#[derive(Clone)]
enum Head {
    Diffusion(Diffusion),
    /// BC-RNN's MLP `c -> H -> H -> 2` (ReLU between layers).
    Bc(Vec<Dense>),
}

/// Reusable work buffers (resized per call, so no allocation in steady state).
#[derive(Clone, Default)]
struct Buffers {
    patches: Vec<f32>,
    pf: Vec<f32>,
    e: Vec<f32>,
    gi: Vec<f32>,
    gh: Vec<f32>,
    uc: Vec<f32>,
    hh: Vec<f32>,
    s: Vec<f32>,
    z: Vec<f32>,
    tmp: Vec<f32>,
    eps: Vec<f32>,
    xt: Vec<f32>,
}

/// A trained student evaluated over plain arrays, with the semantics of
/// [`StudentPolicy::act`]: per-robot hidden state reset by `reset`, DDIM
/// from the same seeded noise stream, denormalised actions.
#[derive(Clone)]
pub struct FusedStudent {
    meta: StudentMeta,
    sched: Schedule,
    noise: InitialNoise,
    hidden: usize,
    patch: usize,
    proj: Dense,
    enc_out: Dense,
    /// GRU input and hidden products (`[3H]`, gates r, z, n).
    gru: Option<(Dense, Dense)>,
    head: Head,
    /// `[B, H]` hidden state of the last call.
    h: Vec<f32>,
    /// `(robot, team size)`: this student acts for one robot of a team
    /// ([`FusedStudent::set_team_slot`]).
    slot: Option<(usize, usize)>,
    buf: Buffers,
}

/// The weights of one checkpoint by name, as row-major `f32`.
struct Weights {
    path: std::path::PathBuf,
    map: HashMap<String, Tensor>,
}

impl Weights {
    fn get(&self, name: &str, dims: &[usize]) -> PolicyResult<Vec<f32>> {
        let bad = |reason: String| PolicyError::BadFile {
            path: self.path.clone(),
            reason,
        };
        let t = self
            .map
            .get(name)
            .ok_or_else(|| bad(format!("no tensor `{name}`")))?;
        if t.dims() != dims {
            return Err(bad(format!(
                "`{name}` has shape {:?}, expected {dims:?}",
                t.dims()
            )));
        }
        Ok(t.flatten_all()?.to_vec1::<f32>()?)
    }

    /// `{name}.weight [out, inp]` and `{name}.bias [out]` as a [`Dense`].
    fn dense(&self, name: &str, out: usize, inp: usize) -> PolicyResult<Dense> {
        let w = self.get(&format!("{name}.weight"), &[out, inp])?;
        let b = self.get(&format!("{name}.bias"), &[out])?;
        Ok(Dense::new(&w, Some(&b), out, inp))
    }
}

impl FusedStudent {
    /// Loads `student.safetensors` + `student.json` from `dir` (the files
    /// of [`StudentPolicy::load`]); `seed` seeds the diffusion noise.
    pub fn load(dir: &Path, seed: u64) -> PolicyResult<Self> {
        let meta = StudentMeta::load(dir)?;
        let wp = dir.join("student.safetensors");
        let map = candle_core::safetensors::load(&wp, &Device::Cpu).map_err(|e| {
            PolicyError::BadFile {
                path: wp.clone(),
                reason: e.to_string(),
            }
        })?;
        Self::from_weights(meta, map, &wp, seed)
    }

    /// Builds from a checkpoint's metadata and its tensors by name
    /// (`path` names the weights in errors).
    pub fn from_weights(
        meta: StudentMeta,
        map: HashMap<String, Tensor>,
        path: &Path,
        seed: u64,
    ) -> PolicyResult<Self> {
        let w = Weights {
            path: path.to_path_buf(),
            map,
        };
        let cfg = &meta.config;
        let kind = meta.kind;
        let h = cfg.hidden;
        let p = cfg.encoder.patch;
        if GRID.checked_rem(p) != Some(0) {
            return Err(PolicyError::Config(format!(
                "patch {p} does not divide the {GRID}-cell grid"
            )));
        }
        let g = GRID / p;
        let f = cfg.encoder.patch_features;
        let c = StudentObs::CHANNELS;
        let proj = w.dense("encoder.cnn.proj", f, c * p * p)?;
        let enc_out = w.dense("encoder.cnn.out", h, g * g * f)?;
        let gru = if kind.recurrent() {
            Some((
                w.dense("encoder.gru.ih", 3 * h, h)?,
                w.dense("encoder.gru.hh", 3 * h, h)?,
            ))
        } else {
            None
        };
        let sched = Schedule::new(&cfg.schedule);
        let head = if kind.diffusion() {
            Head::Diffusion(Self::diffusion_head(
                &w,
                &sched,
                cfg.ddim_steps,
                h,
                cfg.blocks,
            )?)
        } else {
            Head::Bc(vec![
                w.dense("bc.l0", h, h)?,
                w.dense("bc.l1", h, h)?,
                w.dense("bc.l2", 2, h)?,
            ])
        };
        Ok(Self {
            noise: InitialNoise::new(seed, NoiseMode::PerStep),
            sched,
            hidden: h,
            patch: p,
            proj,
            enc_out,
            gru,
            head,
            h: Vec::new(),
            slot: None,
            buf: Buffers::default(),
            meta,
        })
    }

    /// The noise predictor, with `t_k` (sinusoidal embedding, then the
    /// ReLU MLP `temb`) and `U t_k + b` precomputed for the K DDIM steps.
    fn diffusion_head(
        w: &Weights,
        sched: &Schedule,
        k_steps: usize,
        h: usize,
        nblocks: usize,
    ) -> PolicyResult<Diffusion> {
        let temb0 = w.dense("eps.temb.l0", h, h)?;
        let temb1 = w.dense("eps.temb.l1", h, h)?;
        let mut blocks = Vec::with_capacity(nblocks);
        let mut cond_bias = Vec::with_capacity(nblocks);
        for i in 0..nblocks {
            let name = format!("eps.block{i}");
            let cw = w.get(&format!("{name}.cond.weight"), &[h, h])?;
            cond_bias.push(w.get(&format!("{name}.cond.bias"), &[h])?);
            blocks.push(Block {
                l1: w.dense(&format!("{name}.l1"), h, h)?,
                cond: Dense::new(&cw, None, h, h),
                l2: w.dense(&format!("{name}.l2"), h, h)?,
            });
        }
        let taus = sched.ddim_timesteps(k_steps);
        let mut xt = Vec::new();
        let mut steps = Vec::with_capacity(taus.len().saturating_sub(1));
        for j in (1..taus.len()).rev() {
            let (tau, prev) = (taus[j], taus[j - 1]);
            let emb = sinusoidal(tau as f32, h);
            let mut t1 = vec![0.0f32; h];
            temb0.forward(&emb, &mut t1, &mut xt);
            relu_in_place(&mut t1);
            let mut t = vec![0.0f32; h];
            temb1.forward(&t1, &mut t, &mut xt);
            let mut cond_t = vec![0.0f32; nblocks * h];
            for (bi, blk) in blocks.iter().enumerate() {
                let ct = &mut cond_t[bi * h..(bi + 1) * h];
                blk.cond.forward(&t, ct, &mut xt);
                for (v, b) in ct.iter_mut().zip(&cond_bias[bi]) {
                    *v += b;
                }
            }
            steps.push(DdimStep { tau, prev, cond_t });
        }
        Ok(Diffusion {
            inp_w: w.get("eps.inp.weight", &[h, 2])?,
            inp_b: w.get("eps.inp.bias", &[h])?,
            blocks,
            out: w.dense("eps.out", 2, h)?,
            steps,
        })
    }

    /// Makes this student act for robot `robot` of a team of `team` alone,
    /// one robot per call (one agent process per robot): each call draws
    /// the noise of the whole team, `2 team` values in the order
    /// [`Self::act`] over the team would, and keeps robot `robot`'s pair. Its
    /// actions are then those of a team-wide student for that robot, bit for
    /// bit (each robot's row is computed alone in either case).
    pub fn set_team_slot(&mut self, robot: usize, team: usize) -> PolicyResult<()> {
        if robot >= team {
            return Err(PolicyError::Config(format!(
                "robot {robot} is not one of a team of {team}"
            )));
        }
        self.slot = Some((robot, team));
        Ok(())
    }

    /// When and at what scale the diffusion noise is drawn
    /// ([`NoiseSpec::default`] unless set), as [`StudentPolicy::with_noise`].
    pub fn with_noise(mut self, spec: impl Into<NoiseSpec>) -> Self {
        self.noise.set_spec(spec);
        self
    }

    /// The metadata of the checkpoint.
    pub fn meta(&self) -> &StudentMeta {
        &self.meta
    }

    /// Which student.
    pub fn kind(&self) -> StudentKind {
        self.meta.kind
    }

    /// Actions `[B, 2]` in arena units for `B` robots' student views
    /// (`[B, 4, 32, 32]`); `reset[i]` restarts robot i's history. Same
    /// contract and noise stream as [`StudentPolicy::act`].
    pub fn act(&mut self, student_view: &[f32], reset: &[bool]) -> PolicyResult<Vec<f32>> {
        let b = reset.len();
        let want = b * StudentObs::CHANNELS * CELLS;
        if student_view.len() != want {
            return Err(PolicyError::Config(format!(
                "student observations must be [B, 4, 32, 32]: expected {want} values for B = {b}, got {}",
                student_view.len()
            )));
        }
        if self.slot.is_some() && b != 1 {
            return Err(PolicyError::Config(format!(
                "a student for one robot of a team acts for one robot per call, got {b}"
            )));
        }
        let hd = self.hidden;
        if self.h.len() != b * hd {
            self.h.clear();
            self.h.resize(b * hd, 0.0);
        }
        self.encode(student_view, reset);
        // The conditioning `c` is the new hidden state, or `e` without a
        // GRU (taken out of the buffers for the call, then put back).
        let e = std::mem::take(&mut self.buf.e);
        let c = if self.gru.is_some() { &self.h } else { &e };
        let buf = &mut self.buf;
        let a = match &self.head {
            Head::Diffusion(d) => {
                let noise = self.noise.draw(reset, self.slot)?;
                sample(d, &self.sched, c, b, hd, noise, buf)
            }
            Head::Bc(layers) => {
                buf.s.clear();
                buf.s.extend_from_slice(c);
                for (i, l) in layers.iter().enumerate() {
                    buf.tmp.resize(b * l.out, 0.0);
                    l.forward(&buf.s, &mut buf.tmp, &mut buf.xt);
                    if i + 1 < layers.len() {
                        relu_in_place(&mut buf.tmp);
                    }
                    std::mem::swap(&mut buf.s, &mut buf.tmp);
                }
                buf.s.clone()
            }
        };
        self.buf.e = e;
        let st = &self.meta.action_stats;
        Ok(a.chunks(2)
            .flat_map(|x| [x[0] * st.std[0] + st.mean[0], x[1] * st.std[1] + st.mean[1]])
            .collect())
    }

    /// [`Self::act`] on an array of student views: `[B, 4, 32, 32]`, or
    /// `[M, N, 4, 32, 32]` as a batch hands them out (`VecEnv::obs_array`,
    /// `Observation::array`), read as `B = M N` robots in row-major order.
    /// A view that is not in standard layout (a slice with strides) is
    /// copied once; a standard one is read in place.
    pub fn act_view(
        &mut self,
        student_view: codimad_sim::ndarray::ArrayViewD<'_, f32>,
        reset: &[bool],
    ) -> PolicyResult<Vec<f32>> {
        let shape = student_view.shape();
        let tail = [StudentObs::CHANNELS, GRID, GRID];
        if shape.len() < 4 || shape[shape.len() - 3..] != tail {
            return Err(PolicyError::Config(format!(
                "student observations must be [..., 4, 32, 32], got {shape:?}"
            )));
        }
        let data = student_view.as_standard_layout();
        match data.as_slice() {
            Some(flat) => self.act(flat, reset),
            None => Err(PolicyError::Config("student view not contiguous".into())),
        }
    }

    /// Patch encoder into `buf.e` (`[B, H]`), then the GRU into `self.h`.
    fn encode(&mut self, obs: &[f32], reset: &[bool]) {
        let b = reset.len();
        let (p, hd) = (self.patch, self.hidden);
        let g = GRID / p;
        let ch = StudentObs::CHANNELS;
        let buf = &mut self.buf;
        // Patches `[B G G, C p p]` in the order of PatchEncoder's
        // reshape (b, c, gy, py, gx, px) -> permute (b, gy, gx, c, py, px).
        let plen = ch * p * p;
        buf.patches.resize(b * g * g * plen, 0.0);
        for (bi, robot) in obs.chunks_exact(ch * CELLS).enumerate() {
            for gy in 0..g {
                for gx in 0..g {
                    let row = ((bi * g + gy) * g + gx) * plen;
                    let dst = &mut buf.patches[row..row + plen];
                    for c in 0..ch {
                        for py in 0..p {
                            let src = c * CELLS + (gy * p + py) * GRID + gx * p;
                            let d = (c * p + py) * p;
                            dst[d..d + p].copy_from_slice(&robot[src..src + p]);
                        }
                    }
                }
            }
        }
        buf.pf.resize(b * g * g * self.proj.out, 0.0);
        self.proj.forward(&buf.patches, &mut buf.pf, &mut buf.xt);
        relu_in_place(&mut buf.pf);
        buf.e.resize(b * hd, 0.0);
        self.enc_out.forward(&buf.pf, &mut buf.e, &mut buf.xt);
        relu_in_place(&mut buf.e);
        let Some((ih, hh)) = &self.gru else {
            return;
        };
        for (hrow, &r) in self.h.chunks_exact_mut(hd).zip(reset) {
            if r {
                hrow.fill(0.0);
            }
        }
        buf.gi.resize(b * 3 * hd, 0.0);
        buf.gh.resize(b * 3 * hd, 0.0);
        ih.forward(&buf.e, &mut buf.gi, &mut buf.xt);
        hh.forward(&self.h, &mut buf.gh, &mut buf.xt);
        for ((hrow, gi), gh) in self
            .h
            .chunks_exact_mut(hd)
            .zip(buf.gi.chunks_exact(3 * hd))
            .zip(buf.gh.chunks_exact(3 * hd))
        {
            for (j, hv) in hrow.iter_mut().enumerate() {
                let r = sigmoid(gi[j] + gh[j]);
                let z = sigmoid(gi[hd + j] + gh[hd + j]);
                let n = (gi[2 * hd + j] + r * gh[2 * hd + j]).tanh();
                *hv = (1.0 - z) * n + z * *hv;
            }
        }
    }
}

/// DDIM (η = 0) from the initial noise `a` with the fused noise predictor;
/// the normalised actions `[B, 2]`.
fn sample(
    d: &Diffusion,
    sched: &Schedule,
    c: &[f32],
    b: usize,
    hd: usize,
    mut a: Vec<f32>,
    buf: &mut Buffers,
) -> Vec<f32> {
    // `U c` once per control step for every block (`[blocks, B, H]`).
    let nb = d.blocks.len();
    buf.uc.resize(nb * b * hd, 0.0);
    for (blk, uc) in d.blocks.iter().zip(buf.uc.chunks_exact_mut(b * hd)) {
        blk.cond.forward(c, uc, &mut buf.xt);
    }
    for v in [&mut buf.hh, &mut buf.s, &mut buf.z, &mut buf.tmp] {
        v.resize(b * hd, 0.0);
    }
    buf.eps.resize(2 * b, 0.0);
    for step in &d.steps {
        for (hrow, ai) in buf.hh.chunks_exact_mut(hd).zip(a.chunks_exact(2)) {
            for ((hv, w), &bias) in hrow.iter_mut().zip(d.inp_w.chunks_exact(2)).zip(&d.inp_b) {
                *hv = bias + w[0] * ai[0] + w[1] * ai[1];
            }
        }
        for (bi, blk) in d.blocks.iter().enumerate() {
            buf.s.copy_from_slice(&buf.hh);
            silu_in_place(&mut buf.s);
            blk.l1.forward(&buf.s, &mut buf.z, &mut buf.xt);
            let ct = &step.cond_t[bi * hd..(bi + 1) * hd];
            let uc = &buf.uc[bi * b * hd..(bi + 1) * b * hd];
            for (zrow, ucrow) in buf.z.chunks_exact_mut(hd).zip(uc.chunks_exact(hd)) {
                for ((zv, &u), &t) in zrow.iter_mut().zip(ucrow).zip(ct) {
                    let v = *zv + (u + t);
                    *zv = v * sigmoid(v);
                }
            }
            blk.l2.forward(&buf.z, &mut buf.tmp, &mut buf.xt);
            for (hv, &t) in buf.hh.iter_mut().zip(&buf.tmp) {
                *hv += t;
            }
        }
        buf.s.copy_from_slice(&buf.hh);
        silu_in_place(&mut buf.s);
        d.out.forward(&buf.s, &mut buf.eps, &mut buf.xt);
        for (x, &e) in a.iter_mut().zip(&buf.eps) {
            *x = sched.ddim_step(*x, e, step.tau, step.prev);
        }
    }
    a
}

/// [`crate::student::model::sinusoidal`] for one step, as a plain vector.
fn sinusoidal(k: f32, dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(10000f32.ln()) * i as f32 / (half.max(2) - 1) as f32).exp())
        .collect();
    let mut out: Vec<f32> = freqs.iter().map(|w| (k * w).sin()).collect();
    out.extend(freqs.iter().map(|w| (k * w).cos()));
    out
}

impl Controller for FusedStudent {
    fn views(&self) -> ViewSet {
        ViewSet::of(&[View::Student])
    }
    fn act(&mut self, env: &WorkerEnv<'_>, reset: &[bool]) -> PolicyResult<Vec<f32>> {
        FusedStudent::act(self, env.view(View::Student), reset)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use codimad_sim::rng::SimRng;

    #[test]
    fn dense_matches_a_naive_product_for_every_row_count() {
        // y = W x + b computed naively in f64, against the panel kernel for
        // 1..=9 rows (every remainder of ROWS) and an output width that is
        // not a multiple of PANEL.
        let (out, inp) = (13, 21);
        let mut rng = SimRng::new(3);
        let w: Vec<f32> = (0..out * inp).map(|_| rng.normal_f32()).collect();
        let bias: Vec<f32> = (0..out).map(|_| rng.normal_f32()).collect();
        let d = Dense::new(&w, Some(&bias), out, inp);
        let mut xt = Vec::new();
        for rows in 1..=9 {
            let x: Vec<f32> = (0..rows * inp).map(|_| rng.normal_f32()).collect();
            let mut y = vec![0.0f32; rows * out];
            d.forward(&x, &mut y, &mut xt);
            for r in 0..rows {
                for o in 0..out {
                    let want: f64 = bias[o] as f64
                        + (0..inp)
                            .map(|i| w[o * inp + i] as f64 * x[r * inp + i] as f64)
                            .sum::<f64>();
                    let got = y[r * out + o] as f64;
                    assert!(
                        (got - want).abs() < 1e-4,
                        "rows {rows} r {r} o {o}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn exp_is_within_1e7_of_f64_exp() {
        // Reference: f64::exp, every 1e-4 over [−80, 80]; then the clamp.
        let mut worst = 0.0f64;
        for i in -800_000..=800_000 {
            let x = i as f32 * 1e-4;
            let want = (x as f64).exp();
            worst = worst.max(((exp(x) as f64 - want) / want).abs());
        }
        assert!(worst < 1e-7, "max relative error {worst:e}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(f32::NAN).is_nan());
        assert_eq!(sigmoid(200.0), 1.0);
        assert!(sigmoid(-200.0) > 0.0 && sigmoid(-200.0) < 2e-35);
    }

    #[test]
    fn sinusoidal_matches_the_candle_embedding() {
        let t = crate::student::model::sinusoidal(&[37.0], 128).unwrap();
        let want = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(sinusoidal(37.0, 128), want);
    }
}
