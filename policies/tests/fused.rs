//! The fused inference path against the candle student, on every shipped
//! pursuit checkpoint: both run side by side on the same real student
//! observations of an in-process batch driven by the candle actions, with
//! episode resets, and must give the same actions.
//!
//! Not bitwise: the fused path sums the matrix products in another order
//! than candle's gemm (which also uses FMA), adds biases first, splits
//! `U (c + t_k)` into `U c + (U t_k + b)` and has its own `exp` (within
//! 1e-7 relative), so single roundings differ by about 1e-7 relative; the
//! 20 DDIM steps, the GRU and the denormalisation (x 35) carry those along.
//! Measured here: at most 7.6e-5 (BC-RNN), 8.2e-5 (CoDiMAD) and 9.5e-5
//! (w/o RNN) arena units over a run, for actions of mean magnitude 23-29.
//! The tolerance, 1e-3 arena units over the whole run, is ten times that;
//! the same comparison with another noise seed, or with the GRU resets
//! dropped, misses it by far (checked below), and an `exp` that is off by
//! 2e-4 relative (the low part of ln 2 left out) fails it by 10-35x.

use std::path::PathBuf;

use codimad_policies::envs::local_env;
use codimad_policies::student::{FusedStudent, NoiseMode, StudentKind, StudentPolicy};
use codimad_sim::{View, ViewSet};

/// Max abs difference between candle and fused actions, arena units.
const TOL: f32 = 1e-3;
/// Control steps per run (the horizon is 200: every env resets at least once).
const STEPS: usize = 300;
/// Envs of 3 robots.
const ENVS: usize = 4;

fn checkpoint(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../checkpoints/pursuit")
        .join(name)
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Runs candle and fused side by side; returns (max diff, max diff of the
/// other-seed fused student, max diff of the fused student that never sees
/// a reset after the first step, robot resets seen, mean |action|).
fn compare(name: &str, kind: StudentKind) -> (f32, f32, f32, usize, f32) {
    let dir = checkpoint(name);
    let seed = 11;
    let mut candle = StudentPolicy::load(&dir, seed).expect("candle student");
    let mut fused = FusedStudent::load(&dir, seed).expect("fused student");
    let mut other_seed = FusedStudent::load(&dir, seed + 1).expect("fused student");
    let mut no_reset = FusedStudent::load(&dir, seed).expect("fused student");
    assert_eq!(fused.kind(), kind);
    let env_cfg = candle.meta().env.clone();
    let mut env = local_env(env_cfg, ENVS, 100, ViewSet::of(&[View::Student])).expect("env");
    env.reset(100).expect("reset");
    let n = env.n_robots();
    let mut reset = vec![true; ENVS * n];
    let (mut diff, mut diff_seed, mut diff_reset) = (0.0f32, 0.0f32, 0.0f32);
    let (mut resets, mut abs_sum) = (0usize, 0.0f64);
    for step in 0..STEPS {
        let obs = env.view(View::Student).to_vec();
        let a = candle.act(&obs, &reset).expect("candle act");
        let f = fused.act(&obs, &reset).expect("fused act");
        diff = diff.max(max_abs_diff(&a, &f));
        diff_seed = diff_seed.max(max_abs_diff(&a, &other_seed.act(&obs, &reset).unwrap()));
        let first = vec![step == 0; reset.len()];
        diff_reset = diff_reset.max(max_abs_diff(&a, &no_reset.act(&obs, &first).unwrap()));
        abs_sum += a.iter().map(|x| x.abs() as f64).sum::<f64>();
        env.step(&a).expect("step");
        for e in 0..ENVS {
            let ended = env.terminated()[e] || env.truncated()[e];
            reset[e * n..(e + 1) * n].fill(ended);
        }
        if step > 0 {
            resets += reset.iter().filter(|&&r| r).count();
        }
    }
    let mean_abs = (abs_sum / (STEPS * ENVS * n * 2) as f64) as f32;
    eprintln!(
        "{name}: max |candle - fused| = {diff:.3e}; other seed {diff_seed:.3e}; \
         resets dropped {diff_reset:.3e}; {resets} robot resets; mean |a| = {mean_abs:.2}"
    );
    (diff, diff_seed, diff_reset, resets, mean_abs)
}

fn check(name: &str, kind: StudentKind) {
    let (diff, diff_seed, diff_reset, resets, mean_abs) = compare(name, kind);
    assert!(resets >= ENVS * 3, "{name}: only {resets} robot resets");
    assert!(mean_abs > 1.0, "{name}: actions near zero ({mean_abs})");
    assert!(
        diff <= TOL,
        "{name}: fused differs from candle by {diff} > {TOL}"
    );
    if kind.diffusion() {
        assert!(
            diff_seed > 100.0 * TOL,
            "{name}: another noise seed gives the same actions ({diff_seed})"
        );
    } else {
        assert!(diff_seed <= TOL, "{name}: BC-RNN draws no noise");
    }
    if kind.recurrent() {
        assert!(
            diff_reset > 100.0 * TOL,
            "{name}: dropping the GRU resets changes nothing ({diff_reset})"
        );
    }
}

#[test]
fn fused_codimad_matches_candle() {
    check("codimad-s0", StudentKind::Codimad);
}

#[test]
fn fused_bc_rnn_matches_candle() {
    check("bc-rnn-s0", StudentKind::BcRnn);
}

#[test]
fn fused_codimad_no_rnn_matches_candle() {
    check("codimad-no-rnn-s0", StudentKind::CodimadNoRnn);
}

#[test]
fn fused_rejects_a_view_of_the_wrong_size() {
    let mut fused = FusedStudent::load(&checkpoint("codimad-s0"), 0).expect("fused student");
    assert!(fused.act(&vec![0.0; 4 * 32 * 32 + 1], &[false]).is_err());
    assert!(fused.act(&vec![0.0; 2 * 4 * 32 * 32], &[false]).is_err());
    assert_eq!(
        fused.act(&vec![0.0; 4 * 32 * 32], &[true]).unwrap().len(),
        2
    );
}

/// The fused student reads a batch's `[M, N, 4, 32, 32]` array view in
/// place, with the bits of the flat slice; a strided view (every other env)
/// is read as its copy; anything but `[..., 4, 32, 32]` is refused.
#[test]
fn fused_takes_the_batchs_array_view() {
    use codimad_sim::ndarray::{s, Axis};
    use codimad_sim::{AutoresetMode, BatchConfig, VecEnv};
    let dir = checkpoint("codimad-s0");
    let mut by_slice = FusedStudent::load(&dir, 3).expect("fused student");
    let mut by_view = FusedStudent::load(&dir, 3).expect("fused student");
    let env = by_slice.meta().env.clone();
    let batch = VecEnv::new(BatchConfig {
        env,
        num_envs: 4,
        seed: 8,
        views: ViewSet::student(),
        autoreset: AutoresetMode::SameStep,
    })
    .expect("batch");
    let view = batch.obs_array(View::Student).expect("student view");
    assert_eq!(view.shape(), &[4, 3, 4, 32, 32]);
    let reset = vec![true; 12];
    let flat = batch.buffers().view(View::Student);
    let a = by_slice.act(flat, &reset).unwrap();
    assert_eq!(by_view.act_view(view.view(), &reset).unwrap(), a);

    // Envs 0 and 2 only: a strided view, against the copied rows.
    let every_other = view.slice_axis(Axis(0), codimad_sim::ndarray::Slice::from(..).step_by(2));
    assert!(every_other.as_slice().is_none(), "the view is strided");
    let rows: Vec<f32> = [0usize, 2]
        .iter()
        .flat_map(|&e| {
            view.slice(s![e, .., .., .., ..])
                .iter()
                .copied()
                .collect::<Vec<_>>()
        })
        .collect();
    let mut by_copy = FusedStudent::load(&dir, 5).expect("fused student");
    let mut by_strided = FusedStudent::load(&dir, 5).expect("fused student");
    let want = by_copy.act(&rows, &reset[..6]).unwrap();
    assert_eq!(by_strided.act_view(every_other, &reset[..6]).unwrap(), want);

    let state_like = codimad_sim::ndarray::ArrayD::<f32>::zeros(vec![4, 21]);
    assert!(by_view.act_view(state_like.view(), &reset[..4]).is_err());
}

/// One student per robot (`set_team_slot`, as `codimad agent` runs it)
/// gives the team-wide student's actions bit for bit, over episodes with
/// resets, for every kind: the rows are computed alone and the noise is the
/// team's draws.
#[test]
fn one_student_per_robot_equals_the_team_student() {
    let cases = [
        ("codimad-s0", NoiseMode::PerStep),
        ("bc-rnn-s0", NoiseMode::PerStep),
        ("codimad-no-rnn-s0", NoiseMode::PerStep),
        ("codimad-s0", NoiseMode::PerEpisode),
    ];
    for (name, mode) in cases {
        let dir = checkpoint(name);
        let load = || {
            FusedStudent::load(&dir, 4)
                .expect("fused student")
                .with_noise(mode)
        };
        let mut team = load();
        let mut env = local_env(team.meta().env.clone(), 1, 40, ViewSet::student()).expect("env");
        env.reset(40).expect("reset");
        let n = env.n_robots();
        let mut robots: Vec<FusedStudent> = (0..n)
            .map(|i| {
                let mut s = load();
                s.set_team_slot(i, n).expect("slot");
                s
            })
            .collect();
        let mut reset = vec![true; n];
        let mut resets = 0;
        for _ in 0..260 {
            let obs = env.view(View::Student).to_vec();
            let want = team.act(&obs, &reset).unwrap();
            let per = obs.len() / n;
            for (i, r) in robots.iter_mut().enumerate() {
                let got = r.act(&obs[i * per..(i + 1) * per], &reset[i..=i]).unwrap();
                assert_eq!(got, want[2 * i..2 * i + 2], "{name} {mode:?}, robot {i}");
            }
            env.step(&want).expect("step");
            let ended = env.terminated()[0] || env.truncated()[0];
            resets += usize::from(ended);
            reset.iter_mut().for_each(|r| *r = ended);
        }
        assert!(resets >= 1, "{name}: no episode ended");
        // A slot student refuses a batch, and a slot outside the team.
        assert!(robots[0]
            .act(&vec![0.0; 2 * 4 * 32 * 32], &[false, false])
            .is_err());
        assert!(robots[0].set_team_slot(3, 3).is_err());
    }
}

/// Per-episode noise on both paths, over episode ends: the same actions up
/// to rounding, the same first call as per-step noise (one stream), other
/// actions after it.
#[test]
fn per_episode_noise_matches_candle_and_holds_the_noise() {
    let dir = checkpoint("codimad-no-rnn-s0");
    let mut candle = StudentPolicy::load(&dir, 11)
        .expect("candle student")
        .with_noise(NoiseMode::PerEpisode);
    let mut fused = FusedStudent::load(&dir, 11)
        .expect("fused student")
        .with_noise(NoiseMode::PerEpisode);
    let mut per_step = StudentPolicy::load(&dir, 11).expect("candle student");
    let env_cfg = candle.meta().env.clone();
    let mut env = local_env(env_cfg, ENVS, 100, ViewSet::of(&[View::Student])).expect("env");
    env.reset(100).expect("reset");
    let n = env.n_robots();
    let mut reset = vec![true; ENVS * n];
    let (mut diff, mut diff_mode, mut resets) = (0.0f32, 0.0f32, 0usize);
    for step in 0..STEPS {
        let obs = env.view(View::Student).to_vec();
        let a = candle.act(&obs, &reset).expect("candle act");
        diff = diff.max(max_abs_diff(&a, &fused.act(&obs, &reset).unwrap()));
        let p = per_step.act(&obs, &reset).expect("per-step act");
        if step == 0 {
            assert!(
                max_abs_diff(&a, &p) <= TOL,
                "the first step differs by mode"
            );
        }
        diff_mode = diff_mode.max(max_abs_diff(&a, &p));
        env.step(&a).expect("step");
        for e in 0..ENVS {
            let ended = env.terminated()[e] || env.truncated()[e];
            reset[e * n..(e + 1) * n].fill(ended);
        }
        resets += reset.iter().filter(|&&r| r).count();
    }
    assert!(resets >= ENVS * n, "only {resets} robot resets");
    assert!(diff <= TOL, "fused differs from candle by {diff} > {TOL}");
    assert!(
        diff_mode > 100.0 * TOL,
        "per-episode noise changes nothing ({diff_mode})"
    );
}
