//! `InFlight`: K batches with their requests in flight give the answers of
//! the same batches stepped one after another, and every misuse is a
//! `Usage` error, not a panic or a lost answer.

use codimad_client::{
    ClientError, CreateBatch, EnvBatch, InFlight, LocalBatch, SendBatch, StepOutput,
};
use codimad_sim::{AutoresetMode, TaskKind};

fn req(seed: u64) -> CreateBatch {
    let mut r = CreateBatch::new(TaskKind::Pursuit, 3);
    r.seed = seed;
    r.autoreset = AutoresetMode::SameStep;
    r
}

/// Actions of batch `k` at step `t`, different for every (k, t, cell).
fn actions(k: usize, t: usize, len: usize, max: f32) -> Vec<f32> {
    (0..len)
        .map(|i| (((i * 7 + t * 13 + k * 5) % 11) as f32 - 5.0) / 5.0 * max)
        .collect()
}

fn is_usage(e: &ClientError) -> bool {
    matches!(e, ClientError::Usage(_))
}

#[test]
fn answers_equal_those_of_the_batches_stepped_in_turn() {
    const K: usize = 3;
    const STEPS: usize = 230; // past an episode end (200 steps)
    let mut serial: Vec<LocalBatch> = (0..K)
        .map(|k| LocalBatch::new(req(40 + k as u64)).unwrap())
        .collect();
    let batches: Vec<SendBatch> = (0..K)
        .map(|k| Box::new(LocalBatch::new(req(40 + k as u64)).unwrap()) as SendBatch)
        .collect();
    let mut pool = InFlight::new(batches).unwrap();
    assert_eq!(pool.len(), K);
    let len = pool.spec(0).unwrap().num_envs * pool.spec(0).unwrap().n_robots * 2;
    let max = pool.spec(0).unwrap().action_space.high;
    for (k, b) in serial.iter_mut().enumerate() {
        let seeds = [k as u64 * 10, k as u64 * 10 + 1, k as u64 * 10 + 2];
        assert_eq!(
            pool.reset(k, Some(&seeds), None).unwrap(),
            b.reset(Some(&seeds), None).unwrap()
        );
        pool.send(k, actions(k, 0, len, max)).unwrap();
    }
    let mut ended = 0;
    for t in 0..STEPS {
        // Answers read in a rotating order, so a batch is read while the
        // others' requests are still in flight.
        for j in 0..K {
            let k = (j + t) % K;
            let got: StepOutput = pool.recv(k).unwrap();
            let want = serial[k].step(&actions(k, t, len, max)).unwrap();
            ended += want.final_info.iter().flatten().count();
            assert_eq!(got, want, "step {t}, batch {k}");
            pool.send(k, actions(k, t + 1, len, max)).unwrap();
        }
    }
    assert!(ended > 0, "the run must cross an episode end");
}

#[test]
fn misuse_is_a_usage_error_and_loses_no_answer() {
    let batches: Vec<SendBatch> = (0..2)
        .map(|k| Box::new(LocalBatch::new(req(k)).unwrap()) as SendBatch)
        .collect();
    let mut pool = InFlight::new(batches).unwrap();
    let len = 3 * 3 * 2;
    assert!(is_usage(&pool.recv(0).unwrap_err()), "nothing in flight");
    assert!(
        is_usage(&pool.send(2, vec![0.0; len]).unwrap_err()),
        "no batch 2"
    );
    assert!(is_usage(&pool.spec(5).unwrap_err()));
    pool.send(0, vec![0.0; len]).unwrap();
    assert!(pool.is_pending(0).unwrap());
    assert!(
        is_usage(&pool.send(0, vec![0.0; len]).unwrap_err()),
        "twice"
    );
    assert!(
        is_usage(&pool.reset(0, None, None).unwrap_err()),
        "reset mid-step"
    );
    // The refusals above lost nothing: the first request's answer is there.
    let out = pool.recv(0).unwrap();
    assert_eq!(out.reward.len(), 3);
    assert!(!pool.is_pending(0).unwrap());
    // A bad action is the batch's own error, through recv; the pool goes on.
    pool.send(1, vec![0.0; len - 1]).unwrap();
    let e = pool.recv(1).unwrap_err();
    assert!(e.is(codimad_client::ErrorCode::ShapeMismatch), "{e}");
    pool.send(1, vec![0.0; len]).unwrap();
    assert_eq!(pool.recv(1).unwrap().reward.len(), 3);
    assert!(
        is_usage(&InFlight::new(Vec::new()).err().unwrap()),
        "empty pool"
    );
}

/// Dropping a pool with a request in flight ends its workers (the test
/// would hang otherwise) and drops their batches.
#[test]
fn a_pool_dropped_mid_flight_ends() {
    let b: SendBatch = Box::new(LocalBatch::new(req(1)).unwrap());
    let mut pool = InFlight::new(vec![b]).unwrap();
    pool.send(0, vec![0.0; 18]).unwrap();
    drop(pool);
}
