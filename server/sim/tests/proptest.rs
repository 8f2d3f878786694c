//! No input makes the simulation panic: arbitrary action values (huge,
//! tiny, negative zero) keep every output finite, and arbitrary override
//! objects either build a valid config or return an error.

use codimad_sim::*;
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    #[test]
    fn arbitrary_finite_actions_keep_outputs_finite(
        task in 0usize..3,
        seed in any::<u64>(),
        acts in proptest::collection::vec(-1e30f32..1e30f32, 2 * 3 * 2 * 30),
    ) {
        let mut v = VecEnv::new(BatchConfig {
            env: EnvConfig::new(TaskKind::ALL[task]),
            num_envs: 2,
            seed,
            views: ViewSet::all(),
            autoreset: AutoresetMode::SameStep,
        }).unwrap();
        for chunk in acts.chunks(12) {
            v.step(chunk).unwrap();
            for view in View::ALL {
                prop_assert!(v.buffers().view(view).iter().all(|x| x.is_finite()));
            }
            prop_assert!(v.buffers().reward.iter().all(|r| r.is_finite()));
            for e in v.envs() {
                for p in e.robot_positions() {
                    prop_assert!(p.x > -1.0 && p.y > -1.0 && p.x < 201.0 && p.y < 201.0, "{p:?} left the arena");
                }
            }
        }
    }

    #[test]
    fn arbitrary_overrides_never_panic(
        key in prop_oneof![Just("n_robots"), Just("horizon"), Just("dt"), Just("arena_size"), Just("lidar_range"), Just("bogus")],
        val in prop_oneof![any::<f64>().prop_map(serde_json::Value::from), any::<i64>().prop_map(serde_json::Value::from), Just(serde_json::Value::Null), ".*".prop_map(serde_json::Value::from)],
        task in 0usize..3,
    ) {
        let patch = serde_json::json!({"common": {key: val}});
        if let Ok(cfg) = EnvConfig::with_overrides(TaskKind::ALL[task], &patch) {
            prop_assert!(cfg.validate().is_ok());
            let mut v = VecEnv::new(BatchConfig { env: cfg, num_envs: 1, seed: 0, views: ViewSet::all(), autoreset: AutoresetMode::NextStep }).unwrap();
            let n = v.n_robots();
            v.step(&vec![1.0; 2 * n]).unwrap();
        }
    }
}
