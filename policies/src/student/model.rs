//! The student networks: an encoder that can only see the student view, a
//! residual-MLP noise predictor, the MSE head of BC-RNN, and DDIM sampling.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{linear, Linear, VarBuilder};
use codimad_sim::{CELLS, GRID};
use serde::{Deserialize, Serialize};

use codimad_sim::rng::SimRng;

use crate::error::{PolicyError, PolicyResult};
use crate::nn::{EncoderConfig, GruCell, Mlp, PatchEncoder};
use crate::student::schedule::{Schedule, ScheduleConfig};

/// Which student.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StudentKind {
    /// CNN-GRU encoder + conditional DDPM (the paper's method).
    Codimad,
    /// The same encoder with an MLP head trained by MSE.
    BcRnn,
    /// The diffusion head on a one-frame encoder (no GRU).
    CodimadNoRnn,
}

impl std::str::FromStr for StudentKind {
    type Err = crate::PolicyError;
    fn from_str(s: &str) -> Result<Self, crate::PolicyError> {
        match s {
            "codimad" => Ok(Self::Codimad),
            "bc-rnn" => Ok(Self::BcRnn),
            "codimad-no-rnn" => Ok(Self::CodimadNoRnn),
            o => Err(PolicyError::Config(format!(
                "unknown student `{o}` (codimad, bc-rnn, codimad-no-rnn)"
            ))),
        }
    }
}

impl StudentKind {
    /// The CLI name: `codimad`, `bc-rnn`, `codimad-no-rnn`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Codimad => "codimad",
            Self::BcRnn => "bc-rnn",
            Self::CodimadNoRnn => "codimad-no-rnn",
        }
    }

    /// Whether the encoder has a GRU.
    pub fn recurrent(self) -> bool {
        !matches!(self, Self::CodimadNoRnn)
    }

    /// Whether the head is the diffusion model.
    pub fn diffusion(self) -> bool {
        !matches!(self, Self::BcRnn)
    }
}

/// Student hyperparameters (defaults: the paper's where it gives them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StudentConfig {
    /// Image encoder.
    pub encoder: EncoderConfig,
    /// Width of the conditioning embedding, GRU and residual blocks (paper: 128).
    pub hidden: usize,
    /// Residual MLP blocks of the noise predictor (paper: 3).
    pub blocks: usize,
    /// Noise schedule.
    pub schedule: ScheduleConfig,
    /// DDIM steps K at inference (paper: 20).
    pub ddim_steps: usize,
    /// Weight the loss by (1 - alpha_bar_k) (paper Eq. 4).
    pub alpha_weighting: bool,
    /// AdamW learning rate (paper: 1e-4).
    pub lr: f64,
    /// AdamW weight decay (PyTorch's AdamW default, 0.01).
    pub weight_decay: f64,
    /// EMA decay of the evaluated weights (paper: 0.99).
    pub ema_decay: f64,
    /// Epochs over the dataset (paper: 50).
    pub epochs: usize,
    /// Robot-steps per batch (paper: 128): `batch / window` windows of
    /// `window` consecutive steps (at least one window).
    pub batch: usize,
    /// Steps per training window (BPTT length).
    pub window: usize,
    /// Steps of the sequence before each window run through the GRU without
    /// loss to warm its hidden state (0: every window starts from a zero
    /// state, as deployment does only at an episode's start).
    pub burn_in: usize,
    /// Share of the dataset's episodes (the last ones) held out for the
    /// per-epoch held-out loss; they are not trained on.
    pub holdout: f64,
    /// Std of a velocity offset, in units of `max_speed`, added to the
    /// ego-velocity channel of every training row (the field stays linear):
    /// against copying the previous action out of that channel.
    pub vel_noise: f32,
    /// Probability of blanking the ego-velocity channel of a training row.
    pub vel_dropout: f32,
    /// Save the EMA weights of the epoch with the lowest held-out loss
    /// instead of the last epoch's (early stopping; no effect without a
    /// held-out set).
    pub keep_best: bool,
}

impl Default for StudentConfig {
    fn default() -> Self {
        Self {
            encoder: EncoderConfig::default(),
            hidden: 128,
            blocks: 3,
            schedule: ScheduleConfig::default(),
            ddim_steps: 20,
            alpha_weighting: true,
            lr: 1e-4,
            weight_decay: 0.01,
            ema_decay: 0.99,
            epochs: 50,
            batch: 128,
            window: 10,
            burn_in: 0,
            holdout: 0.05,
            vel_noise: 0.0,
            vel_dropout: 0.0,
            keep_best: true,
        }
    }
}

/// A batch of student observations `[B, 4, 32, 32]`.
///
/// The only constructor takes the *student view*; the oracle's streams have
/// other channel counts and are rejected, so an oracle channel cannot reach
/// a student encoder by mistake.
#[derive(Debug, Clone)]
pub struct StudentObs(Tensor);

impl StudentObs {
    /// Student channels per robot.
    pub const CHANNELS: usize = 4;

    /// Wraps `batch` student observations laid out `[B, 4, 32, 32]`.
    pub fn from_student_view(data: Vec<f32>, batch: usize) -> PolicyResult<Self> {
        let want = batch * Self::CHANNELS * CELLS;
        if data.len() != want {
            return Err(PolicyError::Config(format!(
                "student observations must be [B, 4, 32, 32]: expected {want} values for B = {batch}, got {}",
                data.len()
            )));
        }
        Ok(Self(Tensor::from_vec(
            data,
            (batch, Self::CHANNELS, GRID, GRID),
            &Device::Cpu,
        )?))
    }

    /// Batch size.
    pub fn batch(&self) -> usize {
        self.0.dims()[0]
    }
}

/// Patch encoder on the student view, then (optionally) a GRU.
pub struct StudentEncoder {
    patch: PatchEncoder,
    gru: Option<GruCell>,
    hidden: usize,
}

impl StudentEncoder {
    /// The encoder of `kind`.
    pub fn new(kind: StudentKind, cfg: &StudentConfig, vb: VarBuilder) -> PolicyResult<Self> {
        let enc = EncoderConfig {
            hidden: cfg.hidden,
            ..cfg.encoder.clone()
        };
        Ok(Self {
            patch: PatchEncoder::new(StudentObs::CHANNELS, &enc, vb.pp("cnn"))?,
            gru: if kind.recurrent() {
                Some(GruCell::new(cfg.hidden, cfg.hidden, vb.pp("gru"))?)
            } else {
                None
            },
            hidden: cfg.hidden,
        })
    }

    /// One step: conditioning embedding `c [B, H]` and the next hidden
    /// state (`h` is reset where `mask` is 0; ignored without a GRU).
    pub fn step(
        &self,
        obs: &StudentObs,
        h: &Tensor,
        mask: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let f = self.patch.forward(&obs.0)?;
        match &self.gru {
            Some(g) => {
                let h2 = g.step(&f, h, mask)?;
                Ok((h2.clone(), h2))
            }
            None => Ok((f, h.clone())),
        }
    }

    /// Width of `c` and `h`.
    pub fn hidden(&self) -> usize {
        self.hidden
    }
}

/// Sinusoidal embedding of diffusion steps `k` (`[B]`) into `dim` features:
/// `[sin(k ω_i), cos(k ω_i)]`, `ω_i = 10000^(−i/(dim/2 − 1))`.
pub fn sinusoidal(k: &[f32], dim: usize) -> candle_core::Result<Tensor> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(10000f32.ln()) * i as f32 / (half.max(2) - 1) as f32).exp())
        .collect();
    let mut out = Vec::with_capacity(k.len() * dim);
    for &t in k {
        out.extend(freqs.iter().map(|w| (t * w).sin()));
        out.extend(freqs.iter().map(|w| (t * w).cos()));
    }
    Tensor::from_vec(out, (k.len(), 2 * half), &Device::Cpu)
}

/// ε̂(a^(k), k, c): input projection, three residual blocks each receiving
/// the fused conditioning (c + t_k), output projection to R².
pub struct NoisePredictor {
    inp: Linear,
    temb: Mlp,
    blocks: Vec<(Linear, Linear, Linear)>,
    out: Linear,
    hidden: usize,
}

fn silu(x: &Tensor) -> candle_core::Result<Tensor> {
    x * candle_nn::ops::sigmoid(x)?
}

impl NoisePredictor {
    /// A predictor of width `cfg.hidden` with `cfg.blocks` residual blocks.
    pub fn new(cfg: &StudentConfig, vb: VarBuilder) -> PolicyResult<Self> {
        let h = cfg.hidden;
        let blocks = (0..cfg.blocks)
            .map(|i| {
                let b = vb.pp(format!("block{i}"));
                Ok((
                    linear(h, h, b.pp("l1"))?,
                    linear(h, h, b.pp("cond"))?,
                    linear(h, h, b.pp("l2"))?,
                ))
            })
            .collect::<PolicyResult<Vec<_>>>()?;
        Ok(Self {
            inp: linear(2, h, vb.pp("inp"))?,
            temb: Mlp::new(&[h, h, h], vb.pp("temb"))?,
            blocks,
            out: linear(h, 2, vb.pp("out"))?,
            hidden: h,
        })
    }

    /// `a [B, 2]`, `k` (B diffusion steps), `c [B, H]` -> ε̂ `[B, 2]`.
    pub fn forward(&self, a: &Tensor, k: &[f32], c: &Tensor) -> candle_core::Result<Tensor> {
        let t = self.temb.forward(&sinusoidal(k, self.hidden)?)?;
        let cond = (c + t)?;
        let mut h = self.inp.forward(a)?;
        for (l1, lc, l2) in &self.blocks {
            let z = (l1.forward(&silu(&h)?)? + lc.forward(&cond)?)?;
            h = (&h + l2.forward(&silu(&z)?)?)?;
        }
        self.out.forward(&silu(&h)?)
    }
}

/// BC-RNN's deterministic head: MLP `c -> H -> H -> 2`.
pub struct BcHead(Mlp);

impl BcHead {
    /// The head.
    pub fn new(cfg: &StudentConfig, vb: VarBuilder) -> PolicyResult<Self> {
        Ok(Self(Mlp::new(
            &[cfg.hidden, cfg.hidden, cfg.hidden, 2],
            vb,
        )?))
    }

    /// `c [B, H]` -> normalised action `[B, 2]`.
    pub fn forward(&self, c: &Tensor) -> candle_core::Result<Tensor> {
        self.0.forward(c)
    }
}

/// DDIM (η = 0) over K uniformly spaced steps, for a batch of 2D actions,
/// from the initial noise `init` (`[B * 2]`, drawn by the caller from a
/// seeded generator); `eps(a, k)` returns ε̂ for the batch at step `k`.
pub fn ddim_sample(
    schedule: &Schedule,
    k_steps: usize,
    init: Vec<f32>,
    mut eps: impl FnMut(&[f32], usize) -> PolicyResult<Vec<f32>>,
) -> PolicyResult<Vec<f32>> {
    let taus = schedule.ddim_timesteps(k_steps);
    let mut a = init;
    for j in (1..taus.len()).rev() {
        let (tau, prev) = (taus[j], taus[j - 1]);
        let e = eps(&a, tau)?;
        for (x, ei) in a.iter_mut().zip(&e) {
            *x = schedule.ddim_step(*x, *ei, tau, prev);
        }
    }
    Ok(a)
}

/// The paper's training loss (Eq. 4) averaged over a batch; see
/// [`diffusion_loss_rows`].
pub fn diffusion_loss(
    pred: &NoisePredictor,
    schedule: &Schedule,
    a0: &[f32],
    c: &Tensor,
    rng: &mut SimRng,
    weighting: bool,
) -> candle_core::Result<Tensor> {
    diffusion_loss_rows(pred, schedule, a0, c, rng, weighting)?.mean_all()
}

/// The paper's training loss (Eq. 4) per row: for each row draw
/// `k ~ U{1..T}` and `ε ~ N(0, I)`, noise `a0` to `a_k = √ᾱ_k a0 + √(1−ᾱ_k) ε`
/// and return `w_k ‖ε − ε̂(a_k, k, c)‖²` (`[B]`) with `w_k = 1 − ᾱ_k` (or 1).
pub fn diffusion_loss_rows(
    pred: &NoisePredictor,
    schedule: &Schedule,
    a0: &[f32],
    c: &Tensor,
    rng: &mut SimRng,
    weighting: bool,
) -> candle_core::Result<Tensor> {
    let b = a0.len() / 2;
    let t = schedule.steps();
    let mut ak = Vec::with_capacity(2 * b);
    let mut eps = Vec::with_capacity(2 * b);
    let mut ks = Vec::with_capacity(b);
    let mut w = Vec::with_capacity(b);
    for i in 0..b {
        let k = 1 + (rng.next_u64() % t as u64) as usize;
        let ab = schedule.alpha_bar[k];
        for d in 0..2 {
            let e = rng.normal_f32();
            eps.push(e);
            ak.push((ab.sqrt() * a0[2 * i + d] as f64 + (1.0 - ab).sqrt() * e as f64) as f32);
        }
        ks.push(k as f32);
        w.push(if weighting { (1.0 - ab) as f32 } else { 1.0 });
    }
    let dev = Device::Cpu;
    let ak = Tensor::from_vec(ak, (b, 2), &dev)?;
    let eps = Tensor::from_vec(eps, (b, 2), &dev)?;
    let w = Tensor::from_vec(w, b, &dev)?;
    let e_hat = pred.forward(&ak, &ks, c)?;
    (eps - e_hat)?.sqr()?.sum(1)? * w
}

/// When a diffusion student draws the initial DDIM noise of a robot.
///
/// DDIM is deterministic given its initial noise, and the noise picks the
/// mode (paper, Sec. III-D), so drawing it afresh at every control step lets
/// a robot switch between modes from one step to the next.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseMode {
    /// Fresh noise at every step (the paper's Algorithm 1; the default).
    #[default]
    PerStep,
    /// One draw per robot and episode, kept until `reset` restarts that robot.
    PerEpisode,
}

impl std::str::FromStr for NoiseMode {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self, PolicyError> {
        match s {
            "per-step" => Ok(Self::PerStep),
            "per-episode" => Ok(Self::PerEpisode),
            o => Err(PolicyError::Config(format!(
                "unknown noise mode `{o}` (per-step, per-episode)"
            ))),
        }
    }
}

/// The initial DDIM noise of B robots, drawn from a seeded stream.
///
/// Both modes take the same draws at every call (`2 B`, or `2 team` for
/// one robot of a team), so a call gets the same fresh noise in both, and
/// [`NoiseMode::PerEpisode`] only keeps a robot's earlier pair while its
/// episode goes on.
#[derive(Debug, Clone)]
pub struct InitialNoise {
    rng: SimRng,
    spec: NoiseSpec,
    held: Vec<f32>,
}

/// How a diffusion student draws its initial DDIM noise: when
/// ([`NoiseMode`]) and at what scale.
///
/// The scale multiplies every standard-normal draw. 1 is the paper's
/// sampler; below 1 the samples come from nearer the modes of the learned
/// action distribution (the "low-temperature" sampling of diffusion
/// planners), and 0 makes the student deterministic (DDIM with η = 0 from
/// the zero vector). docs/student.md, "Sampling temperature".
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseSpec {
    mode: NoiseMode,
    scale: f32,
}

impl Default for NoiseSpec {
    fn default() -> Self {
        Self {
            mode: NoiseMode::PerStep,
            scale: 1.0,
        }
    }
}

impl From<NoiseMode> for NoiseSpec {
    fn from(mode: NoiseMode) -> Self {
        Self {
            mode,
            ..Self::default()
        }
    }
}

impl NoiseSpec {
    /// `mode` at `scale`, which must be finite and at least 0.
    pub fn new(mode: NoiseMode, scale: f32) -> PolicyResult<Self> {
        if !(scale.is_finite() && scale >= 0.0) {
            return Err(PolicyError::Config(format!(
                "the noise scale must be a finite number ≥ 0, got {scale}"
            )));
        }
        Ok(Self { mode, scale })
    }

    /// When the noise is drawn.
    pub fn mode(&self) -> NoiseMode {
        self.mode
    }

    /// What every draw is multiplied by.
    pub fn scale(&self) -> f32 {
        self.scale
    }

    /// The paper's sampler: fresh noise at every step, at scale 1.
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }
}

impl InitialNoise {
    /// A stream seeded with `seed`.
    pub fn new(seed: u64, spec: impl Into<NoiseSpec>) -> Self {
        Self {
            rng: SimRng::new(seed),
            spec: spec.into(),
            held: Vec::new(),
        }
    }

    /// Sets the mode and scale; the next call starts every robot afresh.
    pub fn set_spec(&mut self, spec: impl Into<NoiseSpec>) {
        self.spec = spec.into();
        self.held.clear();
    }

    /// `[B, 2]` noise for the `B = reset.len()` robots. With
    /// `slot = Some((robot, team))` it is one robot of a team (`B = 1`): it
    /// draws the whole team's noise and keeps robot `robot`'s pair.
    pub fn draw(&mut self, reset: &[bool], slot: Option<(usize, usize)>) -> PolicyResult<Vec<f32>> {
        let b = reset.len();
        let k = self.spec.scale;
        let fresh = match slot {
            None => (0..2 * b).map(|_| k * self.rng.normal_f32()).collect(),
            Some((robot, team)) if robot < team && b == 1 => {
                let all: Vec<f32> = (0..2 * team).map(|_| k * self.rng.normal_f32()).collect();
                all[2 * robot..2 * robot + 2].to_vec()
            }
            Some((robot, team)) => {
                return Err(PolicyError::Config(format!(
                    "the noise of robot {robot} of a team of {team} is drawn for one robot, got {b}"
                )))
            }
        };
        if self.spec.mode == NoiseMode::PerStep || self.held.len() != fresh.len() {
            self.held = fresh;
        } else {
            for (i, _) in reset.iter().enumerate().filter(|(_, &r)| r) {
                self.held[2 * i..2 * i + 2].copy_from_slice(&fresh[2 * i..2 * i + 2]);
            }
        }
        Ok(self.held.clone())
    }
}

/// Draws one normalised action per row of `c` with DDIM (K steps, η = 0)
/// from the initial noise `init` (`[B, 2]`).
pub fn sample_actions(
    pred: &NoisePredictor,
    schedule: &Schedule,
    k_steps: usize,
    c: &Tensor,
    init: Vec<f32>,
) -> PolicyResult<Vec<f32>> {
    let b = c.dims()[0];
    ddim_sample(schedule, k_steps, init, |a, k| {
        let at = Tensor::from_slice(a, (b, 2), &Device::Cpu)?;
        Ok(pred
            .forward(&at, &vec![k as f32; b], c)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    })
}

/// Zeros `[B, H]` (initial hidden state).
pub fn zeros(b: usize, h: usize) -> candle_core::Result<Tensor> {
    Tensor::zeros((b, h), DType::F32, &Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_episode_noise_is_held_until_a_reset_and_shares_the_stream() {
        let mut step = InitialNoise::new(7, NoiseMode::PerStep);
        let mut episode = InitialNoise::new(7, NoiseMode::PerEpisode);
        let (s1, e1) = (
            step.draw(&[true; 3], None).unwrap(),
            episode.draw(&[true; 3], None).unwrap(),
        );
        assert_eq!(s1, e1, "the first draw is the same in both modes");
        let (s2, e2) = (
            step.draw(&[false; 3], None).unwrap(),
            episode.draw(&[false; 3], None).unwrap(),
        );
        assert_ne!(s2, s1, "per step: fresh noise");
        assert_eq!(e2, e1, "per episode: held while no robot resets");
        // Robot 1 restarts: it takes this call's draw, the others keep theirs.
        let (s3, e3) = (
            step.draw(&[false, true, false], None).unwrap(),
            episode.draw(&[false, true, false], None).unwrap(),
        );
        assert_eq!(e3[2..4], s3[2..4]);
        assert_eq!([&e3[..2], &e3[4..]], [&e1[..2], &e1[4..]]);
        // Another robot count starts every robot afresh.
        let (s4, e4) = (
            step.draw(&[false; 2], None).unwrap(),
            episode.draw(&[false; 2], None).unwrap(),
        );
        assert_eq!(s4, e4);
        // One robot of a team keeps its pair of the team's draws.
        let mut team = InitialNoise::new(7, NoiseMode::PerEpisode);
        assert_eq!(team.draw(&[true], Some((2, 3))).unwrap(), s1[4..6]);
        assert_eq!(team.draw(&[false], Some((2, 3))).unwrap(), s1[4..6]);
        assert_eq!(team.draw(&[true], Some((2, 3))).unwrap(), s3[4..6]);
        assert_eq!(
            "per-episode".parse::<NoiseMode>().ok(),
            Some(NoiseMode::PerEpisode)
        );
        assert!("sometimes".parse::<NoiseMode>().is_err());
        // A slot outside the team, or a slot for more than one robot: errors.
        assert!(team.draw(&[true], Some((3, 3))).is_err());
        assert!(team.draw(&[true, true], Some((0, 3))).is_err());
    }

    #[test]
    fn the_noise_scale_multiplies_every_draw_and_is_checked() {
        let mut one = InitialNoise::new(7, NoiseMode::PerStep);
        let half = NoiseSpec::new(NoiseMode::PerEpisode, 0.5).unwrap();
        let mut scaled = InitialNoise::new(7, half);
        let (a, b) = (
            one.draw(&[true; 3], None).unwrap(),
            scaled.draw(&[true; 3], None).unwrap(),
        );
        assert!(a.iter().any(|&x| x != 0.0));
        assert_eq!(b, a.iter().map(|x| 0.5 * x).collect::<Vec<_>>());
        // Held per episode at its scale.
        assert_eq!(scaled.draw(&[false; 3], None).unwrap(), b);
        let mut zero = InitialNoise::new(7, NoiseSpec::new(NoiseMode::PerStep, 0.0).unwrap());
        assert!(zero
            .draw(&[true; 2], None)
            .unwrap()
            .iter()
            .all(|&x| x == 0.0));
        for bad in [-0.1, f32::NAN, f32::INFINITY] {
            let e = NoiseSpec::new(NoiseMode::PerStep, bad).unwrap_err();
            assert!(e.to_string().contains("noise scale"), "{e}");
        }
        assert!(NoiseSpec::default().is_default());
        assert!(!half.is_default());
        assert_eq!((half.mode(), half.scale()), (NoiseMode::PerEpisode, 0.5));
    }

    #[test]
    fn ddim_with_the_exact_predictor_recovers_a_gaussian() {
        // Data a0 ~ N(mu, sigma²) per dimension. The noised marginal is
        // q_k = N(√ᾱ mu, v_k), v_k = ᾱ sigma² + 1 − ᾱ, and the exact noise
        // predictor is ε̂ = √(1−ᾱ) (a − √ᾱ mu) / v_k (Tweedie). A DDIM step
        // is then affine, a' − √ᾱ' mu = c (a − √ᾱ mu) with
        // c = (√(ᾱ'ᾱ) sigma² + √((1−ᾱ')(1−ᾱ))) / v: the mean is exact and
        // the std shrinks by Π c (equal to sigma / √v_T only in the
        // continuous limit; by Cauchy-Schwarz a few-step DDIM slightly
        // under-disperses when sigma ≠ 1). Starting from q_T itself, check
        // the samples against that prediction, and the prediction against
        // sigma: within 8 % at K = 20, within 1 % at K = 200.
        let s = Schedule::new(&ScheduleConfig::default());
        let (mu, sigma) = ([1.5f64, -0.5], [0.5f64, 1.2]);
        let n = 20_000;
        let t = s.steps();
        let ab_t = s.alpha_bar[t];
        for (k, tol) in [(20usize, 0.08f64), (200, 0.01)] {
            let mut rng = SimRng::new(4);
            let init: Vec<f32> = (0..n * 2)
                .map(|i| {
                    let d = i % 2;
                    let v = ab_t * sigma[d] * sigma[d] + 1.0 - ab_t;
                    (ab_t.sqrt() * mu[d] + v.sqrt() * rng.normal_f32() as f64) as f32
                })
                .collect();
            let exact = |a: &[f32], k: usize| -> PolicyResult<Vec<f32>> {
                let ab = s.alpha_bar[k];
                Ok(a.iter()
                    .enumerate()
                    .map(|(i, &x)| {
                        let d = i % 2;
                        let v = ab * sigma[d] * sigma[d] + 1.0 - ab;
                        ((1.0 - ab).sqrt() * (x as f64 - ab.sqrt() * mu[d]) / v) as f32
                    })
                    .collect())
            };
            let out = ddim_sample(&s, k, init, exact).unwrap();
            let taus = s.ddim_timesteps(k);
            for d in 0..2 {
                let sg2 = sigma[d] * sigma[d];
                let mut pred = (ab_t * sg2 + 1.0 - ab_t).sqrt();
                for j in (1..taus.len()).rev() {
                    let (a, ap) = (s.alpha_bar[taus[j]], s.alpha_bar[taus[j - 1]]);
                    pred *= ((ap * a).sqrt() * sg2 + ((1.0 - ap) * (1.0 - a)).sqrt())
                        / (a * sg2 + 1.0 - a);
                }
                let xs: Vec<f64> = out.iter().skip(d).step_by(2).map(|&x| x as f64).collect();
                let m = xs.iter().sum::<f64>() / n as f64;
                let sd = (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64).sqrt();
                assert!(
                    (m - mu[d]).abs() < 0.03,
                    "K={k} dim {d}: mean {m} vs {}",
                    mu[d]
                );
                assert!(
                    (sd / pred - 1.0).abs() < 0.02,
                    "K={k} dim {d}: std {sd} vs predicted {pred}"
                );
                assert!(
                    (pred / sigma[d] - 1.0).abs() < tol,
                    "K={k} dim {d}: predicted {pred} vs {}",
                    sigma[d]
                );
            }
        }
    }

    #[test]
    fn student_obs_rejects_oracle_shapes() {
        assert!(StudentObs::from_student_view(vec![0.0; 2 * 4 * CELLS], 2).is_ok());
        // An oracle stream (5 channels) does not fit.
        assert!(StudentObs::from_student_view(vec![0.0; 2 * 5 * CELLS], 2).is_err());
    }

    #[test]
    fn sinusoidal_reference_values() {
        // dim 4: ω = [1, 1e-4]; k = 2: [sin 2, sin 2e-4, cos 2, cos 2e-4].
        let e = sinusoidal(&[2.0], 4).unwrap().to_vec2::<f32>().unwrap();
        let want = [2f32.sin(), 2e-4f32.sin(), 2f32.cos(), 2e-4f32.cos()];
        for (a, b) in e[0].iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{e:?}");
        }
    }
}
