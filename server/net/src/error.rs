//! The one error type of the server: a stable machine code, an HTTP status
//! and a human message. Every transport sends it as `{"code", "message"}`.

use codimad_sim::SimError;
use serde::{Deserialize, Serialize};

/// The stable machine codes of [`ApiError`], as sent on the wire.
///
/// Clients match on these strings; never rename one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum ErrorCode {
    /// The body or a parameter could not be parsed (malformed JSON or safetensors,
    /// missing field, unknown view name, ...).
    BadRequest,
    /// The Content-Type is neither JSON nor safetensors.
    UnsupportedMediaType,
    /// The bearer token is missing or wrong.
    Unauthorized,
    /// No route matches the path.
    NotFound,
    /// The route exists but not with this method.
    MethodNotAllowed,
    /// The session id is not known to this server.
    UnknownSession,
    /// The session was closed (by the client or by idle eviction).
    SessionClosed,
    /// The task name is not one of the served tasks.
    UnknownTask,
    /// The task config overrides or batch parameters are invalid.
    InvalidConfig,
    /// A batch asks for more than a server limit allows (envs per batch).
    LimitExceeded,
    /// The server already holds its maximum number of sessions.
    TooManySessions,
    /// An array has the wrong shape (element count).
    ShapeMismatch,
    /// A tensor has the wrong dtype.
    WrongDtype,
    /// An action is NaN or infinite.
    NonFiniteAction,
    /// Autoreset is disabled and a finished env was stepped.
    NeedsReset,
    /// The request body is larger than the server accepts.
    PayloadTooLarge,
    /// The request took longer than the server's request timeout.
    Timeout,
    /// A bug or an unexpected failure on the server; details are in its log.
    Internal,
}

impl ErrorCode {
    /// Every code, for documentation tests.
    pub const ALL: [ErrorCode; 18] = [
        ErrorCode::BadRequest,
        ErrorCode::UnsupportedMediaType,
        ErrorCode::Unauthorized,
        ErrorCode::NotFound,
        ErrorCode::MethodNotAllowed,
        ErrorCode::UnknownSession,
        ErrorCode::SessionClosed,
        ErrorCode::UnknownTask,
        ErrorCode::InvalidConfig,
        ErrorCode::LimitExceeded,
        ErrorCode::TooManySessions,
        ErrorCode::ShapeMismatch,
        ErrorCode::WrongDtype,
        ErrorCode::NonFiniteAction,
        ErrorCode::NeedsReset,
        ErrorCode::PayloadTooLarge,
        ErrorCode::Timeout,
        ErrorCode::Internal,
    ];

    /// The wire string, e.g. `"shape_mismatch"`.
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::UnsupportedMediaType => "unsupported_media_type",
            ErrorCode::Unauthorized => "unauthorized",
            ErrorCode::NotFound => "not_found",
            ErrorCode::MethodNotAllowed => "method_not_allowed",
            ErrorCode::UnknownSession => "unknown_session",
            ErrorCode::SessionClosed => "session_closed",
            ErrorCode::UnknownTask => "unknown_task",
            ErrorCode::InvalidConfig => "invalid_config",
            ErrorCode::LimitExceeded => "limit_exceeded",
            ErrorCode::TooManySessions => "too_many_sessions",
            ErrorCode::ShapeMismatch => "shape_mismatch",
            ErrorCode::WrongDtype => "wrong_dtype",
            ErrorCode::NonFiniteAction => "non_finite_action",
            ErrorCode::NeedsReset => "needs_reset",
            ErrorCode::PayloadTooLarge => "payload_too_large",
            ErrorCode::Timeout => "timeout",
            ErrorCode::Internal => "internal",
        }
    }

    /// The HTTP status that goes with the code.
    pub fn http_status(self) -> u16 {
        match self {
            ErrorCode::BadRequest => 400,
            ErrorCode::UnsupportedMediaType => 415,
            ErrorCode::Unauthorized => 401,
            ErrorCode::NotFound | ErrorCode::UnknownSession | ErrorCode::UnknownTask => 404,
            ErrorCode::MethodNotAllowed => 405,
            ErrorCode::SessionClosed => 410,
            ErrorCode::InvalidConfig
            | ErrorCode::LimitExceeded
            | ErrorCode::ShapeMismatch
            | ErrorCode::WrongDtype
            | ErrorCode::NonFiniteAction => 422,
            ErrorCode::NeedsReset => 409,
            ErrorCode::TooManySessions => 429,
            ErrorCode::PayloadTooLarge => 413,
            ErrorCode::Timeout => 503,
            ErrorCode::Internal => 500,
        }
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A failed request: what the client is told.
///
/// The message is for people and may change; the code is the contract.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{code}: {message}")]
pub struct ApiError {
    /// The stable machine code.
    pub code: ErrorCode,
    /// What went wrong, for a person.
    pub message: String,
}

impl ApiError {
    /// An error with a code and a message.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    /// `bad_request` with a message.
    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::BadRequest, message)
    }

    /// The JSON body `{"code", "message"}`.
    pub fn to_json(&self) -> Vec<u8> {
        // Serialising a struct of two strings cannot fail.
        serde_json::to_vec(self).unwrap_or_else(|_| br#"{"code":"internal","message":""}"#.to_vec())
    }
}

/// Result alias of the server crate.
pub type ApiResult<T> = Result<T, ApiError>;

impl From<SimError> for ApiError {
    fn from(e: SimError) -> Self {
        let code = match &e {
            SimError::InvalidConfig { .. } | SimError::ConfigParse(_) => ErrorCode::InvalidConfig,
            SimError::UnknownTask(_) => ErrorCode::UnknownTask,
            SimError::Shape { .. } => ErrorCode::ShapeMismatch,
            SimError::NonFiniteAction { .. } => ErrorCode::NonFiniteAction,
            SimError::NeedsReset(_) => ErrorCode::NeedsReset,
            // SimError is non_exhaustive: a new variant is a client mistake
            // until someone maps it.
            _ => ErrorCode::BadRequest,
        };
        ApiError::new(code, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_serialise_as_their_wire_strings() {
        for c in ErrorCode::ALL {
            let s = serde_json::to_string(&c).unwrap();
            assert_eq!(s, format!("\"{}\"", c.as_str()));
            let back: ErrorCode = serde_json::from_str(&s).unwrap();
            assert_eq!(back, c);
            assert!((400..600).contains(&c.http_status()));
        }
    }

    #[test]
    fn json_body_has_code_and_message() {
        let e = ApiError::new(ErrorCode::ShapeMismatch, "expected 6");
        let v: serde_json::Value = serde_json::from_slice(&e.to_json()).unwrap();
        assert_eq!(v["code"], "shape_mismatch");
        assert_eq!(v["message"], "expected 6");
    }
}
