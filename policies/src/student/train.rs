//! Stage 3: training a student on an oracle dataset, the EMA weights, and
//! the deployable policy (`StudentPolicy`).

use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use codimad_sim::rng::SimRng;
use codimad_sim::CELLS;
use serde::{Deserialize, Serialize};

use crate::error::{io_err, PolicyError, PolicyResult};
use crate::mappo::model::write_json_atomic;
use crate::nn::init_seeded;
use crate::student::dataset::{ActionStats, Dataset};
use crate::student::model::{
    diffusion_loss_rows, sample_actions, BcHead, NoisePredictor, StudentConfig, StudentEncoder,
    StudentKind, StudentObs,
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
}

/// One epoch's summary.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch (1-based).
    pub epoch: usize,
    /// Mean training loss.
    pub loss: f64,
    /// Optimiser steps so far.
    pub steps: usize,
    /// Wall seconds of the epoch.
    pub seconds: f64,
    /// Training samples (robot-steps) per second.
    pub samples_per_s: f64,
}

/// Trains a student on `data`; writes `student.safetensors` (EMA weights),
/// `student.json` and `metrics.jsonl` into `out`.
pub fn train_student(
    data: &Dataset,
    dataset_dir: &Path,
    kind: StudentKind,
    cfg: &StudentConfig,
    seed: u64,
    out: &Path,
    on_epoch: &mut dyn FnMut(&EpochStats),
) -> PolicyResult<()> {
    if data.rows() == 0 {
        return Err(PolicyError::Config(
            "the dataset has no rows (no episode was kept)".into(),
        ));
    }
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let net = StudentNet::new(kind, cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    init_seeded(&vm, seed, &[])?;
    let ema = VarMap::new();
    let _ema_net = StudentNet::new(kind, cfg, VarBuilder::from_varmap(&ema, DType::F32, &dev))?;
    copy_vars(&vm, &ema, 0.0)?;
    let vars: Vec<Var> = vm.all_vars();
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr: cfg.lr,
            weight_decay: cfg.weight_decay,
            ..ParamsAdamW::default()
        },
    )?;
    let sched = Schedule::new(&cfg.schedule);
    let st = &data.manifest.action_stats;
    let norm: Vec<f32> = data
        .action
        .chunks(2)
        .flat_map(|a| {
            [
                (a[0] - st.mean[0]) / st.std[0],
                (a[1] - st.mean[1]) / st.std[1],
            ]
        })
        .collect();
    // Sequences: maximal runs of one `seq` id.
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
    let windows: Vec<(usize, usize)> = seqs
        .iter()
        .flat_map(|&(s, len)| (0..len.div_ceil(w)).map(move |j| (s + j * w, (len - j * w).min(w))))
        .collect();
    let mut rng = SimRng::new(seed ^ 0x5717_DE47);
    let mut order: Vec<usize> = (0..windows.len()).collect();
    let metrics_path = out.join("metrics.jsonl");
    let mut metrics = std::fs::File::create(&metrics_path).map_err(io_err(&metrics_path))?;
    let hdim = net.encoder.hidden();
    let mut steps = 0usize;
    for epoch in 1..=cfg.epochs {
        let t0 = std::time::Instant::now();
        for i in (1..order.len()).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        let (mut loss_sum, mut nb, mut samples) = (0.0f64, 0usize, 0usize);
        for mb in order.chunks((cfg.batch / w).max(1)) {
            let b = mb.len();
            let mut h = Tensor::zeros((b, hdim), DType::F32, &dev)?;
            let ones = Tensor::ones((b, 1), DType::F32, &dev)?;
            let mut losses = Vec::with_capacity(w);
            for step in 0..w {
                // Rows of this step; windows shorter than w repeat their last
                // row with zero loss weight.
                let rows: Vec<(usize, bool)> = mb
                    .iter()
                    .map(|&k| {
                        let (s, len) = windows[k];
                        (s + step.min(len - 1), step < len)
                    })
                    .collect();
                let mut obs = Vec::with_capacity(b * 4 * CELLS);
                let mut a0 = Vec::with_capacity(2 * b);
                let mut valid = Vec::with_capacity(b);
                for &(r, v) in &rows {
                    obs.extend_from_slice(&data.obs[r * 4 * CELLS..(r + 1) * 4 * CELLS]);
                    a0.extend_from_slice(&norm[2 * r..2 * r + 2]);
                    valid.push(v as u8 as f32);
                }
                samples += valid.iter().filter(|&&v| v > 0.0).count();
                let (c, h2) =
                    net.encoder
                        .step(&StudentObs::from_student_view(obs, b)?, &h, &ones)?;
                h = h2;
                let valid = Tensor::from_vec(valid, b, &dev)?;
                let l = match (&net.eps, &net.bc) {
                    (Some(eps), _) => {
                        diffusion_loss_rows(eps, &sched, &a0, &c, &mut rng, cfg.alpha_weighting)?
                    }
                    (None, Some(bc)) => {
                        let a = Tensor::from_vec(a0, (b, 2), &dev)?;
                        (bc.forward(&c)? - a)?.sqr()?.sum(1)?
                    }
                    _ => unreachable!("a student has one head"),
                };
                losses.push(
                    ((l * &valid)?.sum_all()?
                        / valid.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64)?,
                );
            }
            let loss = (Tensor::stack(&losses, 0)?.mean_all())?;
            opt.backward_step(&loss)?;
            copy_vars(&vm, &ema, cfg.ema_decay)?;
            loss_sum += loss.to_scalar::<f32>()? as f64;
            nb += 1;
            steps += 1;
        }
        let secs = t0.elapsed().as_secs_f64();
        let s = EpochStats {
            epoch,
            loss: loss_sum / nb.max(1) as f64,
            steps,
            seconds: secs,
            samples_per_s: samples as f64 / secs,
        };
        use std::io::Write;
        writeln!(
            metrics,
            "{}",
            serde_json::to_string(&s).map_err(|e| PolicyError::Config(e.to_string()))?
        )
        .map_err(io_err(&metrics_path))?;
        on_epoch(&s);
    }
    let meta = StudentMeta {
        kind,
        config: cfg.clone(),
        action_stats: st.clone(),
        env: data.manifest.env.clone(),
        seed,
        dataset: dataset_dir.display().to_string(),
        oracle_hash: data.manifest.oracle_hash.clone(),
    };
    let tmp = out.join(".student.safetensors.tmp");
    ema.save(&tmp)?;
    let path = out.join("student.safetensors");
    std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
    write_json_atomic(&out.join("student.json"), &meta)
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
    rng: SimRng,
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
            rng: SimRng::new(seed),
            h: None,
            _vars: vm,
        })
    }

    /// The metadata.
    pub fn meta(&self) -> &StudentMeta {
        &self.meta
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
                &mut self.rng,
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
