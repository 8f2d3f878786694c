//! `InFlight`: K batches with their requests in flight give the answers of
//! the same batches stepped one after another, and every misuse is a
//! `Usage` error, not a panic or a lost answer.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use codimad_client::{
    BatchInfo, ClientError, ClientResult, CreateBatch, EnvBatch, InFlight, LocalBatch, Observation,
    SendBatch, StepOutput, UsageError,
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

fn usage(e: ClientError) -> UsageError {
    match e {
        ClientError::Usage(u) => u,
        other => panic!("not a usage error: {other}"),
    }
}

/// A local batch that says when it is dropped, and panics when stepped
/// with a NaN in its first action.
struct Watched {
    inner: LocalBatch,
    dropped: Arc<AtomicBool>,
}

impl EnvBatch for Watched {
    fn spec(&self) -> &BatchInfo {
        self.inner.spec()
    }
    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation> {
        self.inner.reset(seeds, mask)
    }
    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput> {
        if actions.first().is_some_and(|a| a.is_nan()) {
            panic!("the watched batch was told to panic");
        }
        self.inner.step(actions)
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        self.dropped.store(true, Ordering::SeqCst);
    }
}

fn watched(seed: u64) -> (SendBatch, Arc<AtomicBool>) {
    let dropped = Arc::new(AtomicBool::new(false));
    let b = Watched {
        inner: LocalBatch::new(req(seed)).unwrap(),
        dropped: dropped.clone(),
    };
    (Box::new(b), dropped)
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
    assert_eq!(
        usage(pool.recv(0).unwrap_err()),
        UsageError::NothingInFlight(0)
    );
    assert_eq!(
        usage(pool.send(2, vec![0.0; len]).unwrap_err()),
        UsageError::NoSuchBatch { k: 2, len: 2 }
    );
    assert_eq!(
        usage(pool.spec(5).unwrap_err()),
        UsageError::NoSuchBatch { k: 5, len: 2 }
    );
    pool.send(0, vec![0.0; len]).unwrap();
    assert!(pool.is_pending(0).unwrap());
    assert_eq!(
        usage(pool.send(0, vec![0.0; len]).unwrap_err()),
        UsageError::AlreadyInFlight(0)
    );
    assert_eq!(
        usage(pool.reset(0, None, None).unwrap_err()),
        UsageError::ResetInFlight(0)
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
    assert_eq!(
        usage(InFlight::new(Vec::new()).err().unwrap()),
        UsageError::NoBatches
    );
}

/// Dropping a pool with a request in flight ends its workers and drops
/// their batches (so remote batches close their sessions) before `drop`
/// returns.
#[test]
fn a_pool_dropped_mid_flight_drops_its_batches() {
    let (a, a_dropped) = watched(1);
    let (b, b_dropped) = watched(2);
    let mut pool = InFlight::new(vec![a, b]).unwrap();
    pool.send(0, vec![0.0; 18]).unwrap();
    assert!(!a_dropped.load(Ordering::SeqCst));
    drop(pool);
    assert!(
        a_dropped.load(Ordering::SeqCst),
        "the batch with a step in flight"
    );
    assert!(b_dropped.load(Ordering::SeqCst), "the idle batch");
}

/// A batch that panics on its worker is an error with the panic's
/// message, from `recv` and from every later call on that batch; the
/// other batches go on.
#[test]
fn a_panicking_batch_is_an_error_with_its_message() {
    let (a, _) = watched(1);
    let (b, _) = watched(2);
    let mut pool = InFlight::new(vec![a, b]).unwrap();
    let mut bad = vec![0.0; 18];
    bad[0] = f32::NAN;
    pool.send(0, bad).unwrap();
    let e = pool.recv(0).unwrap_err();
    assert!(
        matches!(&e, ClientError::Transport(m) if m.contains("told to panic")),
        "{e}"
    );
    assert!(matches!(
        pool.send(0, vec![0.0; 18]),
        Err(ClientError::Transport(_))
    ));
    pool.send(1, vec![0.0; 18]).unwrap();
    assert_eq!(pool.recv(1).unwrap().reward.len(), 3);
}
