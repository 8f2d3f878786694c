//! The one error type of the protocol: a stable machine code, an HTTP status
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

impl ErrorCode {
    /// The code of a wire string; `None` for one this build does not know.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.as_str() == s)
    }
}

/// An error code as a client reads it: one this build knows, or the string
/// of a code a newer server sends.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum ApiCode {
    /// A code of [`ErrorCode`].
    Known(ErrorCode),
    /// A code this build does not know (or none: `"unknown"`).
    Unknown(String),
}

impl ApiCode {
    /// The code of a wire string.
    pub fn parse(s: &str) -> Self {
        ErrorCode::parse(s).map_or_else(|| ApiCode::Unknown(s.to_string()), ApiCode::Known)
    }

    /// The wire string.
    pub fn as_str(&self) -> &str {
        match self {
            ApiCode::Known(c) => c.as_str(),
            ApiCode::Unknown(s) => s,
        }
    }

    /// The known code, if it is one.
    pub fn known(&self) -> Option<ErrorCode> {
        match self {
            ApiCode::Known(c) => Some(*c),
            ApiCode::Unknown(_) => None,
        }
    }
}

impl std::fmt::Display for ApiCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl From<ErrorCode> for ApiCode {
    fn from(c: ErrorCode) -> Self {
        ApiCode::Known(c)
    }
}

/// Reads an error answer's body `{"code", "message"}`, the same on every
/// transport: a body that is not such an object gives code `unknown` and
/// the body's text as the message.
pub fn parse_error_body(bytes: &[u8]) -> (ApiCode, String) {
    #[derive(Deserialize)]
    struct Body {
        code: Option<String>,
        message: Option<String>,
    }
    match serde_json::from_slice::<Body>(bytes) {
        Ok(b) => (
            ApiCode::parse(b.code.as_deref().unwrap_or("unknown")),
            b.message.unwrap_or_default(),
        ),
        Err(_) => (
            ApiCode::Unknown("unknown".into()),
            String::from_utf8_lossy(bytes).into_owned(),
        ),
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

/// Result alias of the protocol (and the server).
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

    #[test]
    fn error_bodies_parse_known_and_unknown_codes() {
        let e = ApiError::new(ErrorCode::NeedsReset, "reset first");
        assert_eq!(
            parse_error_body(&e.to_json()),
            (ApiCode::Known(ErrorCode::NeedsReset), "reset first".into())
        );
        let (c, m) = parse_error_body(br#"{"code": "from_the_future", "message": "m"}"#);
        assert_eq!(
            (c.as_str(), c.known(), m.as_str()),
            ("from_the_future", None, "m")
        );
        let (c, m) = parse_error_body(b"<html>proxy error</html>");
        assert_eq!(
            (c.as_str(), m.as_str()),
            ("unknown", "<html>proxy error</html>")
        );
        for c in ErrorCode::ALL {
            assert_eq!(ErrorCode::parse(c.as_str()), Some(c));
        }
    }
}
