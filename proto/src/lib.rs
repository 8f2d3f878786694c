//! The CoDiMAD protocol: what a server and its clients both speak, defined
//! once. The server (`codimad-server`) and the Rust client
//! (`codimad-client`) depend on this crate and not on each other.
//!
//! ```
//! use codimad_proto::{codec, CreateBatch, Format, Op, SessionOp};
//! use codimad_sim::TaskKind;
//!
//! let req = CreateBatch::new(TaskKind::Pursuit, 4);
//! assert_eq!(req.num_envs, 4);
//! let body = codec::encode_step_request(Format::Json, &[0.0; 4 * 3 * 2], 4, 3).unwrap();
//! assert_eq!(codec::decode_step_request(Format::Json, &body, 4, 3).unwrap().len(), 24);
//! let op = Op::session("abc", SessionOp::Step);
//! assert_eq!(op.key("lab"), "codimad/lab/sessions/abc/step");
//! ```
//!
//! # Layout
//! - [`wire`]: the JSON control messages and the owned step results.
//! - [`codec`]: the safetensors and JSON bodies of reset and step.
//! - [`pack`]: the exact `packed` observation encoding of grid planes.
//! - [`error`]: [`ApiError`], its stable [`ErrorCode`]s, and [`ApiCode`] for
//!   a code a client may not know yet.
//! - [`op`]: [`Op`], the operations every transport carries, and the zenoh
//!   key layout.
//! - [`robot_io`]: the robot-I/O session mode (one process per robot):
//!   its request, frames, reports and keys.
//! - [`net`] (feature `zenoh`): the loopback-safe zenoh config and the zenoh
//!   encodings of the body formats.

pub mod codec;
pub mod error;
#[cfg(feature = "zenoh")]
pub mod net;
pub mod op;
pub mod pack;
pub mod robot_io;
pub mod wire;

pub use codec::Format;
pub use error::{ApiCode, ApiError, ApiResult, ErrorCode};
/// The array crate of [`Observation::array`], re-exported so that users
/// name the same version.
pub use ndarray;
pub use op::{Op, SessionOp};
pub use wire::{
    BatchInfo, BoxSpace, CreateBatch, LimitsInfo, ObsEncoding, Observation, ResetRequest,
    ServerInfo, StepOutput, TaskInfo, Tensor, ViewSpec, PROTOCOL_VERSION,
};
