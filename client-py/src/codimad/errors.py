"""Exceptions of the client: server refusals carry the server's code and message."""

from __future__ import annotations

from enum import Enum


class ErrorCode(str, Enum):
    """The stable error codes of the wire protocol (docs/protocol.md, "Errors")."""

    BAD_REQUEST = "bad_request"
    UNAUTHORIZED = "unauthorized"
    NOT_FOUND = "not_found"
    UNKNOWN_SESSION = "unknown_session"
    UNKNOWN_TASK = "unknown_task"
    METHOD_NOT_ALLOWED = "method_not_allowed"
    NEEDS_RESET = "needs_reset"
    SESSION_CLOSED = "session_closed"
    PAYLOAD_TOO_LARGE = "payload_too_large"
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"
    INVALID_CONFIG = "invalid_config"
    LIMIT_EXCEEDED = "limit_exceeded"
    SHAPE_MISMATCH = "shape_mismatch"
    WRONG_DTYPE = "wrong_dtype"
    NON_FINITE_ACTION = "non_finite_action"
    TOO_MANY_SESSIONS = "too_many_sessions"
    TIMEOUT = "timeout"
    INTERNAL = "internal"


class CodimadError(Exception):
    """Base class of every error raised by this package."""


class ServerError(CodimadError):
    """The server refused a request.

    Attributes:
        code: The server's stable machine code, e.g. ``"shape_mismatch"``.
            Match on this, not on the message.
        message: The server's human-readable message.
        status: The HTTP status, when the answer came over HTTP.
    """

    def __init__(self, code: str, message: str, status: int | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.status = status

    def is_code(self, code: ErrorCode | str) -> bool:
        """Whether this is the server error ``code``."""
        return self.code == (code.value if isinstance(code, ErrorCode) else code)


class TransportError(CodimadError):
    """The request got no usable answer (connection refused, timeout, bad body)."""
