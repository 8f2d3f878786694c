//! The recorder keeps exactly the successful collision-free episodes and
//! writes a dataset that loads; re-recording replaces it whole.

use codimad_policies::mappo::model::ModelMeta;
use codimad_policies::mappo::{ActorKind, MappoConfig, MappoModel};
use codimad_policies::student::dataset::{record, view_stats, Dataset, Keep, Recording, FORMAT};
use codimad_sim::{EnvConfig, TaskKind, CELLS};

fn oracle(dir: &std::path::Path, success_fraction: f64) {
    // One robot, no obstacles, 30-step coverage: a fresh oracle barely moves,
    // so it never collides, and covers a few percent around its spawn point.
    let env = EnvConfig::with_overrides(
        TaskKind::Coverage,
        &serde_json::json!({"common": {"n_robots": 2, "horizon": 30, "obstacles_min": 0, "obstacles_max": 0},
                            "task": {"success_fraction": success_fraction}}),
    )
    .unwrap();
    let cfg = MappoConfig::default();
    let s = codimad_sim::Env::state_dim(&env);
    let model = MappoModel::new(ActorKind::Oracle, &cfg, s, 2, 5).unwrap();
    model
        .save(
            dir,
            &ModelMeta {
                kind: ActorKind::Oracle,
                config: cfg,
                state_dim: s,
                n_robots: 2,
                env,
            },
        )
        .unwrap();
}

/// A recording of `episodes` episodes from `seed`, `envs` at a time,
/// `per_shard` kept ones per shard, kept by the paper's filter.
fn run(episodes: usize, seed: u64, envs: usize, per_shard: usize) -> Recording {
    Recording {
        num_envs: envs,
        episodes_per_shard: per_shard,
        ..Recording::new(Keep::Clean, episodes, seed)
    }
}

/// An oracle under `base` and the dataset of `episodes` episodes (seeds
/// from 7) it recorded into `base/data`.
fn recorded(base: &std::path::Path, episodes: usize) -> (std::path::PathBuf, Dataset) {
    let ck = base.join("oracle");
    oracle(&ck, 0.01);
    let data_dir = base.join("data");
    record(
        &ck,
        None,
        &run(episodes, 7, 4, 10),
        None,
        &data_dir,
        &mut |_, _| {},
    )
    .unwrap();
    let data = Dataset::load(&data_dir).unwrap();
    (data_dir, data)
}

#[test]
fn record_filters_and_writes_a_loadable_dataset() {
    let base = std::env::temp_dir().join(format!("codimad-record-{}", std::process::id()));
    let ck = base.join("oracle");
    oracle(&ck, 0.01);
    let out = base.join("data");
    let mut calls = 0;
    let m = record(&ck, None, &run(6, 100, 4, 2), None, &out, &mut |_, _| {
        calls += 1
    })
    .unwrap();
    assert_eq!(calls, 6);
    assert_eq!(
        (
            m.episodes_run,
            m.episodes_kept,
            m.discarded_failed,
            m.discarded_collision
        ),
        (6, 6, 0, 0)
    );
    assert_eq!(m.format, FORMAT);
    assert_eq!(m.shards.len(), 3);
    assert_eq!(m.rows, 6 * 2 * 30);
    let d = Dataset::load(&out).unwrap();
    assert_eq!(d.rows(), 360);
    assert_eq!(d.obs.len(), 360 * 4 * CELLS);
    // One `done` per sequence (robot of an episode), at its last step.
    assert_eq!(d.done.iter().filter(|&&x| x == 1).count(), 12);
    assert_eq!(d.seq[0], 0);
    assert_eq!(d.seq[359], 11);
    assert!(d.action.iter().all(|a| a.is_finite() && a.abs() <= 50.0));

    // Re-record with an impossible success bar: nothing kept, the old shards go.
    oracle(&ck, 1.0);
    let m2 = record(&ck, None, &run(4, 100, 4, 2), None, &out, &mut |_, _| {}).unwrap();
    assert_eq!((m2.episodes_kept, m2.discarded_failed), (0, 4));
    let files: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        files.iter().all(|f| !f.starts_with("shard-")),
        "old shards removed: {files:?}"
    );
    assert_eq!(Dataset::load(&out).unwrap().rows(), 0);
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn students_train_on_a_recorded_dataset_and_act() {
    use codimad_policies::student::{train_student, StudentConfig, StudentKind, StudentPolicy};
    let base = std::env::temp_dir().join(format!("codimad-students-{}", std::process::id()));
    let (data_dir, data) = recorded(&base, 4);
    for kind in [
        StudentKind::Codimad,
        StudentKind::BcRnn,
        StudentKind::CodimadNoRnn,
    ] {
        let cfg = StudentConfig {
            epochs: 4,
            batch: 8,
            lr: 1e-3,
            ..StudentConfig::default()
        };
        let out = base.join(format!("{kind:?}"));
        let mut losses = Vec::new();
        train_student(&data, &data_dir, kind, &cfg, 1, &out, false, &mut |s| {
            losses.push(s.loss)
        })
        .unwrap();
        assert_eq!(losses.len(), 4);
        assert!(
            losses[3] < losses[0],
            "{kind:?}: loss did not fall: {losses:?}"
        );
        let obs = &data.obs[..3 * 4 * CELLS];
        let a1 = StudentPolicy::load(&out, 9)
            .unwrap()
            .act(obs, &[true; 3])
            .unwrap();
        let a2 = StudentPolicy::load(&out, 9)
            .unwrap()
            .act(obs, &[true; 3])
            .unwrap();
        assert_eq!(a1.len(), 6);
        assert!(a1.iter().all(|x| x.is_finite()));
        assert_eq!(a1, a2, "{kind:?}: same seed, same actions");
    }
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn a_wider_student_view_records_the_same_episodes_and_stores_its_config() {
    let base = std::env::temp_dir().join(format!("codimad-record-wide-{}", std::process::id()));
    let ck = base.join("oracle");
    oracle(&ck, 0.01);
    let narrow = record(
        &ck,
        None,
        &run(4, 3, 4, 10),
        None,
        &base.join("a"),
        &mut |_, _| {},
    )
    .unwrap();
    let wide = record(
        &ck,
        Some(90.0),
        &run(4, 3, 4, 10),
        None,
        &base.join("b"),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(wide.env.common.sensing_radius, 90.0);
    assert_ne!(narrow.env.common.sensing_radius, 90.0);
    // The oracle's inputs do not depend on the radius: same actions, same rows.
    assert_eq!(
        (narrow.rows, narrow.episodes_kept),
        (wide.rows, wide.episodes_kept)
    );
    let (da, db) = (
        Dataset::load(&base.join("a")).unwrap(),
        Dataset::load(&base.join("b")).unwrap(),
    );
    assert_eq!(da.action, db.action);
    assert_ne!(da.obs, db.obs, "the student view differs");
    assert!(record(
        &ck,
        Some(-1.0),
        &run(4, 3, 4, 10),
        None,
        &base.join("c"),
        &mut |_, _| {}
    )
    .is_err());
    let st = view_stats(&db);
    assert_eq!(st.rows, db.rows());
    assert!(st.vel_copy_error.is_finite() && st.object_in_view >= 0.0 && st.object_in_view <= 1.0);
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn a_resumed_student_run_ends_bitwise_equal_to_an_uninterrupted_one() {
    use codimad_policies::student::{train_student, StudentConfig, StudentKind};
    let base = std::env::temp_dir().join(format!("codimad-resume-{}", std::process::id()));
    let (data_dir, data) = recorded(&base, 4);
    for kind in [StudentKind::Codimad, StudentKind::BcRnn] {
        let cfg = StudentConfig {
            epochs: 3,
            batch: 8,
            window: 4,
            burn_in: 4,
            vel_noise: 0.1,
            vel_dropout: 0.2,
            ..StudentConfig::default()
        };
        let (a, b) = (
            base.join(format!("{kind:?}-a")),
            base.join(format!("{kind:?}-b")),
        );
        let mut la = Vec::new();
        train_student(&data, &data_dir, kind, &cfg, 2, &a, false, &mut |s| {
            la.push(s.loss)
        })
        .unwrap();
        // "Killed" after epoch 1, then resumed (more epochs continue a run).
        let one = StudentConfig {
            epochs: 1,
            ..cfg.clone()
        };
        train_student(&data, &data_dir, kind, &one, 2, &b, false, &mut |_| {}).unwrap();
        let mut lb = Vec::new();
        train_student(&data, &data_dir, kind, &cfg, 2, &b, true, &mut |s| {
            lb.push(s.loss)
        })
        .unwrap();
        assert_eq!(lb.len(), 2, "{kind:?}: resumed at epoch 2");
        assert_eq!(la[1..], lb[..], "{kind:?}: same losses after the resume");
        let wa = std::fs::read(a.join("student.safetensors")).unwrap();
        let wb = std::fs::read(b.join("student.safetensors")).unwrap();
        assert_eq!(wa, wb, "{kind:?}: same weights");
        let lines = std::fs::read_to_string(b.join("metrics.jsonl")).unwrap();
        assert_eq!(lines.lines().count(), 3, "metrics of every epoch");
        // Without --resume the run starts over.
        let mut lc = Vec::new();
        train_student(&data, &data_dir, kind, &cfg, 2, &b, false, &mut |s| {
            lc.push(s.loss)
        })
        .unwrap();
        assert_eq!(lc, la);
    }
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn enough_episodes_give_a_held_out_loss_and_its_blank_velocity_twin() {
    use codimad_policies::student::{train_student, StudentConfig, StudentKind};
    let base = std::env::temp_dir().join(format!("codimad-heldout-{}", std::process::id()));
    let (data_dir, data) = recorded(&base, 8);
    let cfg = StudentConfig {
        epochs: 2,
        batch: 16,
        holdout: 0.25,
        lr: 1e-3,
        ..StudentConfig::default()
    };
    let mut stats = Vec::new();
    train_student(
        &data,
        &data_dir,
        StudentKind::BcRnn,
        &cfg,
        0,
        &base.join("s"),
        false,
        &mut |s| stats.push(s.clone()),
    )
    .unwrap();
    for s in &stats {
        let (h, hb) = (s.heldout_loss.unwrap(), s.heldout_loss_blank_vel.unwrap());
        assert!(h.is_finite() && hb.is_finite() && h != hb, "{s:?}");
    }
    let none = StudentConfig {
        holdout: 0.0,
        ..cfg
    };
    let mut stats = Vec::new();
    train_student(
        &data,
        &data_dir,
        StudentKind::BcRnn,
        &none,
        0,
        &base.join("t"),
        false,
        &mut |s| stats.push(s.clone()),
    )
    .unwrap();
    assert!(stats.iter().all(|s| s.heldout_loss.is_none()));
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn the_scripted_team_records_its_clipped_commands_reproducibly() {
    use codimad_policies::student::dataset::{record_scripted, SCRIPTED_TEACHER};
    use codimad_sim::{ScriptedTeam, Team};
    // Short coverage episodes that count as successes, so every
    // collision-free one is kept.
    let env = EnvConfig::with_overrides(
        TaskKind::Coverage,
        &serde_json::json!({"common": {"horizon": 40}, "task": {"success_fraction": 0.01}}),
    )
    .unwrap();
    let base = std::env::temp_dir().join(format!("codimad-scripted-{}", std::process::id()));
    let rec = |name: &str| {
        let out = base.join(name);
        let run = Recording {
            num_envs: 2,
            episodes_per_shard: 2,
            ..Recording::new(Keep::CutAtCollision, 5, 11)
        };
        let m = record_scripted(
            ScriptedTeam::default(),
            &env,
            &run,
            None,
            &out,
            &mut |_, _| {},
        )
        .unwrap();
        (m, Dataset::load(&out).unwrap())
    };
    let (m, a) = rec("a");
    let (_, b) = rec("b");
    assert_eq!(
        (m.oracle.as_str(), m.oracle_hash.as_str()),
        (SCRIPTED_TEACHER, SCRIPTED_TEACHER)
    );
    assert_eq!(m.episodes_run, 5);
    assert!(m.episodes_kept > 0 && m.rows == a.action.len() / 2);
    assert_eq!(m.env, env);
    // Same seeds, same bits.
    assert_eq!((&a.obs, &a.action, &a.seq), (&b.obs, &b.action, &b.seq));
    // Every command is within the speed limit, and the team moves.
    let vmax = env.common.max_speed;
    assert!(a
        .action
        .chunks(2)
        .all(|v| (v[0] * v[0] + v[1] * v[1]).sqrt() <= vmax * (1.0 + 1e-6)));
    assert!(a.action.chunks(2).any(|v| v[0].abs() + v[1].abs() > 1.0));
    // The first row of the first kept episode is the team's command for
    // that episode's first state (episode seeds 11, 12, ...).
    let first_seed = (11..16u64).find(|&s| {
        let e = codimad_sim::Env::new(std::sync::Arc::new(env.clone()), s);
        let mut cmd = vec![0.0f32; 2 * env.common.n_robots];
        ScriptedTeam::default().act(&e, &mut cmd);
        let norm = (cmd[0] * cmd[0] + cmd[1] * cmd[1]).sqrt();
        let f = if norm > vmax { vmax / norm } else { 1.0 };
        [cmd[0] * f, cmd[1] * f] == a.action[..2]
    });
    assert!(
        first_seed.is_some(),
        "no episode's first command matches row 0"
    );
    std::fs::remove_dir_all(base).ok();
}

/// A driver that holds every robot still.
struct StandStill;

impl codimad_policies::eval::Controller for StandStill {
    fn views(&self) -> codimad_sim::ViewSet {
        codimad_sim::ViewSet::of(&[codimad_sim::View::Student])
    }
    fn act(
        &mut self,
        env: &codimad_policies::envs::WorkerEnv<'_>,
        reset: &[bool],
    ) -> codimad_policies::PolicyResult<Vec<f32>> {
        assert_eq!(reset.len(), env.num_envs() * env.n_robots());
        Ok(vec![0.0; 2 * reset.len()])
    }
}

#[test]
fn dagger_labels_the_drivers_states_and_appends_to_the_dataset() {
    use codimad_policies::student::dataset::{
        record_scripted, Driver, SCRIPTED_TEACHER, TEACHER_DRIVES,
    };
    use codimad_sim::ScriptedTeam;
    let env = EnvConfig::with_overrides(
        TaskKind::Coverage,
        &serde_json::json!({"common": {"horizon": 20}, "task": {"success_fraction": 0.01}}),
    )
    .unwrap();
    let base = std::env::temp_dir().join(format!("codimad-dagger-{}", std::process::id()));
    let out = base.join("data");
    let first = Recording {
        num_envs: 2,
        episodes_per_shard: 2,
        ..Recording::new(Keep::Clean, 3, 11)
    };
    let m0 = record_scripted(
        ScriptedTeam::default(),
        &env,
        &first,
        None,
        &out,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(m0.parts.len(), 1);
    assert_eq!(m0.parts[0].driver, TEACHER_DRIVES);
    let d0 = Dataset::load(&out).unwrap();

    // The second part: the robots stand still, the scripted team labels.
    let mut still = StandStill;
    let driver = Driver {
        controller: &mut still,
        name: "stand-still".into(),
    };
    let dagger = Recording {
        keep: Keep::All,
        seed: 500,
        append: true,
        ..first
    };
    let mut seen = 0;
    let m = record_scripted(
        ScriptedTeam::default(),
        &env,
        &dagger,
        Some(driver),
        &out,
        &mut |done, _| seen = done,
    )
    .unwrap();
    assert_eq!(seen, 3, "progress counts this part's episodes");
    assert_eq!(m.oracle, SCRIPTED_TEACHER);
    assert_eq!(m.parts.len(), 2);
    let p = &m.parts[1];
    assert_eq!(
        (p.driver.as_str(), p.keep, p.seed),
        ("stand-still", Keep::All, 500)
    );
    // Keep::All keeps every episode in full: 3 episodes, 3 robots, 20 steps.
    assert_eq!(
        (p.episodes_run, p.episodes_kept, p.rows),
        (3, 3, 3 * 3 * 20)
    );
    assert_eq!(m.episodes_run, m0.episodes_run + 3);
    assert_eq!(m.rows, m0.rows + p.rows);
    assert_eq!((m.keep, m.seed), (Keep::Clean, 11), "the first part's");
    let d = Dataset::load(&out).unwrap();
    assert_eq!(d.rows(), m.rows);
    // The first part's rows are unchanged, the new sequences follow them.
    assert_eq!(&d.action[..d0.action.len()], &d0.action[..]);
    assert_eq!(d.seq[d0.rows()], d0.seq[d0.rows() - 1] + 1);
    // The robots stood still (their velocity channel stays zero), yet the
    // labels are the team's moving commands.
    let vmax = env.common.max_speed;
    let new = d0.rows()..d.rows();
    assert!(new.clone().all(|r| {
        let vel = &d.obs[r * 4 * CELLS + CELLS..r * 4 * CELLS + 2 * CELLS];
        let v = codimad_sim::read_velocity(vel, vmax);
        v[0].abs() + v[1].abs() < 1e-3
    }));
    assert!(new
        .clone()
        .any(|r| d.action[2 * r].abs() + d.action[2 * r + 1].abs() > 1.0));
    // The statistics are those of all rows.
    let mean0 = d.action.iter().step_by(2).map(|&x| x as f64).sum::<f64>() / d.rows() as f64;
    assert!((m.action_stats.mean[0] as f64 - mean0).abs() < 1e-3 * vmax as f64);

    // Appending another teacher's or another config's labels is refused.
    let other = EnvConfig::with_overrides(
        TaskKind::Coverage,
        &serde_json::json!({"common": {"horizon": 21}, "task": {"success_fraction": 0.01}}),
    )
    .unwrap();
    let err = record_scripted(
        ScriptedTeam::default(),
        &other,
        &dagger,
        None,
        &out,
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(err.to_string().contains("another config"), "{err}");
    // So is a scripted team with another clearance: it is another teacher,
    // and the manifest names it.
    let wide = ScriptedTeam::new(3.0).unwrap();
    let err = record_scripted(wide, &env, &dagger, None, &out, &mut |_, _| {}).unwrap_err();
    assert!(
        err.to_string().contains("another teacher") && err.to_string().contains("clearance=3"),
        "{err}"
    );
    assert_eq!(Dataset::load(&out).unwrap().rows(), m.rows, "nothing lost");
    std::fs::remove_dir_all(base).ok();
}
