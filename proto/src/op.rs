//! The operations of the protocol, named once for every transport, and the
//! zenoh key layout that spells them.
//!
//! HTTP spells an [`Op`] as a method and a path (`POST /v1/sessions/{id}/step`),
//! zenoh as a key (`codimad/<server-id>/sessions/<id>/step`); the server's one
//! handler takes the [`Op`] either way.
//!
//! # Layout
//! - [`Op`] and [`SessionOp`]: what a request asks for.
//! - [`Op::key`] / [`Op::from_key`]: the zenoh key of an operation and back.
//! - [`QueryOptions`]: what a zenoh query's attachment carries.
//! - [`check_server_id`]: the rule for the key chunk that names a server.

use crate::error::{ApiError, ApiResult, ErrorCode};

/// First chunk of every zenoh key.
pub const KEY_ROOT: &str = "codimad";

/// The key every server answers for discovery: `codimad/*/info`.
pub const DISCOVERY_KEY: &str = "codimad/*/info";

/// What a request does to one session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SessionOp {
    /// The session's [`crate::BatchInfo`].
    Info,
    /// Reset envs (body: a reset request).
    Reset,
    /// Step every env (body: the actions).
    Step,
    /// Close the session.
    Close,
}

impl SessionOp {
    /// Every session operation.
    pub const ALL: [SessionOp; 4] = [
        SessionOp::Info,
        SessionOp::Reset,
        SessionOp::Step,
        SessionOp::Close,
    ];

    /// The last key chunk (zenoh), e.g. `"step"`.
    pub fn as_str(self) -> &'static str {
        match self {
            SessionOp::Info => "info",
            SessionOp::Reset => "reset",
            SessionOp::Step => "step",
            SessionOp::Close => "close",
        }
    }

    /// The operation named by a key chunk.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|op| op.as_str() == s)
    }
}

/// One request of the protocol, whatever carries it.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Op {
    /// The server's [`crate::ServerInfo`].
    Info,
    /// The served tasks.
    Tasks,
    /// A new session (body: a [`crate::CreateBatch`]).
    Create,
    /// A new robot-I/O session, driven by the server over zenoh (body: a
    /// [`crate::robot_io::RobotIoRequest`]).
    RobotIo,
    /// An operation on session `id`.
    Session {
        /// The session id.
        id: String,
        /// What to do to it.
        op: SessionOp,
    },
}

impl Op {
    /// An operation on session `id`.
    pub fn session(id: impl Into<String>, op: SessionOp) -> Self {
        Op::Session { id: id.into(), op }
    }

    /// The route pattern, the same on every transport: `info`, `tasks`,
    /// `create`, `sessions/{id}/step`, ... (metrics are labelled with it).
    pub fn label(&self) -> &'static str {
        match self {
            Op::Info => "info",
            Op::Tasks => "tasks",
            Op::Create => "create",
            Op::RobotIo => "robot_io",
            Op::Session { op, .. } => match op {
                SessionOp::Info => "sessions/{id}/info",
                SessionOp::Reset => "sessions/{id}/reset",
                SessionOp::Step => "sessions/{id}/step",
                SessionOp::Close => "sessions/{id}/close",
            },
        }
    }

    /// The zenoh key of this operation on server `server_id`.
    pub fn key(&self, server_id: &str) -> String {
        match self {
            Op::Session { id, op } => {
                format!("{KEY_ROOT}/{server_id}/sessions/{id}/{}", op.as_str())
            }
            other => format!("{KEY_ROOT}/{server_id}/{}", other.label()),
        }
    }

    /// The operation a zenoh `key` asks of server `server_id`; `not_found`
    /// for a key of another server or of no operation. The one wildcard
    /// key answered is discovery's, `codimad/*/info`.
    pub fn from_key(server_id: &str, key: &str) -> ApiResult<Op> {
        let not_found = |why: &str| {
            ApiError::new(
                ErrorCode::NotFound,
                format!("no such key `{key}`{why} (see docs/protocol.md, zenoh key space)"),
            )
        };
        let rest = key
            .strip_prefix(KEY_ROOT)
            .and_then(|r| r.strip_prefix('/'))
            .ok_or_else(|| not_found(""))?;
        let (id, rest) = rest.split_once('/').ok_or_else(|| not_found(""))?;
        if id == "*" || id == "**" {
            return match rest {
                "info" => Ok(Op::Info),
                _ => Err(not_found("")),
            };
        }
        if id != server_id {
            return Err(not_found(""));
        }
        let parts: Vec<&str> = rest.split('/').collect();
        match parts.as_slice() {
            ["info"] => Ok(Op::Info),
            ["tasks"] => Ok(Op::Tasks),
            ["create"] => Ok(Op::Create),
            ["robot_io"] => Ok(Op::RobotIo),
            ["sessions", sid, op] if !sid.contains('*') => SessionOp::parse(op)
                .map(|op| Op::session(*sid, op))
                .ok_or_else(|| not_found(": a session answers info, reset, step, close")),
            _ => Err(not_found("")),
        }
    }
}

/// The per-query options a zenoh query carries in its attachment, as a
/// JSON object; both are optional.
#[derive(Debug, Default, Clone, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
pub struct QueryOptions {
    /// The bearer token.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// The reply's media type; the request's when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accept: Option<String>,
}

impl QueryOptions {
    /// The options of an attachment (none: the defaults).
    pub fn parse(attachment: Option<&[u8]>) -> ApiResult<Self> {
        match attachment {
            None => Ok(Self::default()),
            Some(a) => serde_json::from_slice(a).map_err(|e| {
                ApiError::bad_request(format!(
                    "the query attachment must be a JSON object {{\"token\", \"accept\"}}: {e}"
                ))
            }),
        }
    }

    /// The attachment bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        // A struct of two optional strings always serialises.
        serde_json::to_vec(self).unwrap_or_else(|_| b"{}".to_vec())
    }
}

/// Why a server id was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("server id `{0}` must be 1 to 64 characters of A-Z, a-z, 0-9, `_`, `-`")]
pub struct BadServerId(pub String);

/// Checks a server id: it becomes a key chunk, so 1–64 of `[A-Za-z0-9_-]`.
pub fn check_server_id(id: &str) -> Result<(), BadServerId> {
    let ok = !id.is_empty()
        && id.len() <= 64
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if ok {
        Ok(())
    } else {
        Err(BadServerId(id.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_parse_into_ops() {
        let k = |s: &str| Op::from_key("s1", s);
        assert_eq!(k("codimad/s1/info").unwrap(), Op::Info);
        assert_eq!(k("codimad/*/info").unwrap(), Op::Info);
        assert_eq!(k("codimad/s1/tasks").unwrap(), Op::Tasks);
        assert_eq!(k("codimad/s1/create").unwrap(), Op::Create);
        assert_eq!(k("codimad/s1/robot_io").unwrap(), Op::RobotIo);
        assert_eq!(
            k("codimad/s1/sessions/abc/step").unwrap(),
            Op::session("abc", SessionOp::Step)
        );
        for bad in [
            "codimad/s2/info",
            "codimad/*/tasks",
            "codimad/s1/sessions/*/step",
            "codimad/s1/sessions/abc",
            "codimad/s1/sessions/abc/nope",
            "other/s1/info",
            "codimad/s1",
        ] {
            assert_eq!(k(bad).unwrap_err().code, ErrorCode::NotFound, "{bad}");
        }
    }

    #[test]
    fn every_op_key_parses_back() {
        let mut ops = vec![Op::Info, Op::Tasks, Op::Create, Op::RobotIo];
        ops.extend(SessionOp::ALL.map(|op| Op::session("0123abcd", op)));
        for op in ops {
            assert_eq!(Op::from_key("lab-1", &op.key("lab-1")).unwrap(), op);
        }
    }

    #[test]
    fn server_ids() {
        assert!(check_server_id("lab-a_01").is_ok());
        for bad in ["", "a/b", "a*", "x".repeat(65).as_str()] {
            assert!(check_server_id(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn attachments() {
        assert_eq!(QueryOptions::parse(None).unwrap(), QueryOptions::default());
        let o = QueryOptions {
            token: Some("t".into()),
            accept: None,
        };
        assert_eq!(QueryOptions::parse(Some(&o.to_bytes())).unwrap(), o);
        let e = QueryOptions::parse(Some(b"not json")).unwrap_err();
        assert_eq!(e.code, ErrorCode::BadRequest);
    }
}
