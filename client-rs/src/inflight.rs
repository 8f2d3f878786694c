//! Several batches with their step requests in flight together, as Sample
//! Factory's double-buffered sampling runs them: while one batch's request
//! crosses the link and its server steps, the caller acts on another
//! batch's observations. The caller says which batch it waits for (there is
//! no "whichever is ready" as in EnvPool's asynchronous mode), so a slow
//! batch holds up the loop at its turn.
//!
//! Over a link, a lockstep batch waits a whole round trip (the wire, the
//! delay both ways, the server's step) between two steps, and the server
//! idles while the answer travels. With K batches of M / K envs in flight
//! the waits overlap, so the throughput is held by the slowest stage (the
//! link's rate or the server's step), not by their sum. Each batch is its
//! own session, stepped by its own worker thread; the caller's loop is
//!
//! ```
//! use codimad_client::{CreateBatch, InFlight, LocalBatch, SendBatch};
//! use codimad_sim::TaskKind;
//!
//! let mut batches: Vec<SendBatch> = Vec::new();
//! for _ in 0..2 {
//!     batches.push(Box::new(LocalBatch::new(CreateBatch::new(TaskKind::Coverage, 4)).unwrap()));
//! }
//! let mut pool = InFlight::new(batches).unwrap();
//! let zeros = vec![0.0; 4 * 3 * 2];
//! for k in 0..pool.len() {
//!     pool.send(k, zeros.clone()).unwrap(); // prime every batch
//! }
//! for step in 0..10 {
//!     let k = step % pool.len();
//!     let out = pool.recv(k).unwrap(); // batch k's answer
//!     assert_eq!(out.reward.len(), 4);
//!     pool.send(k, zeros.clone()).unwrap(); // its next actions, from `out`
//! }
//! ```
//!
//! The answers are those of the batches stepped one after another: the
//! overlap changes when a request is made, never what it returns.
//!
//! Dropping the pool waits for the requests still in flight (at most the
//! batches' own timeouts) and closes every batch's session.
//!
//! # Layout
//! - [`InFlight`]: the batches, `send` / `recv` per batch, `reset`.
//! - [`UsageError`]: the calls that do not fit the pool's state.
//! - `Worker`: one batch on its own thread, fed by a channel.

use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::thread::JoinHandle;

use crate::{BatchInfo, ClientError, ClientResult, EnvBatch, Observation, StepOutput};

/// A batch that can be moved to its worker thread.
pub type SendBatch = Box<dyn EnvBatch + Send>;

/// What a worker is asked to do.
enum Job {
    Step(Vec<f32>),
    Reset(Option<Vec<u64>>, Option<Vec<bool>>),
}

/// What a worker answers.
enum Answer {
    Step(ClientResult<StepOutput>),
    Reset(ClientResult<Observation>),
}

/// One batch on its own thread.
struct Worker {
    spec: BatchInfo,
    jobs: Option<SyncSender<Job>>,
    answers: Receiver<Answer>,
    /// A step request sent and not yet received.
    pending: bool,
    thread: Option<JoinHandle<()>>,
}

impl Worker {
    fn start(k: usize, mut batch: SendBatch) -> ClientResult<Self> {
        let spec = batch.spec().clone();
        let (jobs, job_rx) = sync_channel::<Job>(1);
        let (answer_tx, answers) = sync_channel::<Answer>(1);
        let thread = std::thread::Builder::new()
            // Linux keeps 15 bytes of a thread's name.
            .name(format!("inflight-{k}"))
            .spawn(move || {
                // Ends when the pool drops its sender (or stops listening).
                for job in job_rx {
                    let answer = match job {
                        Job::Step(actions) => Answer::Step(batch.step(&actions)),
                        Job::Reset(seeds, mask) => {
                            Answer::Reset(batch.reset(seeds.as_deref(), mask.as_deref()))
                        }
                    };
                    if answer_tx.send(answer).is_err() {
                        break;
                    }
                }
            })?;
        Ok(Self {
            spec,
            jobs: Some(jobs),
            answers,
            pending: false,
            thread: Some(thread),
        })
    }

    fn submit(&mut self, job: Job) -> ClientResult<()> {
        match self.jobs.as_ref().map(|j| j.send(job)) {
            Some(Ok(())) => Ok(()),
            _ => Err(self.gone()),
        }
    }

    fn answer(&mut self) -> ClientResult<Answer> {
        self.answers.recv().map_err(|_| self.gone())
    }

    /// The error of a worker that has ended: its panic's message when its
    /// batch panicked.
    fn gone(&mut self) -> ClientError {
        let why = match self.thread.take().map(JoinHandle::join) {
            Some(Err(p)) => p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".into()),
            _ => "it has ended".into(),
        };
        ClientError::Transport(format!("the batch's worker thread stopped: {why}"))
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // Closing the channel ends the worker's loop; joining lets its
        // batch close its session before the pool is gone.
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A call that does not fit the state of an [`InFlight`] pool; the call
/// is refused and nothing in flight is lost.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum UsageError {
    /// A pool needs at least one batch.
    #[error("InFlight needs at least one batch")]
    NoBatches,
    /// The batch index is out of range.
    #[error("batch {k} does not exist (the pool has {len})")]
    NoSuchBatch {
        /// The index asked for.
        k: usize,
        /// K, the pool's number of batches.
        len: usize,
    },
    /// `send` while the batch's last step is not received yet.
    #[error("batch {0} already has a step in flight: recv it first")]
    AlreadyInFlight(usize),
    /// `recv` with no step of the batch in flight.
    #[error("batch {0} has no step in flight")]
    NothingInFlight(usize),
    /// `reset` while a step of the batch is in flight.
    #[error("batch {0} has a step in flight: recv it before a reset")]
    ResetInFlight(usize),
}

/// K batches, each stepped by its own worker thread, with at most one step
/// request of each in flight.
pub struct InFlight {
    workers: Vec<Worker>,
}

impl InFlight {
    /// Starts one worker per batch (at least one batch).
    pub fn new(batches: Vec<SendBatch>) -> ClientResult<Self> {
        if batches.is_empty() {
            return Err(UsageError::NoBatches.into());
        }
        let workers = batches
            .into_iter()
            .enumerate()
            .map(|(k, b)| Worker::start(k, b))
            .collect::<ClientResult<Vec<_>>>()?;
        Ok(Self { workers })
    }

    /// K, the number of batches.
    pub fn len(&self) -> usize {
        self.workers.len()
    }

    /// Always false: a pool holds at least one batch.
    pub fn is_empty(&self) -> bool {
        self.workers.is_empty()
    }

    /// The description of batch `k`.
    pub fn spec(&self, k: usize) -> ClientResult<&BatchInfo> {
        Ok(&self.worker(k)?.spec)
    }

    /// Whether batch `k` has a step request in flight.
    pub fn is_pending(&self, k: usize) -> ClientResult<bool> {
        Ok(self.worker(k)?.pending)
    }

    /// Sends batch `k` its `[M_k, N, 2]` actions and returns at once; its
    /// answer comes from [`InFlight::recv`]. Refused while a request of
    /// `k` is in flight (the refused actions are dropped). A bad action
    /// (shape, NaN) is refused by the batch and comes back from `recv`.
    pub fn send(&mut self, k: usize, actions: Vec<f32>) -> ClientResult<()> {
        let w = self.worker_mut(k)?;
        if w.pending {
            return Err(UsageError::AlreadyInFlight(k).into());
        }
        w.submit(Job::Step(actions))?;
        w.pending = true;
        Ok(())
    }

    /// Waits for batch `k`'s answer to its last [`InFlight::send`].
    pub fn recv(&mut self, k: usize) -> ClientResult<StepOutput> {
        let w = self.worker_mut(k)?;
        if !w.pending {
            return Err(UsageError::NothingInFlight(k).into());
        }
        w.pending = false;
        match w.answer()? {
            Answer::Step(out) => out,
            Answer::Reset(_) => Err(ClientError::Protocol(format!(
                "batch {k}: a reset answer came for a step"
            ))),
        }
    }

    /// Resets batch `k` (as [`EnvBatch::reset`]) and waits for it; refused
    /// while a step of `k` is in flight.
    pub fn reset(
        &mut self,
        k: usize,
        seeds: Option<&[u64]>,
        mask: Option<&[bool]>,
    ) -> ClientResult<Observation> {
        let w = self.worker_mut(k)?;
        if w.pending {
            return Err(UsageError::ResetInFlight(k).into());
        }
        w.submit(Job::Reset(
            seeds.map(<[u64]>::to_vec),
            mask.map(<[bool]>::to_vec),
        ))?;
        match w.answer()? {
            Answer::Reset(obs) => obs,
            Answer::Step(_) => Err(ClientError::Protocol(format!(
                "batch {k}: a step answer came for a reset"
            ))),
        }
    }

    fn worker(&self, k: usize) -> ClientResult<&Worker> {
        let len = self.workers.len();
        self.workers
            .get(k)
            .ok_or_else(|| UsageError::NoSuchBatch { k, len }.into())
    }

    fn worker_mut(&mut self, k: usize) -> ClientResult<&mut Worker> {
        let len = self.workers.len();
        self.workers
            .get_mut(k)
            .ok_or_else(|| UsageError::NoSuchBatch { k, len }.into())
    }
}
