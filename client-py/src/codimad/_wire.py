"""Reset/step bodies and error bodies, shared by every transport.

HTTP and zenoh carry byte-for-byte the same bodies (docs/protocol.md): a
safetensors or a JSON reset/step body, and a ``{"code", "message"}`` error
body. Encoding and decoding them lives here once, so a transport only moves
bytes.
"""

from __future__ import annotations

import json
from typing import Any, Literal, cast

import numpy as np
import numpy.typing as npt
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from codimad._types import Tensors
from codimad.errors import ServerError, TransportError
from codimad.protocol import JsonResetAnswer, JsonStepAnswer, JsonTensor

#: Media types of the two body formats.
SAFETENSORS = "application/octet-stream"
JSON = "application/json"

#: The ``encoding=`` names a transport accepts.
ENCODINGS = ("safetensors", "json")

# The per-episode fields of a step (the keys of EpisodeInfoDict) and their
# tensor dtypes (docs/protocol.md, "Step").
_FinalField = Literal["metric", "success", "collisions", "length", "episode_return", "terminated"]
_FINAL_FIELDS: dict[_FinalField, tuple[str, type[np.generic]]] = {
    "metric": ("final_metric", np.float32),
    "success": ("final_success", np.uint8),
    "collisions": ("final_collisions", np.uint32),
    "length": ("final_length", np.uint32),
    "episode_return": ("final_return", np.float32),
    "terminated": ("final_terminated", np.uint8),
}


def check_encoding(encoding: str) -> str:
    """``encoding`` when it is ``"safetensors"`` or ``"json"``; ValueError otherwise."""
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be 'safetensors' or 'json', got {encoding!r}")
    return encoding


def media_type(encoding: str) -> str:
    """The media type of the body format ``encoding``."""
    return SAFETENSORS if encoding == "safetensors" else JSON


def reset_tensors(
    seeds: npt.NDArray[np.uint64] | None, mask: npt.NDArray[np.bool_] | None
) -> dict[str, npt.NDArray[Any]]:
    """The tensors of a reset request (none for a plain reset of every env)."""
    t: dict[str, npt.NDArray[Any]] = {}
    if seeds is not None:
        t["seeds"] = np.ascontiguousarray(seeds, dtype=np.uint64)
    if mask is not None:
        t["mask"] = np.ascontiguousarray(mask, dtype=np.uint8)
    return t


def step_tensors(actions: npt.NDArray[np.float32]) -> dict[str, npt.NDArray[Any]]:
    """The tensors of a step request."""
    return {"actions": np.ascontiguousarray(actions, dtype=np.float32)}


def encode_request(tensors: dict[str, npt.NDArray[Any]], encoding: str) -> bytes:
    """A reset/step request body in ``encoding``."""
    if encoding == "safetensors":
        return st_save(tensors) if tensors else b""
    payload = {k: v.tolist() for k, v in tensors.items()}
    if "mask" in payload:
        payload["mask"] = [bool(x) for x in payload["mask"]]
    return json.dumps(payload).encode()


def decode_answer(data: bytes, encoding: str, what: str) -> Tensors:
    """A reset/step answer body in ``encoding`` as tensors.

    Raises:
        TransportError: The body is not what the protocol says (``what``
            names the request in the message).
    """
    if encoding == "safetensors":
        try:
            return st_load(data)
        except Exception as e:  # safetensors raises its own SafetensorError
            raise TransportError(f"{what}: answer is not safetensors: {e}") from e
    try:
        return tensors_from_json(json.loads(data))
    except (ValueError, KeyError, TypeError) as e:
        raise TransportError(f"{what}: unexpected JSON answer: {e}") from e


def error_from(body: bytes, status: int | None = None) -> ServerError | None:
    """The server's ``{"code", "message"}`` body as an exception; None when it is not one."""
    try:
        err = json.loads(body)
        return ServerError(str(err["code"]), str(err["message"]), status)
    except (ValueError, KeyError, TypeError):
        return None


def _array(t: JsonTensor) -> npt.NDArray[np.float32]:
    # JSON carries each f32 in its shortest round-trip form: float32(float64(x))
    # gives back the exact bits.
    out: npt.NDArray[np.float32] = (
        np.asarray(t["data"], dtype=np.float64).astype(np.float32).reshape(t["shape"])
    )
    return out


def tensors_from_json(body: JsonResetAnswer | JsonStepAnswer) -> Tensors:
    """Turns a JSON reset/step answer into the tensors of the safetensors answer."""
    out: Tensors = {name: _array(t) for name, t in body["obs"].items()}
    if "reward" not in body:
        return out
    body = cast(JsonStepAnswer, body)  # only a step answer has rewards
    out["reward"] = np.asarray(body["reward"], dtype=np.float64).astype(np.float32)
    out["terminated"] = np.asarray(body["terminated"], dtype=np.uint8)
    out["truncated"] = np.asarray(body["truncated"], dtype=np.uint8)
    out["collisions"] = np.asarray(body["collisions"], dtype=np.uint32)
    infos = body["final_info"]
    m = len(infos)
    out["final_mask"] = np.asarray([i is not None for i in infos], dtype=np.uint8)
    for key, (name, dtype) in _FINAL_FIELDS.items():
        col = np.zeros(m, dtype=np.float64 if dtype is np.float32 else dtype)
        for e, info in enumerate(infos):
            if info is not None:
                col[e] = info[key]
        out[name] = col.astype(dtype)
    for name, t in body.get("final_obs", {}).items():
        out[f"final_{name}"] = _array(t)
    return out
