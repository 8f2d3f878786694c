//! Layers sized for candle's CPU budget, seeded initialisation and global
//! gradient-norm clipping (neither of which candle-nn provides).
//!
//! The image encoder is a patch embedding: a 4x4, stride-4 convolution
//! written as one matmul over non-overlapping patches. On this machine it
//! trains about 15x faster than candle's CPU `conv2d` (whose backward is a
//! plain loop) for the same receptive field (`docs/benchmarks.md`).

use candle_core::{DType, Module, Tensor, Var, D};
use candle_nn::{linear, Linear, VarBuilder, VarMap};
use codimad_sim::rng::SimRng;
use serde::{Deserialize, Serialize};

use crate::error::PolicyResult;

/// Patch-embedding encoder settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EncoderConfig {
    /// Patch side (kernel = stride); must divide 32.
    pub patch: usize,
    /// Features per patch.
    pub patch_features: usize,
    /// Output width.
    pub hidden: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            patch: 4,
            patch_features: 8,
            hidden: 128,
        }
    }
}

/// `[B, C, 32, 32]` -> patches -> per-patch linear + ReLU -> flatten ->
/// linear + ReLU -> `[B, hidden]`.
#[derive(Debug, Clone)]
pub struct PatchEncoder {
    patch: usize,
    channels: usize,
    proj: Linear,
    out: Linear,
}

impl PatchEncoder {
    /// An encoder of `channels`-channel 32x32 grids.
    pub fn new(channels: usize, cfg: &EncoderConfig, vb: VarBuilder) -> PolicyResult<Self> {
        let g = codimad_sim::GRID / cfg.patch;
        Ok(Self {
            patch: cfg.patch,
            channels,
            proj: linear(
                channels * cfg.patch * cfg.patch,
                cfg.patch_features,
                vb.pp("proj"),
            )?,
            out: linear(g * g * cfg.patch_features, cfg.hidden, vb.pp("out"))?,
        })
    }
}

impl Module for PatchEncoder {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        debug_assert_eq!(c, self.channels);
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        let patches = x
            .reshape((b, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * gh * gw, c * p * p))?;
        let f = self.proj.forward(&patches)?.relu()?;
        let f = f.reshape((b, ()))?;
        self.out.forward(&f)?.relu()
    }
}

/// A GRU cell with PyTorch's gate order (r, z, n):
/// `r = σ(W_ir x + W_hr h)`, `z = σ(W_iz x + W_hz h)`,
/// `n = tanh(W_in x + r ⊙ (W_hn h))`, `h' = (1 − z) ⊙ n + z ⊙ h` (biases
/// in both products, as in `torch.nn.GRUCell`).
#[derive(Debug, Clone)]
pub struct GruCell {
    hidden: usize,
    ih: Linear,
    hh: Linear,
}

impl GruCell {
    /// A cell from `input` to `hidden` features.
    pub fn new(input: usize, hidden: usize, vb: VarBuilder) -> PolicyResult<Self> {
        Ok(Self {
            hidden,
            ih: linear(input, 3 * hidden, vb.pp("ih"))?,
            hh: linear(hidden, 3 * hidden, vb.pp("hh"))?,
        })
    }

    /// One step: `h` is multiplied by `mask` (`[B, 1]`, 0 at episode starts)
    /// first, so the state resets at episode boundaries.
    pub fn step(&self, x: &Tensor, h: &Tensor, mask: &Tensor) -> candle_core::Result<Tensor> {
        let h = h.broadcast_mul(mask)?;
        let gi = self.ih.forward(x)?;
        let gh = self.hh.forward(&h)?;
        let n = self.hidden;
        let r = candle_nn::ops::sigmoid(&(gi.narrow(1, 0, n)? + gh.narrow(1, 0, n)?)?)?;
        let z = candle_nn::ops::sigmoid(&(gi.narrow(1, n, n)? + gh.narrow(1, n, n)?)?)?;
        let c = (gi.narrow(1, 2 * n, n)? + (r * gh.narrow(1, 2 * n, n)?)?)?.tanh()?;
        let one_minus_z = z.affine(-1.0, 1.0)?;
        (one_minus_z * c)? + (z * h)?
    }

    /// Hidden width.
    pub fn hidden(&self) -> usize {
        self.hidden
    }
}

/// A ReLU MLP; no activation after the last layer.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// Layers `sizes[0] -> sizes[1] -> ... -> sizes[last]`.
    pub fn new(sizes: &[usize], vb: VarBuilder) -> PolicyResult<Self> {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| linear(w[0], w[1], vb.pp(format!("l{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self { layers })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// Re-initialises every variable of `vm` from a seeded generator, in name
/// order: weights (`*.weight`) uniform in `±gain / sqrt(fan_in)` (PyTorch's
/// default bound with gain 1), biases zero, other tensors keep their values
/// (e.g. a log-std set by the model). The names listed in `gains` override
/// the gain of the weight whose name ends with the key (small output layers).
pub fn init_seeded(vm: &VarMap, seed: u64, gains: &[(&str, f64)]) -> PolicyResult<()> {
    let data = vm
        .data()
        .lock()
        .map_err(|_| crate::PolicyError::Config("var map lock poisoned".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = SimRng::new(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        if name.ends_with(".weight") && dims.len() == 2 {
            let gain = gains
                .iter()
                .find(|(k, _)| name.ends_with(k))
                .map(|g| g.1)
                .unwrap_or(1.0);
            let bound = (gain / (dims[1] as f64).sqrt()) as f32;
            let vals: Vec<f32> = (0..dims[0] * dims[1])
                .map(|_| rng.range_f32(-bound, bound))
                .collect();
            var.set(&Tensor::from_vec(vals, (dims[0], dims[1]), var.device())?)?;
        } else if name.ends_with(".bias") {
            var.set(&var.zeros_like()?)?;
        }
    }
    Ok(())
}

/// Scales all gradients of `vars` so their global L2 norm is at most
/// `max_norm`; returns the norm before clipping.
pub fn clip_grad_norm(
    grads: &mut candle_core::backprop::GradStore,
    vars: &[Var],
    max_norm: f64,
) -> PolicyResult<f64> {
    let mut total = 0.0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            total += g
                .sqr()?
                .sum_all()?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = total.sqrt();
    if norm > max_norm && norm > 0.0 {
        let scale = max_norm / norm;
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * scale)?);
            }
        }
    }
    Ok(norm)
}

/// Log-density of a diagonal Gaussian, summed over the last dimension.
pub fn gaussian_log_prob(
    x: &Tensor,
    mean: &Tensor,
    log_std: &Tensor,
) -> candle_core::Result<Tensor> {
    let var = (log_std * 2.0)?.exp()?;
    let d = (x - mean)?.sqr()?.broadcast_div(&var)?;
    let ln2pi = (2.0 * std::f64::consts::PI).ln();
    let per = ((d + ln2pi)? * -0.5)?.broadcast_sub(log_std)?;
    per.sum(D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn patch_encoder_equals_a_strided_conv() {
        // The patchified matmul is a 4x4 stride-4 convolution: compare with
        // candle's own conv2d on the same weights.
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let cfg = EncoderConfig {
            patch: 4,
            patch_features: 3,
            hidden: 5,
        };
        let enc = PatchEncoder::new(2, &cfg, vb).unwrap();
        init_seeded(&vm, 1, &[]).unwrap();
        let mut rng = SimRng::new(2);
        let x: Vec<f32> = (0..2 * 2 * 32 * 32).map(|_| rng.normal_f32()).collect();
        let x = Tensor::from_vec(x, (2, 2, 32, 32), &dev).unwrap();
        let w = enc.proj.weight().reshape((3, 2, 4, 4)).unwrap();
        let conv = x.conv2d(&w, 0, 4, 1, 1).unwrap(); // [2, 3, 8, 8]
        let conv = conv
            .broadcast_add(&enc.proj.bias().unwrap().reshape((1, 3, 1, 1)).unwrap())
            .unwrap()
            .relu()
            .unwrap();
        // Ours flattens (patch_row, patch_col, feature); conv gives (feature, row, col).
        let ours_flat = conv
            .permute((0, 2, 3, 1))
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((2, 8 * 8 * 3))
            .unwrap();
        let expect = enc.out.forward(&ours_flat).unwrap().relu().unwrap();
        let got = enc.forward(&x).unwrap();
        let diff = (got - expect)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-4, "max diff {diff}");
    }

    #[test]
    fn gru_cell_matches_hand_computed_values() {
        // One unit, input 1, all weights 0.5, biases 0: with x = 1, h = 1:
        // gi = gh = 0.5 for each gate; r = z = σ(1) = 0.731059;
        // n = tanh(0.5 + 0.731059 * 0.5) = tanh(0.865529) = 0.699131;
        // h' = (1 - z) n + z h = 0.268941 * 0.699131 + 0.731059 = 0.919074
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let cell = GruCell::new(1, 1, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
        for (name, var) in vm.data().lock().unwrap().iter() {
            let v = if name.ends_with("weight") {
                var.ones_like().unwrap().affine(0.5, 0.0).unwrap()
            } else {
                var.zeros_like().unwrap()
            };
            var.set(&v).unwrap();
        }
        let one = Tensor::ones((1, 1), DType::F32, &dev).unwrap();
        let h = cell
            .step(&one, &one, &one)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()[0][0];
        assert!((h - 0.919074).abs() < 1e-5, "{h}");
        // A zero mask resets the state: h = 0 gives n = tanh(0.5) = 0.462117, z = σ(0.5) = 0.622459,
        // h' = 0.377541 * 0.462117 = 0.174467.
        let zero = Tensor::zeros((1, 1), DType::F32, &dev).unwrap();
        let h = cell
            .step(&one, &one, &zero)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()[0][0];
        assert!((h - 0.174467).abs() < 1e-5, "{h}");
    }

    #[test]
    fn gaussian_log_prob_reference() {
        // N(0, 1) at x = 1 in 2D: 2 * (-0.5 - 0.5 ln 2π) = -2.837877.
        let dev = Device::Cpu;
        let x = Tensor::new(&[[1.0f32, -1.0]], &dev).unwrap();
        let m = Tensor::zeros((1, 2), DType::F32, &dev).unwrap();
        let ls = Tensor::zeros(2, DType::F32, &dev).unwrap();
        let lp = gaussian_log_prob(&x, &m, &ls)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        assert!((lp + 2.837877).abs() < 1e-5, "{lp}");
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let dev = Device::Cpu;
        let v = Var::new(&[3.0f32, 4.0], &dev).unwrap();
        let loss = (v.as_tensor() * v.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .affine(0.5, 0.0)
            .unwrap();
        let mut g = loss.backward().unwrap(); // grad = v = (3, 4), norm 5
        let n = clip_grad_norm(&mut g, std::slice::from_ref(&v), 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        let gv = g.get(v.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!((gv[0] - 0.6).abs() < 1e-6 && (gv[1] - 0.8).abs() < 1e-6);
    }
}
