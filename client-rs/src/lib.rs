//! The Rust client of CoDiMAD: one trait, [`EnvBatch`], for a batch of
//! environments, whether it runs in this process or on a server.
//!
//! ```
//! use codimad_client::{CreateBatch, EnvBatch, LocalBatch};
//! use codimad_sim::TaskKind;
//!
//! let mut batch = LocalBatch::new(CreateBatch::new(TaskKind::Coverage, 2)).unwrap();
//! batch.reset(Some(&[7, 8]), None).unwrap();
//! let out = batch.step(&vec![0.0; batch.num_envs() * batch.n_robots() * 2]).unwrap();
//! assert_eq!(out.reward.len(), 2);
//! ```
//!
//! A policy written against `&mut dyn EnvBatch` runs unchanged on
//! [`LocalBatch`] (in-process `VecEnv`), [`HttpBatch`] (a remote server over
//! HTTP) and [`ZenohBatch`] (a server on a zenoh network), and gets the same
//! bits from all three.
//!
//! # Layout
//! - [`EnvBatch`]: the trait.
//! - [`local`]: [`LocalBatch`], the simulation in this process.
//! - [`http`]: [`HttpClient`] and [`HttpBatch`], the blocking HTTP back end.
//! - [`zenoh`] (feature `zenoh`, on by default): [`ZenohClient`] and
//!   [`ZenohBatch`], the zenoh back end, and [`discover`] for the servers of
//!   a zenoh network.
//! - [`inflight`]: [`InFlight`], several batches with their step requests
//!   in flight together (double-buffered stepping across a link).
//! - [`ClientError`]: every failure, with the server's code and message.
//!
//! The protocol (wire types, codec, error codes) is the `codimad-proto`
//! crate, which the server shares; this crate does not depend on the server.

pub mod http;
pub mod inflight;
pub mod local;
#[cfg(feature = "zenoh")]
pub mod zenoh;

#[cfg(feature = "zenoh")]
pub use self::zenoh::{discover, open_session, ZenohBatch, ZenohClient};
pub use codimad_proto as proto;
pub use codimad_proto::ndarray;
#[cfg(feature = "zenoh")]
pub use codimad_proto::net::{NetConfig, ZenohMode};
pub use codimad_proto::{
    ApiCode, BatchInfo, BoxSpace, CreateBatch, ErrorCode, Format, ObsEncoding, Observation,
    StepOutput, Tensor, ViewSpec,
};
pub use http::{HttpBatch, HttpClient};
pub use inflight::{InFlight, SendBatch, UsageError};
pub use local::LocalBatch;

/// Everything a client call can fail with.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// The server (or the in-process service) refused the request.
    #[error("{code}: {message}")]
    Api {
        /// HTTP status, when it came over HTTP (`None` over zenoh).
        status: Option<u16>,
        /// The server's stable error code, e.g. `shape_mismatch` (or one
        /// this build does not know).
        code: ApiCode,
        /// The server's message.
        message: String,
    },
    /// The request did not get an answer (connection refused, timeout, ...).
    #[error("transport error: {0}")]
    Transport(String),
    /// The answer could not be read.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// The call does not fit the state of the object it was made on (a
    /// receive with no request in flight, a batch index out of range).
    #[error("usage error: {0}")]
    Usage(#[from] UsageError),
    /// A local operation failed: a file of a decorator that saves
    /// episodes, the start of a worker thread.
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
}

impl ClientError {
    /// The server's error code, if the server answered with one.
    pub fn code(&self) -> Option<&ApiCode> {
        match self {
            ClientError::Api { code, .. } => Some(code),
            _ => None,
        }
    }

    /// Whether this is the server error `code`.
    pub fn is(&self, code: ErrorCode) -> bool {
        self.code().and_then(ApiCode::known) == Some(code)
    }

    /// The error of an error answer's body (HTTP `status`, `None` over
    /// zenoh): the one place both back ends read error bodies.
    pub fn from_error_body(status: Option<u16>, body: &[u8]) -> Self {
        let (code, message) = codimad_proto::error::parse_error_body(body);
        ClientError::Api {
            status,
            code,
            message,
        }
    }
}

impl From<codimad_proto::ApiError> for ClientError {
    fn from(e: codimad_proto::ApiError) -> Self {
        ClientError::Api {
            status: None,
            code: ApiCode::Known(e.code),
            message: e.message,
        }
    }
}

impl From<codimad_sim::SimError> for ClientError {
    fn from(e: codimad_sim::SimError) -> Self {
        codimad_proto::ApiError::from(e).into()
    }
}

/// Result alias of the client.
pub type ClientResult<T> = Result<T, ClientError>;

/// A batch of M environments of N robots, stepped together.
///
/// Actions are `[M, N, 2]` f32 velocity commands, row-major. Observations
/// hold the views chosen at creation, with the shapes of
/// [`BatchInfo::views`].
pub trait EnvBatch {
    /// The batch's description: task, M, N, spaces, views, config.
    fn spec(&self) -> &BatchInfo;

    /// Resets envs: `seeds` (length M) gives new seeds, `None` lets each
    /// env draw its own; `mask` (length M) limits the reset to the marked envs.
    /// Returns the observations of the whole batch.
    fn reset(&mut self, seeds: Option<&[u64]>, mask: Option<&[bool]>) -> ClientResult<Observation>;

    /// Steps every env with `[M, N, 2]` actions.
    fn step(&mut self, actions: &[f32]) -> ClientResult<StepOutput>;

    /// M.
    fn num_envs(&self) -> usize {
        self.spec().num_envs
    }

    /// N.
    fn n_robots(&self) -> usize {
        self.spec().n_robots
    }

    /// The action space of one step, `[M, N, 2]` in `[-max_speed, max_speed]`.
    fn action_space(&self) -> &BoxSpace {
        &self.spec().action_space
    }

    /// The observation views with their batch shapes.
    fn observation_spaces(&self) -> &[ViewSpec] {
        &self.spec().views
    }

    /// The simulation behind the batch when it runs in this process
    /// ([`LocalBatch`]), for teachers that read the privileged state (the
    /// scripted team); `None` over the network.
    fn simulation(&self) -> Option<&codimad_sim::VecEnv> {
        None
    }
}
