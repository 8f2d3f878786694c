//! The student view rendered straight into bits (`StudentForm::Bits`)
//! decodes to the `f32` view bit for bit, on every task, through steps,
//! autoresets and their final observations, and changes no other view.

use codimad_sim::bits::{decode_student, BitPlane, Canvas, Level, WORDS};
use codimad_sim::*;

fn batch(cfg: &EnvConfig, form: StudentForm, mode: AutoresetMode) -> VecEnv {
    VecEnv::with_student_form(
        BatchConfig {
            env: cfg.clone(),
            num_envs: 6,
            seed: 11,
            views: ViewSet::all(),
            autoreset: mode,
        },
        form,
    )
    .unwrap()
}

/// Panics with the first cell where `x` and `y` differ in bits.
fn same_bits(x: &[f32], y: &[f32], what: &str) {
    assert_eq!(x.len(), y.len(), "{what}: lengths");
    if let Some(k) = (0..x.len()).find(|&k| x[k].to_bits() != y[k].to_bits()) {
        panic!("{what}: cell {k} of {}: {} against {}", x.len(), x[k], y[k]);
    }
}

/// Actions that sweep the robots across the arena (so that teammates, the
/// evader, the box and the goal come into view) with random jitter.
fn actions(m: usize, n: usize, t: usize) -> Vec<f32> {
    let mut rng = rng::SimRng::new(t as u64 / 25);
    (0..m * n * 2).map(|_| rng.range_f32(-60.0, 60.0)).collect()
}

fn configs() -> Vec<(String, EnvConfig)> {
    let mut out = Vec::new();
    for task in TaskKind::ALL {
        let mut c = EnvConfig::new(task);
        c.common.horizon = 40;
        out.push((format!("{task} default"), c.clone()));
        // The student's window wider than the LiDAR's, and (coverage) as
        // wide as its coverage cells allow in bits.
        c.common.sensing_radius = if task == TaskKind::Coverage {
            80.0
        } else {
            96.0
        };
        out.push((format!("{task} wide"), c));
    }
    out
}

#[test]
fn bits_decode_to_the_f32_view_on_every_task() {
    let (mut halves, mut finals) = (0, 0);
    for (name, cfg) in configs() {
        for mode in [AutoresetMode::SameStep, AutoresetMode::NextStep] {
            let mut a = batch(&cfg, StudentForm::F32, mode);
            let mut b = batch(&cfg, StudentForm::Bits, mode);
            assert_eq!(b.student_form(), StudentForm::Bits);
            assert!(b.buffers().student.is_empty(), "{name}: no f32 grid kept");
            let (m, n) = (a.num_envs(), a.n_robots());
            for t in 0..120 {
                // The final observations of the envs that ended (other rows
                // hold stale data, which differs).
                let ended: Vec<usize> = (0..m).filter(|&i| a.final_info()[i].is_some()).collect();
                for v in View::ALL {
                    let what = format!("{name} {mode:?} step {t} {v:?}");
                    same_bits(a.buffers().view(v), b.buffers().view(v), &what);
                    let (x, y) = (a.final_obs().view(v), b.final_obs().view(v));
                    if mode == AutoresetMode::SameStep && !x.is_empty() {
                        let per = x.len() / m;
                        for &i in &ended {
                            let r = i * per..(i + 1) * per;
                            same_bits(&x[r.clone()], &y[r], &format!("{what} final env {i}"));
                        }
                    }
                }
                finals += ended.len();
                let sb = b.buffers().student_bits().unwrap();
                assert_eq!(sb.len(), m * n);
                halves += sb.iter().filter(|r| r.task.has_halves()).count();
                let act = actions(m, n, t);
                a.step(&act).unwrap();
                b.step(&act).unwrap();
                if t == 60 {
                    let mask: Vec<bool> = (0..m).map(|i| i % 2 == 0).collect();
                    a.reset(None, Some(&mask)).unwrap();
                    b.reset(None, Some(&mask)).unwrap();
                }
            }
        }
    }
    assert!(halves > 0, "the box goal (0.5) never came into view");
    assert!(finals > 0, "no episode ended");
}

#[test]
fn bits_are_refused_where_they_would_not_be_exact() {
    let mut c = EnvConfig::new(TaskKind::Coverage);
    // Student cells of 2 * 120 / 32 = 7.5 units, coarser than the 5-unit
    // coverage cells: the coverage map holds shares.
    c.common.sensing_radius = 120.0;
    assert!(!Env::student_bits_exact(&c));
    let cfg = BatchConfig {
        env: c.clone(),
        num_envs: 2,
        seed: 0,
        views: ViewSet::student(),
        autoreset: AutoresetMode::NextStep,
    };
    match VecEnv::with_student_form(cfg.clone(), StudentForm::Bits) {
        Err(SimError::InvalidConfig { field, .. }) => assert_eq!(field, "student_form"),
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("coarse coverage accepted in bits"),
    }
    let f32_batch = VecEnv::with_student_form(cfg, StudentForm::F32).unwrap();
    let shares = f32_batch
        .buffers()
        .view(View::Student)
        .iter()
        .any(|&x| x > 0.0 && x < 1.0 && x != 0.5);
    assert!(shares, "the coarse coverage map shows no share at all");
    for task in [TaskKind::Pursuit, TaskKind::BoxPushing] {
        let mut c = EnvConfig::new(task);
        c.common.sensing_radius = 150.0;
        assert!(Env::student_bits_exact(&c), "{task}");
    }
}

#[test]
fn a_bit_plane_decodes_to_the_max_of_what_was_raised() {
    let mut rng = rng::SimRng::new(3);
    for _ in 0..50 {
        let mut p = BitPlane::default();
        let mut f = vec![0.0f32; CELLS];
        for _ in 0..300 {
            let k = (rng.range_f32(0.0, CELLS as f32) as usize).min(CELLS - 1);
            let level = if rng.range_f32(0.0, 1.0) < 0.5 {
                Level::Half
            } else {
                Level::One
            };
            p.raise(k, level);
            f.as_mut_slice().raise(k, level);
        }
        let mut got = vec![f32::NAN; CELLS];
        p.decode(&mut got);
        same_bits(&got, &f, "plane");
        assert_eq!(p.has_halves(), f.contains(&0.5));
        assert_eq!(p.one.len(), WORDS);
    }
    let empty = BitPlane::default();
    assert!(empty.is_zero());
    assert_eq!(decode_student(&[]).len(), 0);
}
