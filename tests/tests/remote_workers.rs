//! The learning workers run unchanged against a remote server: the shipped
//! pursuit oracle evaluates to the same episodes over HTTP as in-process,
//! and a short MAPPO run over HTTP ends with bit-identical weights.

use codimad_client::{HttpClient, LocalBatch};
use codimad_policies::envs::{ClientEnv, LocalEnv};
use codimad_policies::eval::{evaluate_controller, evaluate_on, MappoController};
use codimad_policies::mappo::{self, ActorKind, MappoConfig, ObsLayout};
use codimad_server::http::BackgroundServer;
use codimad_server::{CreateBatch, Format, Limits};
use codimad_sim::{AutoresetMode, EnvConfig, TaskKind, View};

fn create(
    task: TaskKind,
    m: usize,
    seed: u64,
    views: Vec<View>,
    config: serde_json::Value,
) -> CreateBatch {
    CreateBatch {
        task: task.name().into(),
        config,
        num_envs: m,
        n_robots: None,
        seed,
        views,
        autoreset: AutoresetMode::SameStep,
    }
}

#[test]
fn shipped_oracle_gives_the_same_episodes_over_http() {
    let dir = codimad_e2e::repo().join("checkpoints/pursuit/oracle");
    let server = BackgroundServer::spawn(Limits::default(), None).unwrap();
    let (mut ctrl, env_cfg) = MappoController::load(&dir).unwrap();
    let views: Vec<View> = ObsLayout {
        kind: ActorKind::Oracle,
    }
    .views()
    .iter()
    .collect();
    let batch = HttpClient::new(&server.url())
        .create(
            &create(TaskKind::Pursuit, 4, 77, views, serde_json::json!({})),
            Format::Safetensors,
        )
        .unwrap();
    let mut remote = ClientEnv::new(batch).unwrap();
    let over_http = evaluate_on(&mut ctrl, &mut remote, 8, 77, &mut |_| {}).unwrap();
    let (mut ctrl2, _) = MappoController::load(&dir).unwrap();
    let local = evaluate_controller(&mut ctrl2, &env_cfg, 8, 4, 77, &mut |_| {}).unwrap();
    assert_eq!(over_http, local);
    assert_eq!(over_http.len(), 8);
    assert!(
        over_http.iter().filter(|i| i.success).count() >= 6,
        "the shipped oracle captures: {over_http:?}"
    );
}

#[test]
fn a_mappo_run_over_http_matches_the_in_process_run_bit_for_bit() {
    let overrides = serde_json::json!({"common": {"horizon": 20}});
    let env_cfg = EnvConfig::with_overrides(TaskKind::Coverage, &overrides).unwrap();
    let cfg = MappoConfig {
        num_envs: 2,
        rollout_len: 10,
        total_env_steps: 60,
        eval_every: 0,
        eval_episodes: 2,
        checkpoint_every: 100,
        ..MappoConfig::default()
    };
    let layout = ObsLayout {
        kind: ActorKind::Local,
    };
    let views: Vec<View> = layout.views().iter().collect();
    let server = BackgroundServer::spawn(Limits::default(), None).unwrap();
    let client = HttpClient::new(&server.url());
    let mut env = ClientEnv::new(
        client
            .create(
                &create(TaskKind::Coverage, 2, 5, views.clone(), overrides.clone()),
                Format::Safetensors,
            )
            .unwrap(),
    )
    .unwrap();
    let mut eval_env = ClientEnv::new(
        client
            .create(
                &create(TaskKind::Coverage, 2, 0, views.clone(), overrides.clone()),
                Format::Json,
            )
            .unwrap(),
    )
    .unwrap();
    let base = std::env::temp_dir().join(format!("codimad-e2e-{}", std::process::id()));
    let mut remote_stats = Vec::new();
    let remote = mappo::train(
        &mut env,
        &mut eval_env,
        &env_cfg,
        ActorKind::Local,
        &cfg,
        3,
        &base.join("http"),
        false,
        &mut |s| remote_stats.push(s.mean_return),
    )
    .unwrap();

    // The same run on the in-process back ends (LocalEnv and LocalBatch).
    let mut lenv = LocalEnv::new(env_cfg.clone(), 2, 5, layout.views()).unwrap();
    let mut leval = ClientEnv::new(
        LocalBatch::new(create(TaskKind::Coverage, 2, 0, views, overrides)).unwrap(),
    )
    .unwrap();
    let mut local_stats = Vec::new();
    let local = mappo::train(
        &mut lenv,
        &mut leval,
        &env_cfg,
        ActorKind::Local,
        &cfg,
        3,
        &base.join("local"),
        false,
        &mut |s| local_stats.push(s.mean_return),
    )
    .unwrap();

    assert_eq!(remote_stats.len(), 3);
    assert_eq!(format!("{remote_stats:?}"), format!("{local_stats:?}"));
    for (name, var) in remote.actor_vars.data().lock().unwrap().iter() {
        let other = &local.actor_vars.data().lock().unwrap()[name];
        let a = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = other
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{name} differs"
        );
    }
    std::fs::remove_dir_all(base).ok();
}
