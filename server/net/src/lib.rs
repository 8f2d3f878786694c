//! The CoDiMAD environment server: any agent, in any language, steps the
//! same batched simulations over the network.
//!
//! ```
//! use codimad_server::{codec, CreateBatch, Service};
//! use codimad_sim::TaskKind;
//!
//! let service = Service::default();
//! let batch = service.create(CreateBatch::new(TaskKind::Coverage, 2)).unwrap();
//! let actions = vec![0.0f32; 2 * 3 * 2]; // [M, N, 2]
//! let out = service
//!     .step(&batch.session_id, &actions, |env| Ok(codec::step_output(env)))
//!     .unwrap();
//! assert_eq!(out.reward.len(), 2);
//! service.close(&batch.session_id).unwrap();
//! ```
//!
//! The protocol itself (wire types, codec, error codes, operations, the
//! zenoh key layout) is the `codimad-proto` crate, shared with the clients;
//! its modules are re-exported here under their old names.
//!
//! # Layout
//! - [`service`]: sessions and their batches, limits, idle eviction; no I/O.
//! - [`handler`]: [`Service::handle`], the one request path of every
//!   transport (token, formats, lateness, error scrubbing).
//! - [`metrics`]: the request counters every transport feeds.
//! - [`http`] (feature `http`): the axum adapter, the OpenAPI document and
//!   the viewer.
//! - [`zenoh`] (feature `zenoh`): the zenoh adapter (one queryable under
//!   `codimad/<server-id>/...`).
//! - [`robot_io`] (feature `zenoh`): robot-I/O sessions, driven by the
//!   server, one set of keys per robot.

pub use codimad_proto as proto;
pub use codimad_proto::{codec, error, op, wire};

pub mod handler;
#[cfg(feature = "http")]
pub mod http;
pub mod metrics;
#[cfg(feature = "zenoh")]
pub mod robot_io;
pub mod service;
#[cfg(feature = "zenoh")]
pub mod zenoh;

pub use codec::Format;
pub use error::{ApiError, ApiResult, ErrorCode};
pub use handler::{Answer, Call, Status};
pub use op::{Op, SessionOp};
pub use service::{Limits, RobotIoHost, Service};
pub use wire::{
    BatchInfo, BoxSpace, CreateBatch, LimitsInfo, ObsEncoding, Observation, ResetRequest,
    ServerInfo, StepOutput, TaskInfo, Tensor, ViewSpec, PROTOCOL_VERSION,
};
