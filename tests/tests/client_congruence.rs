//! One seeded action sequence through the in-process batch, HTTP and zenoh,
//! each with safetensors (`f32` and `packed` views) and with JSON bodies:
//! the same bits come back.

mod util;

use codimad_client::{EnvBatch, Format, HttpClient, LocalBatch, ObsEncoding, StepOutput};
use codimad_server::CreateBatch;
use codimad_sim::{AutoresetMode, TaskKind, View};
use util::{start_dual_server, start_server, zenoh_client, Mix};

const STEPS: usize = 250;

fn bits(o: &StepOutput) -> Vec<u32> {
    let mut v: Vec<u32> = Vec::new();
    for (_, t) in o.obs.views.iter().chain(o.final_obs.views.iter()) {
        v.extend(t.data.iter().map(|x| x.to_bits()));
    }
    v.extend(o.reward.iter().map(|x| x.to_bits()));
    v
}

fn run(batches: &mut [Box<dyn EnvBatch>], seed: u64) {
    let m = batches[0].num_envs();
    let n = batches[0].n_robots();
    let max = batches[0].action_space().high;
    let seeds: Vec<u64> = (0..m as u64).map(|i| seed * 100 + i).collect();
    let first = batches[0].reset(Some(&seeds), None).unwrap();
    for b in batches[1..].iter_mut() {
        let o = b.reset(Some(&seeds), None).unwrap();
        assert_eq!(o, first, "reset observations differ");
    }
    let mut rng = Mix(seed);
    let mut ended = 0;
    let mut with_final_obs = 0;
    for t in 0..STEPS {
        let actions = rng.actions(m * n * 2, max * 1.2);
        let reference = batches[0].step(&actions).unwrap();
        ended += reference.final_info.iter().flatten().count();
        with_final_obs += usize::from(!reference.final_obs.is_empty());
        for (k, b) in batches[1..].iter_mut().enumerate() {
            let o = b.step(&actions).unwrap();
            assert_eq!(bits(&o), bits(&reference), "step {t}: back end {k} differs");
            assert_eq!(o.terminated, reference.terminated, "step {t}");
            assert_eq!(o.truncated, reference.truncated, "step {t}");
            assert_eq!(o.collisions, reference.collisions, "step {t}");
            assert_eq!(o.final_info, reference.final_info, "step {t}");
            assert_eq!(o, reference, "step {t}");
        }
    }
    assert!(ended > 0, "the sequence must cross an episode end");
    let same_step = batches[0].spec().autoreset == AutoresetMode::SameStep;
    assert_eq!(
        with_final_obs > 0,
        same_step,
        "final observations come exactly in same_step mode"
    );
}

fn check(task: TaskKind, m: usize, autoreset: AutoresetMode, views: Vec<View>, seed: u64) {
    let server = start_dual_server();
    let client = HttpClient::new(&server.url());
    let zclient = zenoh_client(&server, None);
    let mut req = CreateBatch::new(task, m);
    req.seed = seed;
    req.views = views;
    req.autoreset = autoreset;
    let packed = CreateBatch {
        obs_encoding: ObsEncoding::Packed,
        ..req.clone()
    };
    let mut batches: Vec<Box<dyn EnvBatch>> = vec![
        Box::new(LocalBatch::new(req.clone()).unwrap()),
        Box::new(client.create(&req, Format::Safetensors).unwrap()),
        Box::new(client.create(&req, Format::Json).unwrap()),
        Box::new(zclient.create(&req, Format::Safetensors).unwrap()),
        Box::new(zclient.create(&req, Format::Json).unwrap()),
        Box::new(client.create(&packed, Format::Safetensors).unwrap()),
        Box::new(client.create(&packed, Format::Json).unwrap()),
        Box::new(zclient.create(&packed, Format::Safetensors).unwrap()),
    ];
    assert_eq!(batches[5].spec().obs_encoding, ObsEncoding::Packed);
    run(&mut batches, seed);
    drop(batches);
    assert_eq!(server.service.session_count(), 0, "dropped batches close");
}

#[test]
fn coverage_next_step_all_views_is_bitwise_equal() {
    check(
        TaskKind::Coverage,
        2,
        AutoresetMode::NextStep,
        View::ALL.to_vec(),
        3,
    );
}

#[test]
fn pursuit_same_step_with_final_obs_is_bitwise_equal() {
    check(
        TaskKind::Pursuit,
        2,
        AutoresetMode::SameStep,
        vec![View::Student, View::State],
        11,
    );
}

/// Every task with every view in same_step mode: the `final_*` views too
/// (and, through the packed back ends, every plane form of every channel).
#[test]
fn every_task_and_view_with_final_obs_is_bitwise_equal() {
    for (task, seed) in [
        (TaskKind::Coverage, 21),
        (TaskKind::Pursuit, 22),
        (TaskKind::BoxPushing, 23),
    ] {
        check(task, 3, AutoresetMode::SameStep, View::ALL.to_vec(), seed);
    }
}

/// 6 envs x 3 robots: over the 16-robot threshold, so both servers step it
/// on their worker pools (smaller batches step on the I/O thread); its
/// 288 KiB answers go through zenoh's shared memory where the machine allows
/// it (docs/protocol.md), through the socket otherwise.
#[test]
fn box_pushing_on_the_worker_pools_is_bitwise_equal() {
    check(
        TaskKind::BoxPushing,
        6,
        AutoresetMode::NextStep,
        vec![View::Student],
        5,
    );
}

/// One env: the simulation steps it on the calling thread, not the pool.
#[test]
fn a_single_env_is_bitwise_equal() {
    check(
        TaskKind::Pursuit,
        1,
        AutoresetMode::NextStep,
        vec![View::Student, View::OracleGlobal],
        9,
    );
}

/// A batch is created already reset with seeds `seed + i` (docs/protocol.md):
/// stepping right after creation equals stepping after an explicit reset
/// with those seeds.
#[test]
fn creation_equals_reset_with_the_creation_seeds() {
    let server = start_server();
    let client = HttpClient::new(&server.url());
    let mut req = CreateBatch::new(TaskKind::BoxPushing, 3);
    req.seed = 77;
    req.views = vec![View::Student, View::State];
    let mut fresh = client.create(&req, Format::Safetensors).unwrap();
    let mut reset = LocalBatch::new(req).unwrap();
    reset.reset(Some(&[77, 78, 79]), None).unwrap();
    let mut rng = Mix(5);
    for t in 0..50 {
        let a = rng.actions(3 * 3 * 2, 50.0);
        assert_eq!(fresh.step(&a).unwrap(), reset.step(&a).unwrap(), "step {t}");
    }
}

/// Remote batches with their requests in flight together (`InFlight`, as
/// the `*-inflight` rows of `bench transport` step them): the answers are
/// the in-process batch's, over HTTP and zenoh, `f32` and `packed`.
#[test]
fn batches_in_flight_over_http_and_zenoh_are_bitwise_equal() {
    use codimad_client::{InFlight, SendBatch};
    let server = start_dual_server();
    let client = HttpClient::new(&server.url());
    let zclient = zenoh_client(&server, None);
    let mut req = CreateBatch::new(TaskKind::BoxPushing, 2);
    req.seed = 9;
    req.autoreset = AutoresetMode::SameStep;
    let packed = CreateBatch {
        obs_encoding: ObsEncoding::Packed,
        ..req.clone()
    };
    let batches: Vec<SendBatch> = vec![
        Box::new(client.create(&packed, Format::Safetensors).unwrap()),
        Box::new(zclient.create(&packed, Format::Safetensors).unwrap()),
        Box::new(zclient.create(&req, Format::Safetensors).unwrap()),
        Box::new(client.create(&req, Format::Safetensors).unwrap()),
    ];
    let k = batches.len();
    let mut pool = InFlight::new(batches).unwrap();
    let mut local = LocalBatch::new(req.clone()).unwrap();
    let seeds = [5, 6];
    let first = local.reset(Some(&seeds), None).unwrap();
    let len = 2 * local.n_robots() * 2;
    let max = local.action_space().high;
    let mut rng = Mix(9);
    let plan: Vec<Vec<f32>> = (0..STEPS).map(|_| rng.actions(len, max * 1.2)).collect();
    let mut want = Vec::new();
    for a in &plan {
        want.push(local.step(a).unwrap());
    }
    for j in 0..k {
        assert_eq!(pool.reset(j, Some(&seeds), None).unwrap(), first);
        pool.send(j, plan[0].clone()).unwrap();
    }
    for t in 0..STEPS {
        for j in 0..k {
            let got = pool.recv(j).unwrap();
            assert_eq!(bits(&got), bits(&want[t]), "step {t}, batch {j}");
            assert_eq!(got, want[t], "step {t}, batch {j}");
            if t + 1 < STEPS {
                pool.send(j, plan[t + 1].clone()).unwrap();
            }
        }
    }
    assert!(
        want.iter().any(|o| !o.final_obs.is_empty()),
        "the run must cross an episode end"
    );
    drop(pool);
    assert_eq!(server.service.session_count(), 0, "dropped batches close");
}
