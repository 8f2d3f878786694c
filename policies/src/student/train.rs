//! Stage 3: training a student on an oracle dataset, the EMA weights, and
//! the deployable policy (`StudentPolicy`).

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use codimad_sim::rng::SimRng;
use codimad_sim::{CELLS, GRID};
use serde::{Deserialize, Serialize};

use crate::error::{io_err, PolicyError, PolicyResult};
use crate::files::{save_vars, write_atomic, write_json_atomic};
use crate::nn::init_seeded;
use crate::optim::{AdamParams, AdamW};
use crate::student::dataset::{ActionStats, Dataset};
use crate::student::model::{
    diffusion_loss_rows, sample_actions, BcHead, InitialNoise, NoiseMode, NoisePredictor,
    NoiseSpec, StudentConfig, StudentEncoder, StudentKind, StudentObs,
};
use crate::student::schedule::Schedule;

/// The networks of one student.
pub struct StudentNet {
    /// Which student.
    pub kind: StudentKind,
    /// Encoder (CNN, and GRU unless no-RNN).
    pub encoder: StudentEncoder,
    /// Diffusion head (CoDiMAD variants).
    pub eps: Option<NoisePredictor>,
    /// MSE head (BC-RNN).
    pub bc: Option<BcHead>,
}

impl StudentNet {
    /// Builds the networks of `kind` in `vb`.
    pub fn new(kind: StudentKind, cfg: &StudentConfig, vb: VarBuilder) -> PolicyResult<Self> {
        Ok(Self {
            kind,
            encoder: StudentEncoder::new(kind, cfg, vb.pp("encoder"))?,
            eps: if kind.diffusion() {
                Some(NoisePredictor::new(cfg, vb.pp("eps"))?)
            } else {
                None
            },
            bc: if kind.diffusion() {
                None
            } else {
                Some(BcHead::new(cfg, vb.pp("bc"))?)
            },
        })
    }
}

/// `student.json` beside the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StudentMeta {
    /// Which student.
    pub kind: StudentKind,
    /// Hyperparameters.
    pub config: StudentConfig,
    /// Action z-score statistics of the dataset (denormalisation).
    pub action_stats: ActionStats,
    /// The env config of the dataset.
    pub env: codimad_sim::EnvConfig,
    /// Training seed.
    pub seed: u64,
    /// Dataset folder and oracle hash it was trained on.
    pub dataset: String,
    /// Oracle hash of the dataset.
    pub oracle_hash: String,
    /// The epoch whose EMA weights were saved (the best held-out one with
    /// `keep_best`, else the last); absent in students trained before it was kept.
    #[serde(default)]
    pub epoch: Option<usize>,
}

/// One epoch's summary (one line of `metrics.jsonl`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Mean training loss.
    pub loss: f64,
    /// Mean loss on the held-out episodes (the EMA weights, no augmentation);
    /// `None` when nothing is held out.
    pub heldout_loss: Option<f64>,
    /// The same with the ego-velocity channel blanked: how much the student
    /// leans on that channel (the copycat shortcut).
    pub heldout_loss_blank_vel: Option<f64>,
    /// Optimiser steps so far.
    pub steps: usize,
    /// Wall seconds of the epoch.
    pub seconds: f64,
    /// Training samples (robot-steps) per second.
    pub samples_per_s: f64,
}

/// Seed salts of the training streams.
const SHUFFLE_SALT: u64 = 0x5717_DE47;
/// The held-out loss draws its diffusion noise from this fixed stream, so
/// epochs are compared on the same noise.
const HELDOUT_SEED: u64 = 0x4E1D_0D75;

/// A training window: `len` consecutive rows from `start`, after `pre`
/// burn-in rows of the same sequence.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Window {
    start: usize,
    len: usize,
    pre: usize,
}

/// The dataset cut into windows, split into training and held-out episodes.
struct Prepared<'a> {
    data: &'a Dataset,
    /// Z-scored actions `[R, 2]`.
    norm: Vec<f32>,
    train: Vec<Window>,
    held: Vec<Window>,
    /// Steps per window (1 without a GRU).
    w: usize,
    /// The velocity channel's basis `(u, w)` per cell.
    basis: Vec<(f32, f32)>,
}

impl<'a> Prepared<'a> {
    fn new(data: &'a Dataset, kind: StudentKind, cfg: &StudentConfig) -> Self {
        let st = &data.manifest.action_stats;
        let norm = data
            .action
            .chunks(2)
            .flat_map(|a| {
                [
                    (a[0] - st.mean[0]) / st.std[0],
                    (a[1] - st.mean[1]) / st.std[1],
                ]
            })
            .collect();
        let mut seqs: Vec<(usize, usize)> = Vec::new();
        let mut start = 0;
        for i in 1..=data.rows() {
            if i == data.rows() || data.seq[i] != data.seq[start] {
                seqs.push((start, i - start));
                start = i;
            }
        }
        let w = if kind.recurrent() {
            cfg.window.max(1)
        } else {
            1
        };
        let burn = if kind.recurrent() { cfg.burn_in } else { 0 };
        // Episodes are the sequences' ids divided by N; the last ones are held out.
        let n = data.manifest.n_robots.max(1) as u32;
        let episodes = data.manifest.episodes_kept;
        let held_eps = (episodes as f64 * cfg.holdout.clamp(0.0, 0.5)).floor() as u32;
        let first_held = data
            .seq
            .iter()
            .max()
            .map_or(0, |&m| m / n + 1)
            .saturating_sub(held_eps);
        let (mut train, mut held) = (Vec::new(), Vec::new());
        for &(s, len) in &seqs {
            let dst = if data.seq[s] / n >= first_held && held_eps > 0 {
                &mut held
            } else {
                &mut train
            };
            for j in 0..len.div_ceil(w) {
                let off = j * w;
                dst.push(Window {
                    start: s + off,
                    len: (len - off).min(w),
                    pre: burn.min(off),
                });
            }
        }
        let half = GRID as f32 / 2.0;
        let basis = (0..CELLS)
            .map(|k| {
                let (row, col) = (k / GRID, k % GRID);
                (
                    (col as f32 + 0.5 - half) / half,
                    (half - row as f32 - 0.5) / half,
                )
            })
            .collect();
        Self {
            data,
            norm,
            train,
            held,
            w,
            basis,
        }
    }
}

/// How the velocity channel of a batch's rows is altered.
enum VelInput<'a> {
    /// As recorded.
    Asis,
    /// Training augmentation drawn from the generator.
    Augment(&'a StudentConfig),
    /// Blanked (zeros).
    Blank,
}

/// Copies row `r`'s observation into `obs`, altering the velocity channel.
fn push_row(obs: &mut Vec<f32>, p: &Prepared, r: usize, vel: &VelInput, rng: &mut SimRng) {
    let at = obs.len();
    obs.extend_from_slice(&p.data.obs[r * 4 * CELLS..(r + 1) * 4 * CELLS]);
    let ch = &mut obs[at + CELLS..at + 2 * CELLS];
    match vel {
        VelInput::Asis => {}
        VelInput::Blank => ch.fill(0.0),
        VelInput::Augment(cfg) => {
            if cfg.vel_dropout > 0.0 && rng.unit_f32() < cfg.vel_dropout {
                ch.fill(0.0);
            } else if cfg.vel_noise > 0.0 {
                let (dx, dy) = (
                    rng.normal_f32() * cfg.vel_noise,
                    rng.normal_f32() * cfg.vel_noise,
                );
                for (f, &(u, w)) in ch.iter_mut().zip(&p.basis) {
                    *f += dx * u + dy * w;
                }
            }
        }
    }
}

/// The mean loss of the windows `mb` (burn-in first, then `w` steps).
fn batch_loss(
    net: &StudentNet,
    sched: &Schedule,
    cfg: &StudentConfig,
    p: &Prepared,
    mb: &[Window],
    vel: &VelInput,
    rng: &mut SimRng,
) -> PolicyResult<(Tensor, usize)> {
    let dev = Device::Cpu;
    let b = mb.len();
    let mut h = Tensor::zeros((b, net.encoder.hidden()), DType::F32, &dev)?;
    let bmax = mb.iter().map(|w| w.pre).max().unwrap_or(0);
    for k in 0..bmax {
        let mut obs = Vec::with_capacity(b * 4 * CELLS);
        let mut mask = Vec::with_capacity(b);
        for win in mb {
            let lead = bmax - win.pre;
            let (row, m) = if k < lead {
                (win.start, 0.0)
            } else {
                (win.start - (bmax - k), (k > lead) as u8 as f32)
            };
            push_row(&mut obs, p, row, vel, rng);
            mask.push(m);
        }
        let (_, h2) = net.encoder.step(
            &StudentObs::from_student_view(obs, b)?,
            &h,
            &Tensor::from_vec(mask, (b, 1), &dev)?,
        )?;
        h = h2.detach();
    }
    let mut losses = Vec::with_capacity(p.w);
    let mut samples = 0;
    for step in 0..p.w {
        // Windows shorter than w repeat their last row with zero loss weight.
        let mut obs = Vec::with_capacity(b * 4 * CELLS);
        let (mut a0, mut valid, mut mask) = (
            Vec::with_capacity(2 * b),
            Vec::with_capacity(b),
            Vec::with_capacity(b),
        );
        for win in mb {
            let r = win.start + step.min(win.len - 1);
            push_row(&mut obs, p, r, vel, rng);
            a0.extend_from_slice(&p.norm[2 * r..2 * r + 2]);
            valid.push((step < win.len) as u8 as f32);
            mask.push(if step == 0 && win.pre == 0 {
                0.0f32
            } else {
                1.0
            });
        }
        samples += valid.iter().filter(|&&v| v > 0.0).count();
        let mask = Tensor::from_vec(mask, (b, 1), &dev)?;
        let (c, h2) = net
            .encoder
            .step(&StudentObs::from_student_view(obs, b)?, &h, &mask)?;
        h = h2;
        let valid = Tensor::from_vec(valid, b, &dev)?;
        let l = match (&net.eps, &net.bc) {
            (Some(eps), _) => diffusion_loss_rows(eps, sched, &a0, &c, rng, cfg.alpha_weighting)?,
            (None, Some(bc)) => (bc.forward(&c)? - Tensor::from_vec(a0, (b, 2), &dev)?)?
                .sqr()?
                .sum(1)?,
            _ => return Err(PolicyError::Config("a student has exactly one head".into())),
        };
        let n = valid.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
        losses.push(((l * &valid)?.sum_all()? / n)?);
    }
    Ok((Tensor::stack(&losses, 0)?.mean_all()?, samples))
}

/// Windows per minibatch.
fn per_batch(cfg: &StudentConfig, p: &Prepared) -> usize {
    (cfg.batch / p.w).max(1)
}

/// Mean loss of `net` over the held-out windows (fixed noise stream).
fn heldout_loss(
    net: &StudentNet,
    sched: &Schedule,
    cfg: &StudentConfig,
    p: &Prepared,
    vel: VelInput,
) -> PolicyResult<Option<f64>> {
    if p.held.is_empty() {
        return Ok(None);
    }
    let mut rng = SimRng::new(HELDOUT_SEED);
    let (mut sum, mut nb) = (0.0f64, 0usize);
    for mb in p.held.chunks(per_batch(cfg, p)) {
        let (l, _) = batch_loss(net, sched, cfg, p, mb, &vel, &mut rng)?;
        sum += l.to_scalar::<f32>()? as f64;
        nb += 1;
    }
    Ok(Some(sum / nb.max(1) as f64))
}

/// What a killed run resumes from (`train-state/state.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct TrainState {
    kind: StudentKind,
    config: StudentConfig,
    seed: u64,
    rows: usize,
    oracle_hash: String,
    epoch: usize,
    steps: usize,
    rng: [u64; 4],
    order: Vec<usize>,
    history: Vec<EpochStats>,
    /// Epoch and held-out loss of `train-state/best.safetensors`.
    #[serde(default)]
    best: Option<(usize, f64)>,
}

/// The networks, their EMA copy and the optimiser of one run.
struct Run {
    vm: VarMap,
    ema: VarMap,
    net: StudentNet,
    ema_net: StudentNet,
    opt: AdamW,
}

impl Run {
    fn new(kind: StudentKind, cfg: &StudentConfig, seed: u64) -> PolicyResult<Self> {
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let net = StudentNet::new(kind, cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        init_seeded(&vm, seed, &[])?;
        let ema = VarMap::new();
        let ema_net = StudentNet::new(kind, cfg, VarBuilder::from_varmap(&ema, DType::F32, &dev))?;
        copy_vars(&vm, &ema, 0.0)?;
        let opt = AdamW::new(&vm, AdamParams::new(cfg.lr, cfg.weight_decay))?;
        Ok(Self {
            vm,
            ema,
            net,
            ema_net,
            opt,
        })
    }

    fn save(&self, dir: &Path, state: &TrainState) -> PolicyResult<()> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        for (name, vm) in [("weights", &self.vm), ("ema", &self.ema)] {
            save_vars(vm, &dir.join(format!("{name}.safetensors")))?;
        }
        write_atomic(&dir.join("adam.safetensors"), |tmp| self.opt.save(tmp))?;
        // The state is written last: it names a complete checkpoint.
        write_json_atomic(&dir.join("state.json"), state)
    }

    fn load(&mut self, dir: &Path) -> PolicyResult<()> {
        for (name, vm) in [("weights", &mut self.vm), ("ema", &mut self.ema)] {
            let path = dir.join(format!("{name}.safetensors"));
            vm.load(&path).map_err(|e| PolicyError::BadFile {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        }
        self.opt.load(&dir.join("adam.safetensors"))
    }
}

/// Reads a resumable state of the same run from `dir`, if there is one.
fn read_state(dir: &Path, fresh: &TrainState) -> Option<TrainState> {
    let text = std::fs::read_to_string(dir.join("state.json")).ok()?;
    let s: TrainState = serde_json::from_str(&text).ok()?;
    // More epochs continue a run: the epoch count is not an input of the
    // epochs already done.
    let cfg = StudentConfig {
        epochs: fresh.config.epochs,
        ..s.config.clone()
    };
    let same = s.kind == fresh.kind
        && cfg == fresh.config
        && s.seed == fresh.seed
        && s.rows == fresh.rows
        && s.oracle_hash == fresh.oracle_hash;
    same.then_some(s)
}

/// Trains a student on `data`; writes `student.safetensors` (EMA weights),
/// `student.json` and `metrics.jsonl` (train and held-out loss per epoch)
/// into `out`. Every epoch ends with a checkpoint in `out/train-state/`;
/// with `resume`, a run of the same inputs continues from it exactly (the
/// optimiser's moments and the generators included).
#[allow(clippy::too_many_arguments)]
pub fn train_student(
    data: &Dataset,
    dataset_dir: &Path,
    kind: StudentKind,
    cfg: &StudentConfig,
    seed: u64,
    out: &Path,
    resume: bool,
    on_epoch: &mut dyn FnMut(&EpochStats),
) -> PolicyResult<()> {
    if data.rows() == 0 {
        return Err(PolicyError::Config(
            "the dataset has no rows (no episode was kept)".into(),
        ));
    }
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let p = Prepared::new(data, kind, cfg);
    let mut run = Run::new(kind, cfg, seed)?;
    let sched = Schedule::new(&cfg.schedule);
    let state_dir = out.join("train-state");
    std::fs::create_dir_all(&state_dir).map_err(io_err(&state_dir))?;
    let fresh = TrainState {
        kind,
        config: cfg.clone(),
        seed,
        rows: data.rows(),
        oracle_hash: data.manifest.oracle_hash.clone(),
        epoch: 0,
        steps: 0,
        rng: SimRng::new(seed ^ SHUFFLE_SALT).state(),
        order: (0..p.train.len()).collect(),
        history: Vec::new(),
        best: None,
    };
    let mut state = match read_state(&state_dir, &fresh).filter(|_| resume) {
        Some(s) => {
            run.load(&state_dir)?;
            s
        }
        None => fresh,
    };
    let mut rng = SimRng::from_state(state.rng);
    let metrics_path = out.join("metrics.jsonl");
    for epoch in state.epoch + 1..=cfg.epochs {
        let t0 = std::time::Instant::now();
        let (loss, samples) = train_epoch(&mut run, &mut state, &mut rng, &p, &sched, cfg)?;
        let secs = t0.elapsed().as_secs_f64();
        let s = EpochStats {
            epoch,
            loss,
            heldout_loss: heldout_loss(&run.ema_net, &sched, cfg, &p, VelInput::Asis)?,
            heldout_loss_blank_vel: heldout_loss(&run.ema_net, &sched, cfg, &p, VelInput::Blank)?,
            steps: state.steps,
            seconds: secs,
            samples_per_s: samples as f64 / secs,
        };
        state.epoch = epoch;
        state.rng = rng.state();
        state.history.push(s.clone());
        if let Some(h) = s
            .heldout_loss
            .filter(|&h| state.best.is_none_or(|(_, b)| h < b))
        {
            save_vars(&run.ema, &state_dir.join("best.safetensors"))?;
            state.best = Some((epoch, h));
        }
        write_metrics(&metrics_path, &state.history)?;
        run.save(&state_dir, &state)?;
        on_epoch(&s);
    }
    write_student(data, dataset_dir, cfg, &run, &state, out)
}

/// One pass over the training windows in a fresh shuffled order; returns
/// the mean mini-batch loss and the samples seen.
fn train_epoch(
    run: &mut Run,
    state: &mut TrainState,
    rng: &mut SimRng,
    p: &Prepared,
    sched: &Schedule,
    cfg: &StudentConfig,
) -> PolicyResult<(f64, usize)> {
    let order = &mut state.order;
    for i in (1..order.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    let (mut loss_sum, mut nb, mut samples) = (0.0f64, 0usize, 0usize);
    let batch: Vec<Window> = order.iter().map(|&k| p.train[k]).collect();
    for mb in batch.chunks(per_batch(cfg, p)) {
        let (loss, n) = batch_loss(&run.net, sched, cfg, p, mb, &VelInput::Augment(cfg), rng)?;
        run.opt.backward_step(&loss)?;
        copy_vars(&run.vm, &run.ema, cfg.ema_decay)?;
        loss_sum += loss.to_scalar::<f32>()? as f64;
        nb += 1;
        samples += n;
        state.steps += 1;
    }
    Ok((loss_sum / nb.max(1) as f64, samples))
}

/// Writes the trained student: the best held-out epoch's EMA weights when
/// `keep_best` (else the last epoch's), and `student.json`.
fn write_student(
    data: &Dataset,
    dataset_dir: &Path,
    cfg: &StudentConfig,
    run: &Run,
    state: &TrainState,
    out: &Path,
) -> PolicyResult<()> {
    let best = state.best.filter(|_| cfg.keep_best);
    let meta = StudentMeta {
        kind: state.kind,
        config: cfg.clone(),
        action_stats: data.manifest.action_stats.clone(),
        env: data.manifest.env.clone(),
        seed: state.seed,
        dataset: dataset_dir.display().to_string(),
        oracle_hash: data.manifest.oracle_hash.clone(),
        epoch: Some(best.map_or(state.epoch, |(e, _)| e)),
    };
    let path = out.join("student.safetensors");
    match best {
        Some(_) => {
            let best = out.join("train-state").join("best.safetensors");
            std::fs::copy(&best, &path).map_err(io_err(&best))?;
        }
        None => save_vars(&run.ema, &path)?,
    }
    write_json_atomic(&out.join("student.json"), &meta)
}

/// Rewrites `metrics.jsonl` with one line per epoch so far.
fn write_metrics(path: &Path, history: &[EpochStats]) -> PolicyResult<()> {
    let mut text = String::new();
    for s in history {
        text.push_str(&serde_json::to_string(s).map_err(|e| PolicyError::Config(e.to_string()))?);
        text.push('\n');
    }
    write_atomic(path, |tmp| std::fs::write(tmp, &text).map_err(io_err(tmp)))
}

/// `dst = decay * dst + (1 - decay) * src` for every variable (by name).
fn copy_vars(src: &VarMap, dst: &VarMap, decay: f64) -> PolicyResult<()> {
    let s = src
        .data()
        .lock()
        .map_err(|_| PolicyError::Config("var map lock poisoned".into()))?;
    let d = dst
        .data()
        .lock()
        .map_err(|_| PolicyError::Config("var map lock poisoned".into()))?;
    for (name, v) in s.iter() {
        let t = d
            .get(name)
            .ok_or_else(|| PolicyError::Config(format!("EMA lacks {name}")))?;
        let nv = if decay == 0.0 {
            v.as_tensor().detach()
        } else {
            ((t.as_tensor() * decay)? + (v.as_tensor().detach() * (1.0 - decay))?)?
        };
        t.set(&nv)?;
    }
    Ok(())
}

/// A trained student for deployment: per-robot hidden state, DDIM sampling
/// from a seeded generator, denormalised actions.
pub struct StudentPolicy {
    net: StudentNet,
    meta: StudentMeta,
    sched: Schedule,
    noise: InitialNoise,
    h: Option<Tensor>,
    _vars: VarMap,
}

impl StudentMeta {
    /// Reads `dir/student.json`.
    pub fn load(dir: &Path) -> PolicyResult<Self> {
        let mp = dir.join("student.json");
        let text = std::fs::read_to_string(&mp).map_err(io_err(&mp))?;
        serde_json::from_str(&text).map_err(|e| PolicyError::BadFile {
            path: mp.clone(),
            reason: e.to_string(),
        })
    }
}

impl StudentPolicy {
    /// Loads `student.safetensors` + `student.json` from `dir`; `seed` seeds the diffusion noise.
    pub fn load(dir: &Path, seed: u64) -> PolicyResult<Self> {
        let meta = StudentMeta::load(dir)?;
        let mut vm = VarMap::new();
        let net = StudentNet::new(
            meta.kind,
            &meta.config,
            VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        )?;
        let wp = dir.join("student.safetensors");
        vm.load(&wp).map_err(|e| PolicyError::BadFile {
            path: wp.clone(),
            reason: e.to_string(),
        })?;
        Ok(Self {
            sched: Schedule::new(&meta.config.schedule),
            net,
            meta,
            noise: InitialNoise::new(seed, NoiseMode::PerStep),
            h: None,
            _vars: vm,
        })
    }

    /// The metadata.
    pub fn meta(&self) -> &StudentMeta {
        &self.meta
    }

    /// When and at what scale the diffusion noise is drawn
    /// ([`NoiseSpec::default`], the paper's, unless set).
    pub fn with_noise(mut self, spec: impl Into<NoiseSpec>) -> Self {
        self.noise.set_spec(spec);
        self
    }

    /// Actions `[B, 2]` in arena units for `B` robots' student views
    /// (`[B, 4, 32, 32]`); `reset[i]` restarts robot i's history.
    pub fn act(&mut self, student_view: &[f32], reset: &[bool]) -> PolicyResult<Vec<f32>> {
        let b = reset.len();
        let dev = Device::Cpu;
        let h = match &self.h {
            Some(h) if h.dims()[0] == b => h.clone(),
            _ => Tensor::zeros((b, self.net.encoder.hidden()), DType::F32, &dev)?,
        };
        let mask: Vec<f32> = reset.iter().map(|&r| if r { 0.0 } else { 1.0 }).collect();
        let obs = StudentObs::from_student_view(student_view.to_vec(), b)?;
        let (c, h2) = self
            .net
            .encoder
            .step(&obs, &h, &Tensor::from_vec(mask, (b, 1), &dev)?)?;
        // Detached: otherwise every step's graph stays reachable from the
        // hidden state, and an evaluation's memory grows with its length
        // (the cpu pipeline's coverage evaluation was killed at 22 GiB).
        self.h = Some(h2.detach());
        let a = match (&self.net.eps, &self.net.bc) {
            (Some(eps), _) => sample_actions(
                eps,
                &self.sched,
                self.meta.config.ddim_steps,
                &c,
                self.noise.draw(reset, None)?,
            )?,
            (None, Some(bc)) => bc.forward(&c)?.flatten_all()?.to_vec1::<f32>()?,
            _ => unreachable!("a student has one head"),
        };
        let st = &self.meta.action_stats;
        Ok(a.chunks(2)
            .flat_map(|x| [x[0] * st.std[0] + st.mean[0], x[1] * st.std[1] + st.mean[1]])
            .collect())
    }
}
