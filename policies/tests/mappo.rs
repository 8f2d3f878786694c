//! MAPPO: gradients reach every parameter, losses match hand-computed
//! values, checkpoints round-trip, and a short run improves the return.

use candle_core::{DType, Device, Tensor};
use codimad_policies::envs::local_env;
use codimad_policies::mappo::{self, ActorKind, MappoConfig, MappoModel, ObsLayout};
use codimad_policies::nn::gaussian_log_prob;
use codimad_sim::{EnvConfig, TaskKind, GRID};

fn small_cfg() -> MappoConfig {
    MappoConfig {
        num_envs: 2,
        rollout_len: 10,
        ..MappoConfig::default()
    }
}

#[test]
fn every_parameter_gets_a_nonzero_gradient() {
    let dev = Device::Cpu;
    for (kind, state_input) in [
        (ActorKind::Oracle, false),
        (ActorKind::Oracle, true),
        (ActorKind::Local, false),
    ] {
        let cfg = MappoConfig {
            state_input,
            ..small_cfg()
        };
        let model = MappoModel::new(kind, &cfg, 17, 3, 1).unwrap();
        let c = model.layout.channels();
        let b = 4;
        let mut rng = codimad_sim::rng::SimRng::new(3);
        let x: Vec<f32> = (0..b * c * GRID * GRID).map(|_| rng.unit_f32()).collect();
        let x = Tensor::from_vec(x, (b, c, GRID, GRID), &dev).unwrap();
        let h = Tensor::from_vec(
            (0..b * 128)
                .map(|_| rng.normal_f32() * 0.1)
                .collect::<Vec<_>>(),
            (b, 128),
            &dev,
        )
        .unwrap();
        let mask = Tensor::ones((b, 1), DType::F32, &dev).unwrap();
        // Two recurrent steps, so the recurrent weights see a non-zero state.
        let (_, h1) = model.actor.step(&x, &h, &mask).unwrap();
        let (mean, _) = model.actor.step(&x, &h1, &mask).unwrap();
        let act = Tensor::from_vec(
            (0..b * 2).map(|_| rng.normal_f32()).collect::<Vec<_>>(),
            (b, 2),
            &dev,
        )
        .unwrap();
        let lp = gaussian_log_prob(&act, &mean, &model.actor.log_std).unwrap();
        let adv = Tensor::from_vec(
            (0..b).map(|_| rng.normal_f32()).collect::<Vec<_>>(),
            b,
            &dev,
        )
        .unwrap();
        let old = (lp.detach() - 0.05).unwrap();
        let (loss, _) = mappo::ppo_policy_loss(&lp, &old, &adv, 0.2).unwrap();
        let g = loss.backward().unwrap();
        for (name, var) in model.actor_vars.data().lock().unwrap().iter() {
            let gr = g
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{kind:?}: no gradient for {name}"));
            let n = gr
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n > 0.0, "{kind:?}: zero gradient for {name}");
        }
        let ci = Tensor::from_vec(
            (0..b * 20).map(|_| rng.unit_f32()).collect::<Vec<_>>(),
            (b, 20),
            &dev,
        )
        .unwrap();
        let v = model.critic.forward(&ci).unwrap();
        let ret = Tensor::ones(b, DType::F32, &dev).unwrap();
        let vl = mappo::clipped_value_loss(&v, &v.detach(), &ret, 0.2, 10.0).unwrap();
        let g = vl.backward().unwrap();
        for (name, var) in model.critic_vars.data().lock().unwrap().iter() {
            let gr = g
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            assert!(
                gr.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0,
                "zero gradient for {name}"
            );
        }
    }
}

#[test]
fn ppo_losses_match_hand_computed_values() {
    let dev = Device::Cpu;
    // ratios e^{ln 1.5} = 1.5 and e^{ln 0.5} = 0.5, advantages +1 and -2, clip 0.2:
    // sample 1: min(1.5, 1.2) * 1 = 1.2; sample 2: min(0.5 * -2, 0.8 * -2) = -1.6.
    // loss = -(1.2 - 1.6) / 2 = 0.2.
    let lp = Tensor::new(&[1.5f32.ln(), 0.5f32.ln()], &dev).unwrap();
    let old = Tensor::zeros(2, DType::F32, &dev).unwrap();
    let adv = Tensor::new(&[1.0f32, -2.0], &dev).unwrap();
    let (loss, _) = mappo::ppo_policy_loss(&lp, &old, &adv, 0.2).unwrap();
    assert!((loss.to_scalar::<f32>().unwrap() - 0.2).abs() < 1e-6);
    // Value: v = [1, 5], old = [0, 0], ret = [0, 20], clip 0.2, delta 10.
    // sample 1: e1 = H(-1) = 0.5, v_clip = 0.2, e2 = H(-0.2) = 0.02 -> 0.5.
    // sample 2: e1 = H(15) = 10 * (15 - 5) = 100, e2 = H(19.8) = 10 * 14.8 = 148 -> 148.
    // mean = 74.25.
    let v = Tensor::new(&[1.0f32, 5.0], &dev).unwrap();
    let z = Tensor::zeros(2, DType::F32, &dev).unwrap();
    let ret = Tensor::new(&[0.0f32, 20.0], &dev).unwrap();
    let vl = mappo::clipped_value_loss(&v, &z, &ret, 0.2, 10.0).unwrap();
    assert!((vl.to_scalar::<f32>().unwrap() - 74.25).abs() < 1e-4);
}

#[test]
fn save_load_gives_identical_actions() {
    let dir = std::env::temp_dir().join(format!("codimad-mappo-ckpt-{}", std::process::id()));
    let env_cfg = EnvConfig::new(TaskKind::Pursuit);
    // With the state branch, so its input assembly and weights round-trip too.
    let cfg = MappoConfig {
        state_input: true,
        ..small_cfg()
    };
    let model = MappoModel::new(ActorKind::Oracle, &cfg, 17, 3, 7).unwrap();
    let meta = codimad_policies::mappo::model::ModelMeta {
        kind: ActorKind::Oracle,
        config: cfg.clone(),
        state_dim: 17,
        n_robots: 3,
        env: env_cfg.clone(),
    };
    model.save(&dir, &meta).unwrap();
    let (back, meta2) = MappoModel::load(&dir).unwrap();
    assert_eq!(meta2.kind, ActorKind::Oracle);
    let mut env = local_env(env_cfg, 3, 5, ObsLayout::new(ActorKind::Oracle).views()).unwrap();
    let a = mappo::evaluate(&model, &mut env, 3, 11).unwrap();
    let b = mappo::evaluate(&back, &mut env, 3, 11).unwrap();
    assert_eq!(a, b);
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_short_run_on_an_easy_config_improves_the_return() {
    // One robot, no obstacles, 40-step coverage episodes: moving fast in a
    // straight line covers more than the initial random walk.
    let env_cfg = EnvConfig::with_overrides(
        TaskKind::Coverage,
        &serde_json::json!({"common": {"n_robots": 1, "horizon": 40, "obstacles_min": 0, "obstacles_max": 0}}),
    )
    .unwrap();
    let cfg = MappoConfig {
        num_envs: 16,
        rollout_len: 40,
        total_env_steps: 16 * 40 * 30,
        eval_every: 0,
        eval_episodes: 16,
        checkpoint_every: 1000,
        ..MappoConfig::default()
    };
    let views = ObsLayout::new(ActorKind::Local).views();
    let mut env = local_env(env_cfg.clone(), cfg.num_envs, 1, views).unwrap();
    let mut eval_env = local_env(env_cfg.clone(), 16, 0, views).unwrap();
    let before = {
        let m = MappoModel::new(ActorKind::Local, &cfg, env.state_dim(), 1, 3).unwrap();
        let infos = mappo::evaluate(&m, &mut eval_env, 16, 99).unwrap();
        infos.iter().map(|i| i.episode_return as f64).sum::<f64>() / 16.0
    };
    let dir = std::env::temp_dir().join(format!("codimad-mappo-train-{}", std::process::id()));
    let mut returns = Vec::new();
    let spec = mappo::RunSpec {
        env_cfg: &env_cfg,
        kind: ActorKind::Local,
        cfg: &cfg,
        seed: 3,
        out_dir: &dir,
        resume: false,
    };
    let model = mappo::train(&mut env, &mut eval_env, &spec, &mut |s| {
        returns.push(s.mean_return)
    })
    .unwrap();
    let infos = mappo::evaluate(&model, &mut eval_env, 16, 99).unwrap();
    let after = infos.iter().map(|i| i.episode_return as f64).sum::<f64>() / 16.0;
    eprintln!("return before {before:.2}, after {after:.2}; training returns {returns:?}");
    assert!(after > before + 1.0, "before {before}, after {after}");
    assert!(
        dir.join("metrics.jsonl").exists() && dir.join("checkpoint/actor.safetensors").exists()
    );
    std::fs::remove_dir_all(dir).ok();
}

/// The weights of a checkpoint, tensor by tensor, as raw bytes.
fn checkpoint_bytes(dir: &std::path::Path) -> Vec<Vec<u8>> {
    [
        "actor.safetensors",
        "critic.safetensors",
        "adam_actor.safetensors",
        "adam_critic.safetensors",
    ]
    .iter()
    .map(|f| std::fs::read(dir.join("checkpoint").join(f)).unwrap())
    .collect()
}

/// The metrics lines without their timings and evaluations (a stopped
/// run evaluates at its last iteration).
fn metric_lines(dir: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            for k in ["steps_per_s", "collect_s", "update_s", "wall_s", "eval"] {
                v.as_object_mut().unwrap().remove(k);
            }
            v
        })
        .collect()
}

/// A run stopped at a checkpoint and resumed ends bitwise where the
/// uninterrupted run ends: weights, Adam moments, value normaliser and
/// every metrics line (the training losses included).
#[test]
fn a_resumed_run_ends_bitwise_equal_to_an_uninterrupted_one() {
    resumed_equals_uninterrupted(0, "plain");
}

/// The same with a warm start of 3 iterations: the stops at 2 and 4 fall
/// inside and after it.
#[test]
fn a_run_resumed_across_the_warm_start_ends_bitwise_equal_to_an_uninterrupted_one() {
    resumed_equals_uninterrupted(3, "warm");
}

fn resumed_equals_uninterrupted(demo_iterations: usize, name: &str) {
    let env_cfg = EnvConfig::new(TaskKind::Pursuit);
    let cfg = |iters: u64| MappoConfig {
        num_envs: 2,
        rollout_len: 20,
        total_env_steps: 2 * 20 * iters,
        demo_iterations,
        eval_every: 0,
        eval_episodes: 2,
        checkpoint_every: 2,
        ..MappoConfig::default()
    };
    let views = ObsLayout::new(ActorKind::Local).views();
    let base = std::env::temp_dir().join(format!(
        "codimad-mappo-resume-{name}-{}",
        std::process::id()
    ));
    let run = |dir: &std::path::Path, iters: u64, resume: bool| {
        let mut env = local_env(env_cfg.clone(), 2, 0, views).unwrap();
        let mut eval_env = local_env(env_cfg.clone(), 2, 0, views).unwrap();
        let c = cfg(iters);
        let spec = mappo::RunSpec {
            env_cfg: &env_cfg,
            kind: ActorKind::Local,
            cfg: &c,
            seed: 11,
            out_dir: dir,
            resume,
        };
        mappo::train(&mut env, &mut eval_env, &spec, &mut |_| {}).unwrap();
    };
    let (whole, parts) = (base.join("whole"), base.join("parts"));
    run(&whole, 5, false);
    run(&parts, 2, false); // killed after its checkpoint at iteration 2 ...
    run(&parts, 4, true); // ... resumed to the next one ...
    run(&parts, 5, true); // ... and again, to the end.
    assert!(
        checkpoint_bytes(&whole) == checkpoint_bytes(&parts),
        "checkpoints differ"
    );
    let state = |d: &std::path::Path| {
        let t = std::fs::read_to_string(d.join("checkpoint/train_state.json")).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&t).unwrap();
        v.as_object_mut().unwrap().remove("wall_s");
        v
    };
    assert_eq!(state(&whole), state(&parts));
    let (a, b) = (metric_lines(&whole), metric_lines(&parts));
    assert_eq!(a.len(), 5);
    assert_eq!(a, b);
    let flagged = a.iter().filter(|l| l["demo"] == true).count();
    assert_eq!(flagged, demo_iterations);
    // (and training did something: the losses are not all equal)
    assert!(a
        .windows(2)
        .any(|w| w[0]["policy_loss"] != w[1]["policy_loss"]));
    std::fs::remove_dir_all(&base).ok();
}

/// The warm start: the first `demo_iterations` follow the scripted team and
/// say so in `metrics.jsonl`, the actor's regression loss on the team's
/// actions falls across them (each iteration's rollout is new data), the
/// cloned actor is evaluated at their end, and PPO takes over after.
#[test]
fn the_warm_start_clones_the_scripted_team_then_hands_over_to_ppo() {
    let env_cfg = EnvConfig::new(TaskKind::Coverage);
    let cfg = MappoConfig {
        num_envs: 4,
        rollout_len: 20,
        total_env_steps: 4 * 20 * 10,
        demo_iterations: 8,
        eval_every: 0,
        eval_episodes: 2,
        checkpoint_every: 1000,
        ..MappoConfig::default()
    };
    let views = ObsLayout::new(ActorKind::Oracle).views();
    let mut env = local_env(env_cfg.clone(), cfg.num_envs, 0, views).unwrap();
    let mut eval_env = local_env(env_cfg.clone(), 2, 0, views).unwrap();
    let dir = std::env::temp_dir().join(format!("codimad-mappo-demo-{}", std::process::id()));
    let spec = mappo::RunSpec {
        env_cfg: &env_cfg,
        kind: ActorKind::Oracle,
        cfg: &cfg,
        seed: 5,
        out_dir: &dir,
        resume: false,
    };
    let mut stats = Vec::new();
    mappo::train(&mut env, &mut eval_env, &spec, &mut |s| {
        stats.push(s.clone())
    })
    .unwrap();
    assert_eq!(stats.len(), 10);
    let demo: Vec<bool> = stats.iter().map(|s| s.demo).collect();
    assert_eq!(demo, [[true; 8].as_slice(), &[false; 2]].concat());
    // No PPO ratio in the warm start, one after it.
    let kl: Vec<bool> = stats.iter().map(|s| s.approx_kl.is_finite()).collect();
    assert_eq!(kl, [[false; 8].as_slice(), &[true; 2]].concat());
    let loss: Vec<f64> = stats.iter().map(|s| s.policy_loss).collect();
    eprintln!("regression losses of the warm start: {:?}", &loss[..8]);
    assert!(
        loss[7] < 0.5 * loss[0],
        "the regression loss did not halve: {loss:?}"
    );
    let evals: Vec<usize> = stats
        .iter()
        .filter(|s| s.eval.is_some())
        .map(|s| s.iteration)
        .collect();
    assert_eq!(
        evals,
        [8, 10],
        "evaluated at the warm start's end and the run's"
    );
    // The metrics lines carry the flag on the warm-start lines only.
    let lines = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    let flagged = lines
        .lines()
        .filter(|l| l.contains("\"demo\":true"))
        .count();
    assert_eq!(flagged, 8);
    std::fs::remove_dir_all(&dir).ok();
}

/// A batch that is not in this process (here: an in-process one that
/// hides its simulation, as the network batches do).
struct Remote(codimad_client::LocalBatch);

impl codimad_client::EnvBatch for Remote {
    fn spec(&self) -> &codimad_client::BatchInfo {
        self.0.spec()
    }
    fn reset(
        &mut self,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
    ) -> codimad_client::ClientResult<codimad_client::Observation> {
        self.0.reset(seeds, mask)
    }
    fn step(
        &mut self,
        actions: &[f32],
    ) -> codimad_client::ClientResult<codimad_client::StepOutput> {
        self.0.step(actions)
    }
}

#[test]
fn the_warm_start_is_refused_without_the_simulation_and_with_a_bad_clearance() {
    use codimad_client::EnvBatch;
    let env_cfg = EnvConfig::new(TaskKind::Coverage);
    let views = ObsLayout::new(ActorKind::Oracle).views();
    let remote = |seed| {
        let env = local_env(env_cfg.clone(), 2, seed, views).unwrap();
        let batch = codimad_client::LocalBatch::from_config(codimad_sim::BatchConfig {
            env: env_cfg.clone(),
            num_envs: 2,
            seed,
            views,
            autoreset: codimad_sim::AutoresetMode::SameStep,
        })
        .unwrap();
        assert!(env.batch().simulation().is_some());
        codimad_policies::envs::ClientEnv::new(Remote(batch)).unwrap()
    };
    let (mut env, mut eval_env) = (remote(0), remote(1));
    assert!(env.batch().simulation().is_none());
    let dir =
        std::env::temp_dir().join(format!("codimad-mappo-demo-refused-{}", std::process::id()));
    let cfg = MappoConfig {
        demo_iterations: 1,
        ..small_cfg()
    };
    let spec = mappo::RunSpec {
        env_cfg: &env_cfg,
        kind: ActorKind::Oracle,
        cfg: &cfg,
        seed: 0,
        out_dir: &dir,
        resume: false,
    };
    let err = mappo::train(&mut env, &mut eval_env, &spec, &mut |_| {})
        .err()
        .expect("a warm start without the simulation must be refused")
        .to_string();
    // Refused up front, before the run folder is made.
    assert!(err.contains("set demo_iterations to 0"), "{err}");
    assert!(!dir.exists());
    // Once the warm start is done (here in-process), the run may go on
    // without the simulation.
    let one = |iters: u64| MappoConfig {
        total_env_steps: 2 * 10 * iters,
        eval_episodes: 2,
        ..cfg.clone()
    };
    let (c1, c2) = (one(1), one(2));
    let mut local = local_env(env_cfg.clone(), 2, 0, views).unwrap();
    let mut local_eval = local_env(env_cfg.clone(), 2, 1, views).unwrap();
    let first = mappo::RunSpec { cfg: &c1, ..spec };
    mappo::train(&mut local, &mut local_eval, &first, &mut |_| {}).unwrap();
    let rest = mappo::RunSpec {
        cfg: &c2,
        resume: true,
        ..spec
    };
    let mut demo = Vec::new();
    mappo::train(&mut env, &mut eval_env, &rest, &mut |s| demo.push(s.demo)).unwrap();
    assert_eq!(demo, [false]);
    for clearance in [-1.0, f32::NAN] {
        let bad = MappoConfig {
            demo_clearance: clearance,
            ..cfg.clone()
        };
        let err = bad.validate().unwrap_err().to_string();
        assert!(err.contains("demo_clearance"), "{err}");
        // Without a warm start the clearance is not used, and not checked.
        let unused = MappoConfig {
            demo_iterations: 0,
            ..bad
        };
        assert!(unused.validate().is_ok());
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A resumed run trains the checkpoint's network whatever the command's
/// config says about its shape, and writes that shape into `model.json`
/// (a checkpoint older than `ego_global` resumed with today's default
/// wrote one its weights did not match); a checkpoint of the other actor
/// kind is refused.
#[test]
fn a_resumed_run_keeps_the_checkpoint_network_and_refuses_another_kind() {
    let env_cfg = EnvConfig::new(TaskKind::Pursuit);
    let dir = std::env::temp_dir().join(format!("codimad-mappo-shape-{}", std::process::id()));
    let cfg = |iters: u64, ego_global: bool, gru_hidden: usize| MappoConfig {
        total_env_steps: 2 * 10 * iters,
        eval_every: 0,
        eval_episodes: 2,
        ego_global,
        gru_hidden,
        ..small_cfg()
    };
    let run = |c: &MappoConfig, kind: ActorKind, resume: bool| {
        let views = ObsLayout::new(kind).views();
        let mut env = local_env(env_cfg.clone(), 2, 0, views).unwrap();
        let mut eval_env = local_env(env_cfg.clone(), 2, 1, views).unwrap();
        let spec = mappo::RunSpec {
            env_cfg: &env_cfg,
            kind,
            cfg: c,
            seed: 3,
            out_dir: &dir,
            resume,
        };
        mappo::train(&mut env, &mut eval_env, &spec, &mut |_| {})
    };
    run(&cfg(1, false, 32), ActorKind::Oracle, false).unwrap();
    // The command asks for another shape (today's default branch, another
    // GRU width) and a smaller step: the step applies, the shape does not.
    let resumed = MappoConfig {
        actor_lr: 1e-5,
        ..cfg(2, true, 64)
    };
    run(&resumed, ActorKind::Oracle, true).unwrap();
    let (model, meta) = MappoModel::load(&dir.join("checkpoint")).expect("the checkpoint loads");
    assert!(!meta.config.ego_global);
    assert_eq!(meta.config.gru_hidden, 32);
    assert_eq!(model.actor.hidden(), 32);
    assert_eq!(meta.config.actor_lr, 1e-5);
    let err = run(&cfg(3, false, 32), ActorKind::Local, true)
        .err()
        .expect("an oracle checkpoint resumed as MAPPO-Local must be refused")
        .to_string();
    assert!(err.contains("oracle actor"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
