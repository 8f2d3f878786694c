//! The student's window: its own extent (`max(lidar_range, sensing_radius)`),
//! while the oracle's inputs stay those of `lidar_range` whatever the
//! student's sensing radius.

use codimad_sim::*;

fn batch(cfg: EnvConfig, views: ViewSet) -> VecEnv {
    VecEnv::new(BatchConfig {
        env: cfg,
        num_envs: 3,
        seed: 5,
        views,
        autoreset: AutoresetMode::SameStep,
    })
    .unwrap()
}

fn with_radius(task: TaskKind, r: f32) -> EnvConfig {
    let mut c = EnvConfig::new(task);
    c.common.sensing_radius = r;
    c
}

fn actions(n: usize, t: usize) -> Vec<f32> {
    let mut rng = rng::SimRng::new(t as u64);
    (0..3 * n * 2).map(|_| rng.range_f32(-50.0, 50.0)).collect()
}

fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn oracle_views_do_not_depend_on_the_sensing_radius() {
    let oracle = ViewSet::of(&[View::OracleLocal, View::OracleGlobal, View::State]);
    for task in TaskKind::ALL {
        let mut a = batch(with_radius(task, 48.0), ViewSet::all());
        let mut b = batch(with_radius(task, 120.0), ViewSet::all());
        let mut c = batch(with_radius(task, 120.0), oracle);
        let n = a.n_robots();
        for t in 0..60 {
            let act = actions(n, t);
            for e in [&mut a, &mut b, &mut c] {
                e.step(&act).unwrap();
            }
            for v in [View::OracleLocal, View::OracleGlobal, View::State] {
                let va = bits(a.buffers().view(v));
                assert_eq!(va, bits(b.buffers().view(v)), "{task} {v:?} step {t}");
                assert_eq!(
                    va,
                    bits(c.buffers().view(v)),
                    "{task} {v:?} step {t} (no student)"
                );
            }
            assert_eq!(a.buffers().reward, b.buffers().reward);
            // The student view does change with the radius.
            if t == 59 {
                assert_ne!(
                    bits(a.buffers().view(View::Student)),
                    bits(b.buffers().view(View::Student)),
                    "{task}"
                );
            }
        }
    }
}

#[test]
fn at_equal_ranges_the_student_shares_the_oracle_local_channels() {
    for task in TaskKind::ALL {
        let mut cfg = EnvConfig::new(task);
        cfg.common.sensing_radius = cfg.common.lidar_range;
        let mut e = batch(cfg, ViewSet::all());
        let n = e.n_robots();
        for t in 0..20 {
            e.step(&actions(n, t)).unwrap();
        }
        let s = e.buffers().view(View::Student);
        let o = e.buffers().view(View::OracleLocal);
        for i in 0..3 * n {
            assert_eq!(
                bits(&s[i * 4 * CELLS..i * 4 * CELLS + 2 * CELLS]),
                bits(&o[i * 2 * CELLS..(i + 1) * 2 * CELLS]),
                "{task} robot {i}"
            );
        }
    }
}

#[test]
fn a_wider_window_keeps_lidar_within_its_range_and_the_same_velocity_field() {
    let cfg = with_radius(TaskKind::Pursuit, 96.0);
    assert_eq!(cfg.common.student_half_width(), 96.0);
    let rl = cfg.common.lidar_range;
    let mut e = batch(cfg, ViewSet::student());
    let mut narrow = batch(with_radius(TaskKind::Pursuit, 48.0), ViewSet::student());
    let n = e.n_robots();
    for t in 0..30 {
        e.step(&actions(n, t)).unwrap();
        narrow.step(&actions(n, t)).unwrap();
    }
    let cell = 2.0 * 96.0 / GRID as f32;
    let (s, s48) = (
        e.buffers().view(View::Student),
        narrow.buffers().view(View::Student),
    );
    let mut lit = 0;
    for i in 0..3 * n {
        let lidar = &s[i * 4 * CELLS..i * 4 * CELLS + CELLS];
        for (k, &v) in lidar.iter().enumerate() {
            let (row, col) = ((k / GRID) as f32, (k % GRID) as f32);
            let (x, y) = ((col + 0.5) * cell - 96.0, 96.0 - (row + 0.5) * cell);
            // Bodies are stamped by their discs, clipped to the range at cell precision.
            if (x * x + y * y).sqrt() > rl + cell {
                assert_eq!(v, 0.0, "robot {i} cell {k} beyond the LiDAR range");
            }
            lit += (v > 0.0) as usize;
        }
        let vel = i * 4 * CELLS + CELLS..i * 4 * CELLS + 2 * CELLS;
        assert_eq!(
            bits(&s[vel.clone()]),
            bits(&s48[vel]),
            "robot {i}: the velocity field is extent-free"
        );
    }
    assert!(lit > 0, "the walls or obstacles show somewhere");
}

#[test]
fn defaults_give_the_student_a_wider_window_on_pursuit_and_box() {
    assert_eq!(
        EnvConfig::new(TaskKind::Coverage)
            .common
            .student_half_width(),
        48.0
    );
    assert_eq!(
        EnvConfig::new(TaskKind::Pursuit)
            .common
            .student_half_width(),
        96.0
    );
    assert_eq!(
        EnvConfig::new(TaskKind::BoxPushing)
            .common
            .student_half_width(),
        96.0
    );
}

#[test]
fn huge_finite_actions_are_norm_clipped_not_zeroed() {
    let cfg = EnvConfig::new(TaskKind::Coverage);
    let vmax = cfg.common.max_speed;
    for a in [1.8e19f32, 1e30, f32::MAX, -f32::MAX] {
        let mut e = VecEnv::new(BatchConfig {
            env: cfg.clone(),
            num_envs: 1,
            seed: 9,
            views: ViewSet::student(),
            autoreset: AutoresetMode::SameStep,
        })
        .unwrap();
        let n = e.n_robots();
        let mut act = vec![0.0f32; 2 * n];
        act[0] = a; // robot 0: (a, a / 2), direction (2, 1)
        act[1] = a / 2.0;
        e.step(&act).unwrap();
        let v = e.envs()[0].robot_velocities()[0];
        let speed = v.length();
        // The commanded velocity, unless the robot touched something on its first step.
        assert!((speed - vmax).abs() < 1e-2 * vmax, "{a}: speed {speed}");
        let dir = (2.0f32 * a.signum(), a.signum());
        let cos = (v.x * dir.0 + v.y * dir.1) / (speed * 5f32.sqrt());
        assert!(cos > 0.999, "{a}: direction {v:?}");
    }
}
