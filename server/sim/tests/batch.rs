//! Batched stepping: determinism, batch independence, bad input, autoreset.

use codimad_sim::*;

fn batch(task: TaskKind, m: usize, seed: u64, views: ViewSet, mode: AutoresetMode) -> VecEnv {
    VecEnv::new(BatchConfig {
        env: EnvConfig::new(task),
        num_envs: m,
        seed,
        views,
        autoreset: mode,
    })
    .unwrap()
}

/// Deterministic per-env actions: env `e` at step `t` gets the same command
/// whatever batch it sits in.
fn actions_for(env_ids: std::ops::Range<usize>, n: usize, t: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for e in env_ids {
        let mut rng = rng::SimRng::new((e as u64) << 32 | t as u64);
        for _ in 0..n * 2 {
            out.push(rng.range_f32(-60.0, 60.0));
        }
    }
    out
}

fn snapshot(v: &VecEnv, env: usize) -> Vec<u32> {
    let b = v.buffers();
    let m = v.num_envs();
    let mut out = Vec::new();
    for view in View::ALL {
        let buf = b.view(view);
        if !buf.is_empty() {
            let per = buf.len() / m;
            out.extend(buf[env * per..(env + 1) * per].iter().map(|x| x.to_bits()));
        }
    }
    out.push(b.reward[env].to_bits());
    out.push(b.terminated[env] as u32);
    out.push(b.truncated[env] as u32);
    out.push(b.collisions[env]);
    out
}

#[test]
fn same_seed_same_bits_across_runs() {
    for task in TaskKind::ALL {
        let mut a = batch(task, 4, 11, ViewSet::all(), AutoresetMode::NextStep);
        let mut b = batch(task, 4, 11, ViewSet::all(), AutoresetMode::NextStep);
        let n = a.n_robots();
        for t in 0..260 {
            let act = actions_for(0..4, n, t);
            a.step(&act).unwrap();
            b.step(&act).unwrap();
            for e in 0..4 {
                assert_eq!(snapshot(&a, e), snapshot(&b, e), "{task} step {t} env {e}");
            }
            assert_eq!(a.final_info(), b.final_info());
        }
    }
}

#[test]
fn env_in_batch_of_64_behaves_as_alone() {
    for task in TaskKind::ALL {
        let mut big = batch(task, 64, 100, ViewSet::all(), AutoresetMode::SameStep);
        let mut solo = batch(task, 1, 100 + 37, ViewSet::all(), AutoresetMode::SameStep);
        let n = big.n_robots();
        assert_eq!(snapshot(&big, 37), snapshot(&solo, 0));
        for t in 0..230 {
            let all = actions_for(0..64, n, t);
            big.step(&all).unwrap();
            solo.step(&all[37 * n * 2..38 * n * 2]).unwrap();
            assert_eq!(snapshot(&big, 37), snapshot(&solo, 0), "{task} step {t}");
            assert_eq!(big.final_info()[37], solo.final_info()[0]);
        }
    }
}

#[test]
fn bad_actions_are_typed_errors_and_change_nothing() {
    let mut v = batch(
        TaskKind::Pursuit,
        3,
        5,
        ViewSet::all(),
        AutoresetMode::NextStep,
    );
    let n = v.n_robots();
    v.step(&actions_for(0..3, n, 0)).unwrap();
    let before: Vec<Vec<u32>> = (0..3).map(|e| snapshot(&v, e)).collect();
    let pos_before: Vec<Vec<Vec2>> = v
        .envs()
        .iter()
        .map(|e| e.robot_positions().to_vec())
        .collect();

    let mut bad = actions_for(0..3, n, 1);
    bad[2 * n * 2 + 3] = f32::NAN; // env 2, robot 1, vy
    match v.step(&bad) {
        Err(SimError::NonFiniteAction {
            env: 2,
            robot: 1,
            component: 1,
            ..
        }) => {}
        other => panic!("expected NonFiniteAction, got {other:?}"),
    }
    bad[2 * n * 2 + 3] = 0.0;
    bad[0] = f32::INFINITY;
    assert!(matches!(
        v.step(&bad),
        Err(SimError::NonFiniteAction {
            env: 0,
            robot: 0,
            component: 0,
            ..
        })
    ));
    match v.step(&[1.0; 5]) {
        Err(SimError::Shape {
            what: "actions",
            expected,
            got: 5,
        }) => assert_eq!(expected, 3 * n * 2),
        other => panic!("expected Shape, got {other:?}"),
    }
    assert!(matches!(
        v.reset(Some(&[1, 2]), None),
        Err(SimError::Shape { what: "seeds", .. })
    ));
    assert!(matches!(
        v.reset(None, Some(&[true])),
        Err(SimError::Shape { what: "mask", .. })
    ));

    let after: Vec<Vec<u32>> = (0..3).map(|e| snapshot(&v, e)).collect();
    let pos_after: Vec<Vec<Vec2>> = v
        .envs()
        .iter()
        .map(|e| e.robot_positions().to_vec())
        .collect();
    assert_eq!(before, after);
    assert_eq!(pos_before, pos_after);
    // And the batch continues exactly like one that never saw the bad input.
    let mut twin = batch(
        TaskKind::Pursuit,
        3,
        5,
        ViewSet::all(),
        AutoresetMode::NextStep,
    );
    twin.step(&actions_for(0..3, n, 0)).unwrap();
    let good = actions_for(0..3, n, 1);
    v.step(&good).unwrap();
    twin.step(&good).unwrap();
    for e in 0..3 {
        assert_eq!(snapshot(&v, e), snapshot(&twin, e));
    }
}

#[test]
fn invalid_batch_configs_are_rejected() {
    let mut cfg = EnvConfig::new(TaskKind::Coverage);
    cfg.common.n_robots = 9;
    let r = VecEnv::new(BatchConfig {
        env: cfg,
        num_envs: 1,
        seed: 0,
        views: ViewSet::NONE,
        autoreset: AutoresetMode::NextStep,
    });
    assert!(
        matches!(r, Err(SimError::InvalidConfig { ref field, .. }) if field == "common.n_robots")
    );
    let r = VecEnv::new(BatchConfig {
        env: EnvConfig::new(TaskKind::Coverage),
        num_envs: 0,
        seed: 0,
        views: ViewSet::NONE,
        autoreset: AutoresetMode::NextStep,
    });
    assert!(matches!(r, Err(SimError::InvalidConfig { ref field, .. }) if field == "num_envs"));
}

/// Runs one env with a zero-action policy until its episode ends (short horizon).
fn short(task: TaskKind, mode: AutoresetMode, horizon: u32) -> VecEnv {
    let mut cfg = EnvConfig::new(task);
    cfg.common.horizon = horizon;
    VecEnv::new(BatchConfig {
        env: cfg,
        num_envs: 2,
        seed: 9,
        views: ViewSet::all(),
        autoreset: mode,
    })
    .unwrap()
}

#[test]
fn truncation_is_distinct_from_termination() {
    let mut v = short(TaskKind::Coverage, AutoresetMode::NextStep, 5);
    let zero = vec![0.0; 2 * 3 * 2];
    for t in 1..=5 {
        v.step(&zero).unwrap();
        let b = v.buffers();
        assert!(!b.terminated[0]);
        assert_eq!(b.truncated[0], t == 5, "step {t}");
    }
    let info = v.final_info()[0].expect("episode ended");
    assert_eq!(info.length, 5);
    assert!(!info.terminated);
}

#[test]
fn next_step_autoreset_resets_on_the_following_step() {
    let mut v = short(TaskKind::Pursuit, AutoresetMode::NextStep, 3);
    let zero = vec![0.0; 2 * 3 * 2];
    for _ in 0..3 {
        v.step(&zero).unwrap();
    }
    assert!(v.buffers().truncated[0]);
    assert!(v.pending_reset()[0]);
    let final_obs = snapshot(&v, 0);
    let seed_before = v.envs()[0].seed();
    // Actions on the reset step are ignored: a huge one changes nothing.
    v.step(&[1e6; 2 * 3 * 2]).unwrap();
    let b = v.buffers();
    assert_eq!(b.reward[0], 0.0);
    assert!(!b.terminated[0] && !b.truncated[0]);
    assert_eq!(v.envs()[0].t(), 0);
    assert_ne!(v.envs()[0].seed(), seed_before);
    assert_ne!(snapshot(&v, 0), final_obs);
    assert!(v.final_info()[0].is_none());
}

#[test]
fn same_step_autoreset_keeps_final_obs_and_info() {
    let mut v = short(TaskKind::BoxPushing, AutoresetMode::SameStep, 4);
    let mut last = Vec::new();
    let zero = vec![0.0; 2 * 3 * 2];
    for _ in 0..4 {
        last = v.buffers().view(View::Student).to_vec();
        v.step(&zero).unwrap();
    }
    let b = v.buffers();
    assert!(b.truncated[0]);
    assert_eq!(v.envs()[0].t(), 0, "reset in the same step");
    let info = v.final_info()[0].expect("final info");
    assert_eq!(info.length, 4);
    let per = 3 * 4 * CELLS;
    let fin = &v.final_obs().view(View::Student)[..per];
    // Zero actions: robots stand still, so the final obs equals the one before.
    assert_eq!(fin, &last[..per]);
    assert_ne!(fin, &b.view(View::Student)[..per]);
}

#[test]
fn disabled_autoreset_requires_a_masked_reset() {
    let mut v = short(TaskKind::Coverage, AutoresetMode::Disabled, 2);
    let zero = vec![0.0; 2 * 3 * 2];
    v.step(&zero).unwrap();
    v.step(&zero).unwrap();
    assert!(matches!(v.step(&zero), Err(SimError::NeedsReset(0))));
    let other = snapshot(&v, 1);
    v.reset(Some(&[42, 0]), Some(&[true, false])).unwrap();
    assert_eq!(v.envs()[0].seed(), 42);
    assert_eq!(snapshot(&v, 1), other, "masked-out env untouched");
    assert!(matches!(v.step(&zero), Err(SimError::NeedsReset(1))));
    v.reset(None, Some(&[false, true])).unwrap();
    v.step(&zero).unwrap();
}

#[test]
fn every_team_size_from_1_to_8_works() {
    for task in TaskKind::ALL {
        for n in 1..=MAX_ROBOTS {
            let cfg =
                EnvConfig::with_overrides(task, &serde_json::json!({"common": {"n_robots": n}}))
                    .unwrap();
            let s = Env::state_dim(&cfg);
            let mut v = VecEnv::new(BatchConfig {
                env: cfg,
                num_envs: 3,
                seed: n as u64,
                views: ViewSet::all(),
                autoreset: AutoresetMode::SameStep,
            })
            .unwrap();
            let b = v.buffers();
            assert_eq!(b.view(View::Student).len(), 3 * n * 4 * CELLS);
            assert_eq!(b.view(View::OracleGlobal).len(), 3 * n * 3 * CELLS);
            assert_eq!(b.view(View::State).len(), 3 * s);
            for t in 0..40 {
                v.step(&actions_for(0..3, n, t)).unwrap();
            }
            for e in v.envs() {
                let pos = e.robot_positions();
                for (i, p) in pos.iter().enumerate() {
                    assert!(p.is_finite());
                    for q in &pos[i + 1..] {
                        assert!(
                            (*p - *q).length() > 2.0 * 3.0 - 1.0,
                            "{task} n={n}: robots overlap"
                        );
                    }
                }
            }
            assert!(v
                .buffers()
                .view(View::Student)
                .iter()
                .all(|x| x.is_finite()));
        }
    }
}

#[test]
fn only_requested_views_are_rendered() {
    let v = batch(
        TaskKind::Coverage,
        2,
        0,
        ViewSet::student(),
        AutoresetMode::NextStep,
    );
    assert!(v.buffers().view(View::OracleLocal).is_empty());
    assert!(v.buffers().view(View::OracleGlobal).is_empty());
    assert!(v.buffers().view(View::State).is_empty());
    assert_eq!(v.buffers().view(View::Student).len(), 2 * 3 * 4 * CELLS);
}

#[test]
fn student_local_channels_equal_oracle_local_and_velocity_reads_back() {
    for task in TaskKind::ALL {
        let mut v = batch(task, 2, 3, ViewSet::all(), AutoresetMode::NextStep);
        for t in 0..15 {
            v.step(&actions_for(0..2, 3, t)).unwrap();
        }
        let b = v.buffers();
        let vmax = v.envs()[0].config().common.max_speed;
        for e in 0..2 {
            for i in 0..3 {
                let st = &b.view(View::Student)[(e * 3 + i) * 4 * CELLS..][..4 * CELLS];
                let ol = &b.view(View::OracleLocal)[(e * 3 + i) * 2 * CELLS..][..2 * CELLS];
                // The velocity field never depends on the window; the LiDAR
                // channel is shared where the student's window is the
                // LiDAR's (coverage; pursuit and box see wider, tests/views.rs).
                let half = v.envs()[0].config().common.student_half_width();
                if half == v.envs()[0].config().common.lidar_range {
                    assert_eq!(&st[..2 * CELLS], ol);
                } else {
                    assert_eq!(&st[CELLS..2 * CELLS], &ol[CELLS..]);
                }
                let vel = read_velocity(&ol[CELLS..], vmax);
                let truth = v.envs()[e].robot_velocities()[i];
                assert!(
                    (vel[0] - truth.x).abs() < 1e-3 && (vel[1] - truth.y).abs() < 1e-3,
                    "{vel:?} vs {truth:?}"
                );
                // Global ego heatmap peaks at the robot's cell.
                let og = &b.view(View::OracleGlobal)[(e * 3 + i) * 3 * CELLS..][..CELLS];
                let k = og
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .unwrap()
                    .0;
                let p = v.envs()[e].robot_positions()[i];
                let cell = 200.0 / GRID as f32;
                assert_eq!(k % GRID, ((p.x / cell) as usize).min(GRID - 1));
                assert_eq!(
                    k / GRID,
                    ((GRID as f32 - p.y / cell) as usize).min(GRID - 1)
                );
            }
        }
    }
}

/// Coverage with one robot and no obstacles.
fn lone_robot() -> EnvConfig {
    let mut cfg = EnvConfig::new(TaskKind::Coverage);
    cfg.common.n_robots = 1;
    cfg.common.obstacles_min = 0;
    cfg.common.obstacles_max = 0;
    cfg
}

/// One env of `cfg` at seed 1, no views, no autoreset.
fn lone_batch(env: EnvConfig) -> VecEnv {
    VecEnv::new(BatchConfig {
        env,
        num_envs: 1,
        seed: 1,
        views: ViewSet::NONE,
        autoreset: AutoresetMode::Disabled,
    })
    .unwrap()
}

#[test]
fn driving_into_a_wall_counts_one_collision_start() {
    let mut v = lone_batch(lone_robot());
    let mut total = 0;
    for _ in 0..60 {
        v.step(&[-50.0, 0.0]).unwrap(); // straight into the left wall, and keep pushing
        total += v.buffers().collisions[0];
    }
    assert_eq!(total, 1);
    let x = v.envs()[0].robot_positions()[0].x;
    assert!(
        (x - 3.0).abs() < 0.5,
        "robot rests against the wall, x = {x}"
    );
    // Leaving and coming back is a second collision.
    for _ in 0..5 {
        v.step(&[50.0, 0.0]).unwrap();
        total += v.buffers().collisions[0];
    }
    for _ in 0..10 {
        v.step(&[-50.0, 0.0]).unwrap();
        total += v.buffers().collisions[0];
    }
    assert_eq!(total, 2);
}

/// `obs_array` hands out the buffers as `[M, N, C, 32, 32]` and `[M, S]`
/// arrays without copying, indexed as numpy would: element
/// `[e, r, c, y, x]` is flat index `(((e N + r) C + c) 32 + y) 32 + x`.
#[test]
fn observations_are_zero_copy_arrays_in_numpy_order() {
    let all = ViewSet::of(&[
        View::OracleLocal,
        View::OracleGlobal,
        View::Student,
        View::State,
    ]);
    let mut b = batch(TaskKind::BoxPushing, 3, 5, all, AutoresetMode::SameStep);
    b.step(&actions_for(0..3, 3, 0)).unwrap();
    let n = b.n_robots();
    for v in [View::OracleLocal, View::OracleGlobal, View::Student] {
        let a = b.grid_array(v).expect("rendered");
        let c = v.channels();
        assert_eq!(a.shape(), &[3, n, c, 32, 32]);
        let flat = b.buffers().view(v);
        assert_eq!(
            a.as_slice().map(<[f32]>::as_ptr),
            Some(flat.as_ptr()),
            "{v:?} copied"
        );
        let (e, r, ch, y, x) = (2, n - 1, c - 1, 17, 5);
        assert_eq!(
            a[[e, r, ch, y, x]],
            flat[(((e * n + r) * c + ch) * 32 + y) * 32 + x]
        );
    }
    let s = b.obs_array(View::State).expect("state");
    assert_eq!(s.shape(), &[3, b.state_dim()]);
    assert!(b.grid_array(View::State).is_none(), "the state is no grid");
    let only_student = batch(
        TaskKind::Coverage,
        2,
        1,
        ViewSet::student(),
        AutoresetMode::SameStep,
    );
    assert!(only_student.obs_array(View::OracleLocal).is_none());
    assert_eq!(
        only_student
            .final_obs_array(View::Student)
            .map(|a| a.shape().to_vec()),
        Some(vec![2, 3, 4, 32, 32])
    );
}

/// The proximity shaping term: with `proximity_penalty` p the reward is the
/// unshaped reward less p · Σ (1 − gap / margin) over the walls within the
/// margin of a lone robot (gaps surface to surface); nothing else changes.
#[test]
fn proximity_shaping_charges_closeness_to_walls() {
    let cfg = lone_robot();
    let mut shaped_cfg = cfg.clone();
    shaped_cfg.common.proximity_penalty = 2.0;
    let (mut plain, mut shaped) = (lone_batch(cfg.clone()), lone_batch(shaped_cfg));
    let (r, l, margin) = (cfg.common.robot_radius, cfg.common.arena_size, 5.0);
    let (mut far, mut near) = (0, 0);
    for _ in 0..60 {
        plain.step(&[-50.0, 0.0]).unwrap(); // into the left wall, and keep pushing
        shaped.step(&[-50.0, 0.0]).unwrap();
        let p = shaped.envs()[0].robot_positions()[0];
        assert_eq!(p, plain.envs()[0].robot_positions()[0]);
        assert_eq!(shaped.buffers().collisions, plain.buffers().collisions);
        let cost: f32 = [p.x - r, l - p.x - r, p.y - r, l - p.y - r]
            .iter()
            .map(|&gap| (1.0 - gap.max(0.0) / margin).max(0.0))
            .sum();
        let got = shaped.buffers().reward[0] - plain.buffers().reward[0];
        assert!(
            (got + 2.0 * cost).abs() < 1e-4,
            "x {}: {got} vs {}",
            p.x,
            -2.0 * cost
        );
        if cost == 0.0 {
            far += 1;
        } else {
            near += 1;
        }
    }
    assert!(
        far > 0 && near > 0,
        "the run passes both cases: {far} far, {near} near"
    );
    // Resting against the wall: the gap is about 0, the charge about p.
    let got = shaped.buffers().reward[0] - plain.buffers().reward[0];
    assert!((got + 2.0).abs() < 0.1, "{got}");
}

#[test]
fn bad_proximity_settings_are_refused() {
    for (pen, margin) in [
        (-1.0, 5.0),
        (f32::NAN, 5.0),
        (1.0, 0.0),
        (1.0, f32::INFINITY),
    ] {
        let mut cfg = EnvConfig::new(TaskKind::BoxPushing);
        cfg.common.proximity_penalty = pen;
        cfg.common.proximity_margin = margin;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("common.proximity_"), "{pen} {margin}: {e}");
    }
}
