//! Paper Corollary 1 as a test: on a conditional dataset with two
//! well-separated modes per condition, the diffusion head samples both
//! modes while the MSE head lands near the conditional mean, between them.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{linear, AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use codimad_policies::student::{
    diffusion_loss, sample_actions, BcHead, NoisePredictor, Schedule, StudentConfig,
};
use codimad_sim::rng::SimRng;

const SIGMA: f32 = 0.1;

/// Condition 0: modes (±1, 0); condition 1: modes (0, ±1); equal weights.
fn modes(cond: usize) -> [[f32; 2]; 2] {
    if cond == 0 {
        [[-1.0, 0.0], [1.0, 0.0]]
    } else {
        [[0.0, -1.0], [0.0, 1.0]]
    }
}

fn batch(rng: &mut SimRng, b: usize) -> (Vec<f32>, Vec<f32>) {
    let mut onehot = Vec::with_capacity(2 * b);
    let mut a = Vec::with_capacity(2 * b);
    for _ in 0..b {
        let c = (rng.next_u64() % 2) as usize;
        let m = modes(c)[(rng.next_u64() % 2) as usize];
        onehot.extend([(c == 0) as u8 as f32, (c == 1) as u8 as f32]);
        a.extend([
            m[0] + SIGMA * rng.normal_f32(),
            m[1] + SIGMA * rng.normal_f32(),
        ]);
    }
    (onehot, a)
}

#[test]
fn diffusion_head_keeps_both_modes_and_mse_averages_them() {
    let dev = Device::Cpu;
    let cfg = StudentConfig {
        hidden: 64,
        ..StudentConfig::default()
    };
    let sched = Schedule::new(&cfg.schedule);
    // Both heads see the condition through a learned embedding (one-hot -> H).
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let emb = linear(2, cfg.hidden, vb.pp("emb")).unwrap();
    let pred = NoisePredictor::new(&cfg, vb.pp("eps")).unwrap();
    let vm_bc = VarMap::new();
    let vb_bc = VarBuilder::from_varmap(&vm_bc, DType::F32, &dev);
    let emb_bc = linear(2, cfg.hidden, vb_bc.pp("emb")).unwrap();
    let bc = BcHead::new(&cfg, vb_bc.pp("bc")).unwrap();
    let params = ParamsAdamW {
        lr: 2e-3,
        weight_decay: 0.0,
        ..ParamsAdamW::default()
    };
    let mut opt = AdamW::new(vm.all_vars(), params.clone()).unwrap();
    let mut opt_bc = AdamW::new(vm_bc.all_vars(), params).unwrap();
    let mut rng = SimRng::new(11);
    let b = 256;
    for _ in 0..2500 {
        let (oh, a) = batch(&mut rng, b);
        let oh = Tensor::from_vec(oh, (b, 2), &dev).unwrap();
        let c = emb.forward(&oh).unwrap();
        // The paper's (1 − ᾱ) weighting.
        let loss = diffusion_loss(&pred, &sched, &a, &c, &mut rng, true).unwrap();
        opt.backward_step(&loss).unwrap();
        let c_bc = emb_bc.forward(&oh).unwrap();
        let at = Tensor::from_vec(a, (b, 2), &dev).unwrap();
        let mse = (bc.forward(&c_bc).unwrap() - at)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        opt_bc.backward_step(&mse).unwrap();
    }
    for cond in 0..2 {
        let n = 500;
        let oh: Vec<f32> = (0..n)
            .flat_map(|_| [(cond == 0) as u8 as f32, (cond == 1) as u8 as f32])
            .collect();
        let oh = Tensor::from_vec(oh, (n, 2), &dev).unwrap();
        let c = emb.forward(&oh).unwrap();
        let init: Vec<f32> = (0..2 * n).map(|_| rng.normal_f32()).collect();
        let samples = sample_actions(&pred, &sched, cfg.ddim_steps, &c, init).unwrap();
        let ms = modes(cond);
        let mut near = [0usize; 2];
        for s in samples.chunks(2) {
            for (j, m) in ms.iter().enumerate() {
                if ((s[0] - m[0]).powi(2) + (s[1] - m[1]).powi(2)).sqrt() <= 3.0 * SIGMA {
                    near[j] += 1;
                }
            }
        }
        eprintln!("condition {cond}: samples within 3 sigma of each mode: {near:?} of {n}");
        for (j, &k) in near.iter().enumerate() {
            assert!(
                k as f64 >= 0.3 * n as f64,
                "condition {cond}, mode {j}: only {k} of {n} samples"
            );
        }
        // The MSE head predicts the conditional mean (0, 0), far from both modes.
        let c_bc = emb_bc.forward(&oh.narrow(0, 0, 1).unwrap()).unwrap();
        let p = bc.forward(&c_bc).unwrap().to_vec2::<f32>().unwrap()[0].clone();
        let to_mode = ms
            .iter()
            .map(|m| ((p[0] - m[0]).powi(2) + (p[1] - m[1]).powi(2)).sqrt())
            .fold(f32::INFINITY, f32::min);
        eprintln!("condition {cond}: MSE head predicts {p:?}, {to_mode:.2} from the nearest mode");
        assert!(
            (p[0].powi(2) + p[1].powi(2)).sqrt() < 0.2,
            "MSE head should sit near the mean (0, 0): {p:?}"
        );
        assert!(
            to_mode > 0.8,
            "MSE head should be far from both modes: {p:?}"
        );
    }
}
