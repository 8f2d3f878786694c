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
//! # Layout
//! - [`service`]: sessions and their batches, limits, idle eviction; no I/O.
//! - [`codec`]: the safetensors and JSON bodies of reset and step.
//! - [`wire`]: the JSON control messages and the owned step results.
//! - [`error`]: [`ApiError`] and its stable codes.
//! - [`http`] (feature `http`): the axum adapter, metrics and OpenAPI document.
//! - [`zenoh`] (feature `zenoh`): the zenoh adapter (queryables under
//!   `codimad/<server-id>/...`) and the loopback-safe session config.

pub mod codec;
pub mod error;
#[cfg(feature = "http")]
pub mod http;
pub mod service;
pub mod wire;
#[cfg(feature = "zenoh")]
pub mod zenoh;

pub use codec::Format;
pub use error::{ApiError, ApiResult, ErrorCode};
pub use service::{Limits, Service};
pub use wire::{
    BatchInfo, BoxSpace, CreateBatch, LimitsInfo, Observation, ResetRequest, ServerInfo,
    StepOutput, TaskInfo, Tensor, ViewSpec, PROTOCOL_VERSION,
};
