//! The learning workers run unchanged against a remote server: the shipped
//! pursuit oracle evaluates to the same episodes over HTTP as in-process,
//! and a short MAPPO run over HTTP and over zenoh ends with weights
//! bit-identical to the in-process run.

use std::time::Duration;

use codimad_client::{HttpClient, LocalBatch, ZenohClient};
use codimad_policies::envs::{local_env, ClientEnv, WorkerEnv};
use codimad_policies::eval::{evaluate_controller, evaluate_on, MappoController};
use codimad_policies::mappo::{self, ActorKind, MappoConfig, ObsLayout};
use codimad_server::http::{BackgroundOptions, BackgroundServer};
use codimad_server::zenoh::NetConfig;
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
        obs_encoding: Default::default(),
    }
}

#[test]
fn shipped_oracle_gives_the_same_episodes_over_http() {
    let dir = codimad_e2e::repo().join("checkpoints/pursuit/oracle");
    let server = BackgroundServer::spawn(Limits::default(), None).unwrap();
    let (mut ctrl, env_cfg) = MappoController::load(&dir).unwrap();
    let views: Vec<View> = ObsLayout::new(ActorKind::Oracle).views().iter().collect();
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

/// A short MAPPO-Local run on `env`/`eval_env`: the model and the
/// per-iteration mean returns.
fn short_run(
    env: &mut WorkerEnv<'_>,
    eval_env: &mut WorkerEnv<'_>,
    dir: &std::path::Path,
) -> (mappo::MappoModel, Vec<f64>) {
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
    let mut stats = Vec::new();
    let spec = mappo::RunSpec {
        env_cfg: &env_cfg,
        kind: ActorKind::Local,
        cfg: &cfg,
        seed: 3,
        out_dir: dir,
        resume: false,
    };
    let model = mappo::train(env, eval_env, &spec, &mut |s| stats.push(s.mean_return)).unwrap();
    (model, stats)
}

fn weights(m: &mappo::MappoModel) -> Vec<(String, Vec<u32>)> {
    let data = m.actor_vars.data().lock().unwrap();
    let mut out: Vec<(String, Vec<u32>)> = data
        .iter()
        .map(|(name, var)| {
            let v = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (name.clone(), v.iter().map(|x| x.to_bits()).collect())
        })
        .collect();
    out.sort();
    out
}

/// The same MAPPO run over HTTP, over zenoh and in-process ends with
/// bit-identical weights and statistics.
#[test]
fn a_mappo_run_is_bit_identical_in_process_over_http_and_over_zenoh() {
    let overrides = serde_json::json!({"common": {"horizon": 20}});
    let layout = ObsLayout::new(ActorKind::Local);
    let views: Vec<View> = layout.views().iter().collect();
    let server = BackgroundServer::spawn_with(BackgroundOptions {
        zenoh: Some(NetConfig::peer(&["tcp/127.0.0.1:0"], &[])),
        ..BackgroundOptions::default()
    })
    .unwrap();
    let base = std::env::temp_dir().join(format!("codimad-e2e-{}", std::process::id()));
    let req = |seed| {
        create(
            TaskKind::Coverage,
            2,
            seed,
            views.clone(),
            overrides.clone(),
        )
    };

    let client = HttpClient::new(&server.url());
    let mut env = ClientEnv::new(client.create(&req(5), Format::Safetensors).unwrap()).unwrap();
    let mut eval_env = ClientEnv::new(client.create(&req(0), Format::Json).unwrap()).unwrap();
    let (http, http_stats) = short_run(&mut env, &mut eval_env, &base.join("http"));

    let ep = server.zenoh_endpoint.clone().unwrap();
    let session = codimad_client::open_session(&NetConfig::client(&[&ep])).unwrap();
    let z = ZenohClient::connect(
        session,
        server.service.server_id(),
        None,
        Duration::from_secs(10),
    )
    .unwrap();
    let mut env = ClientEnv::new(z.create(&req(5), Format::Safetensors).unwrap()).unwrap();
    let mut eval_env = ClientEnv::new(z.create(&req(0), Format::Safetensors).unwrap()).unwrap();
    let (zenoh, zenoh_stats) = short_run(&mut env, &mut eval_env, &base.join("zenoh"));

    let env_cfg = EnvConfig::with_overrides(TaskKind::Coverage, &overrides).unwrap();
    let mut lenv = local_env(env_cfg, 2, 5, layout.views()).unwrap();
    let mut leval = ClientEnv::new(LocalBatch::new(req(0)).unwrap()).unwrap();
    let (local, local_stats) = short_run(&mut lenv, &mut leval, &base.join("local"));

    assert_eq!(local_stats.len(), 3);
    assert_eq!(format!("{http_stats:?}"), format!("{local_stats:?}"));
    assert_eq!(format!("{zenoh_stats:?}"), format!("{local_stats:?}"));
    let w = weights(&local);
    assert!(!w.is_empty());
    assert!(weights(&http) == w, "HTTP run differs");
    assert!(weights(&zenoh) == w, "zenoh run differs");
    std::fs::remove_dir_all(base).ok();
}
