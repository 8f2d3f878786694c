//! The one request path of every transport: [`Service::handle`] takes an
//! [`Op`] with its body and headers, whatever carried them, and gives the
//! answer to encode. The HTTP and zenoh adapters only decode a request into
//! a [`Call`] and encode the [`Answer`] (or the error) back.
//!
//! What both transports share lives here, once:
//! - the token check ([`Service::authorize`]);
//! - the body formats (`Content-Type` / zenoh encoding, `Accept`);
//! - the lateness check ([`Service::late`]);
//! - internal-error scrubbing ([`public`]);
//! - which calls are cheap enough for a transport's own I/O thread
//!   ([`Service::runs_inline`]).
//!
//! # Layout
//! - [`Call`]: one decoded request.
//! - [`Answer`] and [`Status`]: what to send back.
//! - [`Service::handle`] and its helpers.

use std::ops::DerefMut;
use std::time::Instant;

pub use codimad_proto::codec::no_buffer;
use codimad_proto::codec::{self, Body, Format};
use codimad_proto::robot_io::RobotIoRequest;
use codimad_proto::{ApiError, ApiResult, CreateBatch, ErrorCode, Op, SessionOp};

use crate::service::Service;

/// One request, as a transport decoded it.
#[derive(Debug, Clone, Copy)]
pub struct Call<'a> {
    /// What is asked.
    pub op: &'a Op,
    /// The body's media type as the request named it (`Content-Type`, or
    /// the zenoh encoding); `None`: not named, which means safetensors for
    /// reset and step bodies.
    pub content_type: Option<&'a str>,
    /// The reply's media type asked for (`Accept`, or the zenoh attachment's
    /// `accept`); `None`: the request's.
    pub accept: Option<&'a str>,
    /// The body (empty when there is none).
    pub body: &'a [u8],
    /// The bearer token given, if any.
    pub token: Option<&'a str>,
}

/// How an answer maps onto HTTP's status line (zenoh has only ok and error).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// 200, with a body.
    Ok,
    /// 201, a new session's description.
    Created,
    /// The session is closed: HTTP answers 204 with no body, zenoh `{}`.
    Closed,
}

/// A successful answer: its status, format and body.
pub struct Answer<B> {
    /// Which success.
    pub status: Status,
    /// The body's format.
    pub format: Format,
    /// The body: a `Vec`, or a buffer of the transport's own (zenoh's
    /// shared memory) when the encoder was given one.
    pub body: Body<B>,
}

impl<B: std::ops::Deref<Target = [u8]>> std::fmt::Debug for Answer<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Answer")
            .field("status", &self.status)
            .field("format", &self.format)
            .field("bytes", &self.body.len())
            .finish()
    }
}

impl<B> Answer<B> {
    /// A 200 answer with an encoded body.
    fn ok(format: Format, body: Body<B>) -> Self {
        Answer {
            status: Status::Ok,
            format,
            body,
        }
    }

    fn json<T: serde::Serialize>(status: Status, v: &T) -> ApiResult<Self> {
        let bytes = serde_json::to_vec(v)
            .map_err(|e| ApiError::new(ErrorCode::Internal, format!("encoding JSON: {e}")))?;
        Ok(Answer {
            status,
            format: Format::Json,
            body: Body::Vec(bytes),
        })
    }
}

/// The error as a client may see it: an `internal` error's details go to
/// the server log, and the client gets a fixed message.
pub fn public(e: ApiError) -> ApiError {
    if e.code == ErrorCode::Internal {
        tracing::error!(message = %e.message, "internal error");
        ApiError::new(
            ErrorCode::Internal,
            "internal server error (see the server log)",
        )
    } else {
        e
    }
}

impl Service {
    /// Checks the token given with a request against the server's (none
    /// set: every request passes).
    pub fn authorize(&self, given: Option<&str>) -> ApiResult<()> {
        match self.token() {
            Some(token) if !same_secret(given.unwrap_or("").as_bytes(), token.as_bytes()) => {
                Err(ApiError::new(
                    ErrorCode::Unauthorized,
                    "missing or wrong token (HTTP: send `Authorization: Bearer <token>`; \
                     zenoh: the query attachment {\"token\": ...})",
                ))
            }
            _ => Ok(()),
        }
    }

    /// The `timeout` error of a request begun at `t0`, if it ran past the
    /// request timeout: the work is done, but the client was promised an
    /// answer within the limit.
    pub fn late(&self, t0: Instant) -> Option<ApiError> {
        let limit = self.limits().request_timeout;
        (t0.elapsed() > limit).then(|| {
            ApiError::new(
                ErrorCode::Timeout,
                format!("the request took longer than {} ms", limit.as_millis()),
            )
        })
    }

    /// Whether `op` is cheap enough to run on a transport's own I/O thread:
    /// no step or reset of more than `max_agents` robots in all, nothing
    /// that waits for a session's lock, no create. Never waits.
    pub fn runs_inline(&self, op: &Op, max_agents: usize) -> bool {
        match op {
            Op::Info | Op::Tasks => true,
            Op::Create | Op::RobotIo => false,
            Op::Session { id, op } => match op {
                SessionOp::Step | SessionOp::Reset => self.cheap_call(id, max_agents),
                // `info` reads under the session's lock: never wait for a
                // step in progress on the I/O thread.
                SessionOp::Info => self.cheap_call(id, usize::MAX),
                // `close` takes the session table's lock only.
                SessionOp::Close => true,
            },
        }
    }

    /// Answers one request: the token, the body size and formats are
    /// checked, then the operation runs. Large bodies are encoded into a
    /// buffer from `alloc` where it gives one (zenoh's shared memory).
    pub fn handle<B: DerefMut<Target = [u8]>>(
        &self,
        call: Call<'_>,
        alloc: impl FnOnce(usize) -> Option<B>,
    ) -> ApiResult<Answer<B>> {
        self.authorize(call.token)?;
        let max = self.limits().max_body_bytes;
        if call.body.len() > max {
            return Err(ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!(
                    "the request body is {} bytes; this server accepts at most {max}",
                    call.body.len()
                ),
            ));
        }
        let req_fmt = Format::from_content_type(call.content_type)?;
        let resp_fmt = Format::for_response(call.accept, req_fmt);
        match call.op {
            Op::Info => Answer::json(Status::Ok, &self.info()),
            Op::Tasks => Answer::json(Status::Ok, &serde_json::json!({ "tasks": self.tasks() })),
            Op::Create => self.handle_create(call, req_fmt),
            Op::RobotIo => self.handle_robot_io(call, req_fmt),
            Op::Session { id, op } => match op {
                SessionOp::Info => Answer::json(Status::Ok, &self.batch_info(id)?),
                SessionOp::Close => {
                    self.close(id)?;
                    tracing::info!(session = %id, "session closed");
                    Answer::json(Status::Closed, &serde_json::json!({}))
                }
                SessionOp::Reset => {
                    let req = codec::decode_reset_request(req_fmt, call.body)?;
                    let enc = self.obs_encoding(id)?;
                    let body = self.reset(id, &req, |env| {
                        codec::encode_reset_response_in(env, resp_fmt, enc, alloc)
                    })?;
                    Ok(Answer::ok(resp_fmt, body))
                }
                SessionOp::Step => {
                    let (m, n) = self.dims(id)?;
                    let enc = self.obs_encoding(id)?;
                    let actions = codec::decode_step_request(req_fmt, call.body, m, n)?;
                    let body = self.step(id, &actions, |env| {
                        codec::encode_step_response_in(env, resp_fmt, enc, alloc)
                    })?;
                    Ok(Answer::ok(resp_fmt, body))
                }
            },
        }
    }

    /// `create`: a JSON body (a body named safetensors is refused).
    fn handle_create<B>(&self, call: Call<'_>, req_fmt: Format) -> ApiResult<Answer<B>> {
        let req: CreateBatch = json_body(&call, req_fmt, "create")?;
        let info = self.create(req)?;
        tracing::info!(session = %info.session_id, task = %info.task, envs = info.num_envs, "session created");
        Answer::json(Status::Created, &info)
    }
}

impl Service {
    /// `robot_io`: a JSON [`RobotIoRequest`] body.
    fn handle_robot_io<B>(&self, call: Call<'_>, req_fmt: Format) -> ApiResult<Answer<B>> {
        let req: RobotIoRequest = json_body(&call, req_fmt, "robot_io")?;
        Answer::json(Status::Created, &self.start_robot_io(req)?)
    }
}

/// The JSON body of operation `what` (a body named otherwise is refused).
fn json_body<T: serde::de::DeserializeOwned>(
    call: &Call<'_>,
    req_fmt: Format,
    what: &str,
) -> ApiResult<T> {
    if call.content_type.is_some() && req_fmt != Format::Json {
        return Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!("{what} takes a JSON body (application/json)"),
        ));
    }
    serde_json::from_slice(call.body)
        .map_err(|e| ApiError::bad_request(format!("malformed {what} request: {e}")))
}

/// Compares a given secret with the expected one in time independent of
/// where the first difference is.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Limits;
    use codimad_sim::TaskKind;

    fn call<'a>(op: &'a Op, body: &'a [u8], token: Option<&'a str>) -> Call<'a> {
        Call {
            op,
            content_type: None,
            accept: None,
            body,
            token,
        }
    }

    #[test]
    fn secrets_compare() {
        assert!(same_secret(b"abc", b"abc"));
        assert!(!same_secret(b"abc", b"abd"));
        assert!(!same_secret(b"abc", b"ab"));
    }

    #[test]
    fn the_token_is_checked_before_anything_else() {
        let svc = Service::default().with_token(Some("t0k".into()));
        let big = vec![0u8; svc.limits().max_body_bytes + 1];
        for token in [None, Some("nope"), Some("")] {
            let e = svc
                .handle(call(&Op::Info, &big, token), no_buffer)
                .unwrap_err();
            assert_eq!(e.code, ErrorCode::Unauthorized, "{token:?}");
        }
        let e = svc
            .handle(call(&Op::Info, &big, Some("t0k")), no_buffer)
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::PayloadTooLarge);
        let a = svc
            .handle(call(&Op::Info, b"", Some("t0k")), no_buffer)
            .unwrap();
        assert_eq!((a.status, a.format), (Status::Ok, Format::Json));
    }

    #[test]
    fn a_session_lives_through_one_handler() {
        let svc = Service::default();
        let body = serde_json::to_vec(&CreateBatch::new(TaskKind::Coverage, 2)).unwrap();
        let st = Call {
            content_type: Some(codec::SAFETENSORS_MEDIA_TYPE),
            ..call(&Op::Create, &body, None)
        };
        let e = svc.handle(st, no_buffer).unwrap_err();
        assert_eq!(e.code, ErrorCode::UnsupportedMediaType);
        let a = svc
            .handle(call(&Op::Create, &body, None), no_buffer)
            .unwrap();
        assert_eq!(a.status, Status::Created);
        let info: crate::BatchInfo = serde_json::from_slice(&a.body).unwrap();
        let step = Op::session(&info.session_id, SessionOp::Step);
        let actions = codec::encode_step_request(Format::Json, &[0.0; 12], 2, 3).unwrap();
        let json = Call {
            content_type: Some(codec::JSON_MEDIA_TYPE),
            ..call(&step, &actions, None)
        };
        let a = svc.handle(json, no_buffer).unwrap();
        assert_eq!(a.format, Format::Json);
        let out = codec::decode_step_response(Format::Json, &a.body).unwrap();
        assert_eq!(out.reward.len(), 2);
        let close = Op::session(&info.session_id, SessionOp::Close);
        assert_eq!(
            svc.handle(call(&close, b"", None), no_buffer)
                .unwrap()
                .status,
            Status::Closed
        );
        let e = svc.handle(json, no_buffer).unwrap_err();
        assert_eq!(e.code, ErrorCode::SessionClosed);
    }

    #[test]
    fn internal_errors_are_scrubbed_and_others_kept() {
        let e = public(ApiError::new(ErrorCode::Internal, "secret path /x"));
        assert!(!e.message.contains("secret"));
        let e = public(ApiError::new(ErrorCode::NeedsReset, "reset env 3"));
        assert_eq!(e.message, "reset env 3");
    }

    #[test]
    fn late_requests_are_timeouts() {
        let svc = Service::new(Limits {
            request_timeout: std::time::Duration::ZERO,
            ..Limits::default()
        });
        let t0 = Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(2));
        assert_eq!(svc.late(t0).unwrap().code, ErrorCode::Timeout);
        assert!(Service::default().late(Instant::now()).is_none());
    }

    #[test]
    fn only_cheap_calls_run_inline() {
        let svc = Service::default();
        let small = svc.create(CreateBatch::new(TaskKind::Coverage, 2)).unwrap();
        let large = svc.create(CreateBatch::new(TaskKind::Coverage, 6)).unwrap();
        let s = |info: &crate::BatchInfo, op| Op::session(&info.session_id, op);
        // 2 envs x 3 robots = 6 <= 16; 6 x 3 = 18 > 16.
        assert!(svc.runs_inline(&s(&small, SessionOp::Step), 16));
        assert!(svc.runs_inline(&s(&small, SessionOp::Reset), 16));
        assert!(!svc.runs_inline(&s(&large, SessionOp::Step), 16));
        assert!(!svc.runs_inline(&s(&large, SessionOp::Reset), 16));
        assert!(svc.runs_inline(&s(&large, SessionOp::Info), 16));
        assert!(svc.runs_inline(&s(&large, SessionOp::Close), 16));
        assert!(!svc.runs_inline(&Op::Create, 16));
        assert!(svc.runs_inline(&Op::Info, 16) && svc.runs_inline(&Op::Tasks, 16));
        // An unknown session's step is an error answer: cheap.
        assert!(svc.runs_inline(&Op::session("nope", SessionOp::Step), 16));
        // While a call holds the session, its step and info are not cheap.
        svc.inspect(&small.session_id, |_| {
            assert!(!svc.runs_inline(&s(&small, SessionOp::Step), 16));
            assert!(!svc.runs_inline(&s(&small, SessionOp::Info), 16));
            assert!(svc.runs_inline(&s(&small, SessionOp::Close), 16));
        })
        .unwrap();
        assert!(!svc.runs_inline(&s(&small, SessionOp::Step), 0));
        assert!(svc.runs_inline(&s(&large, SessionOp::Step), 18));
    }
}
