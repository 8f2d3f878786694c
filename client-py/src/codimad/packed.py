"""The ``packed`` observation encoding, decoded with vectorised numpy.

A session created with ``obs_encoding="packed"`` sends each grid view ``V``
(``[M, N, C, 32, 32]``) as two ``uint8`` tensors: ``V.codes`` (``[M, N, C]``,
one code per 32 x 32 plane) and ``V.packed`` (the planes' bytes back to back).
The codes (docs/protocol.md, "Observation encodings"):

- 0: every cell ``+0.0`` (no bytes);
- 1: cells in {0, 1}, one bit each (128 bytes, little bit order);
- 2: cells in {0, 0.5, 1}, two bits each (256 bytes, values 0 / 1 / 2);
- 3: the linear field ``a*u + b*w`` of two float32s (8 bytes);
- 4: raw little-endian float32 (4096 bytes).

:func:`unpack_views` turns such a pair back into the float32 array, with
the same bits as the ``f32`` encoding. No Python loop runs over cells or
planes: one gather per code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from codimad._types import Tensors

GRID = 32
CELLS = GRID * GRID
CODES_SUFFIX = ".codes"
PACKED_SUFFIX = ".packed"
#: Bytes of one plane per code.
PLANE_BYTES = np.array([0, CELLS // 8, CELLS // 4, 8, CELLS * 4], dtype=np.int64)

_half = np.float32(GRID / 2)
_idx = np.arange(GRID, dtype=np.float32)
#: Normalised cell-centre offsets (exact in float32): u per column, w per row.
U = ((_idx + np.float32(0.5) - _half) / _half).astype(np.float32)
W = ((_half - _idx - np.float32(0.5)) / _half).astype(np.float32)
_TERNARY = np.array([0.0, 0.5, 1.0, 0.0], dtype=np.float32)


def _gather(data: npt.NDArray[np.uint8], starts: npt.NDArray[np.int64], n: int) -> Any:
    """``[len(starts), n]`` bytes, row i from ``data[starts[i]:]``."""
    return data[starts[:, None] + np.arange(n, dtype=np.int64)[None, :]]


def unpack(codes: npt.ArrayLike, packed: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """Decodes one packed view to float32 ``[M, N, C, 32, 32]``.

    Raises:
        ValueError: Unknown codes, or bytes that do not match the codes.
    """
    c = np.asarray(codes, dtype=np.uint8)
    if c.ndim != 3:
        raise ValueError(f"packed view: codes must be [M, N, C], got shape {c.shape}")
    data = np.asarray(packed, dtype=np.uint8).reshape(-1)
    flat = c.reshape(-1).astype(np.int64)
    bad = np.flatnonzero(flat > 4)
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"packed view: plane {i} has unknown code {int(flat[i])} (0..=4)")
    sizes = PLANE_BYTES[flat]
    need = int(sizes.sum())
    if need != data.size:
        raise ValueError(f"packed view: the codes need {need} bytes, {data.size} were sent")
    starts = np.concatenate(([0], np.cumsum(sizes)[:-1])).astype(np.int64)
    out = np.zeros((flat.size, CELLS), dtype=np.float32)
    sel = flat == 1
    if sel.any():
        b = _gather(data, starts[sel], CELLS // 8)
        out[sel] = np.unpackbits(b, axis=1, bitorder="little").astype(np.float32)
    sel = flat == 2
    if sel.any():
        b = _gather(data, starts[sel], CELLS // 4)
        twobit = (b[:, :, None] >> np.array([0, 2, 4, 6], dtype=np.uint8)) & 3
        if (twobit == 3).any():
            raise ValueError("packed view: a ternary cell holds 3 (0, 1 or 2 allowed)")
        out[sel] = _TERNARY[twobit.reshape(-1, CELLS)]
    sel = flat == 3
    if sel.any():
        ab = _gather(data, starts[sel], 8).copy().view("<f4").reshape(-1, 2)
        a = ab[:, 0, None, None]
        bw = ab[:, 1, None, None] * W[None, :, None]
        out[sel] = (a * U[None, None, :] + bw).reshape(-1, CELLS)
    sel = flat == 4
    if sel.any():
        out[sel] = _gather(data, starts[sel], CELLS * 4).copy().view("<f4")
    return out.reshape(*c.shape, GRID, GRID)


#: The views that can come packed, with and without the ``final_`` prefix.
GRID_VIEWS = ("oracle_local", "oracle_global", "student")
_PACKABLE = {p + v for v in GRID_VIEWS for p in ("", "final_")}


def unpack_views(t: Tensors) -> Tensors:
    """``t`` with every packed view (``V.codes`` + ``V.packed``) decoded to ``V``.

    Only the grid views (and their ``final_`` forms) are packed; other names
    pass through unchanged.

    Raises:
        ValueError: Half of a pair is missing, or the packed data is bad.
    """
    out: Tensors = {}
    for name, arr in t.items():
        for suffix, other in ((CODES_SUFFIX, PACKED_SUFFIX), (PACKED_SUFFIX, CODES_SUFFIX)):
            view = name[: -len(suffix)]
            if name.endswith(suffix) and view in _PACKABLE:
                if view + other not in t:
                    raise ValueError(f"packed view {view!r}: {view}{other} is missing")
                if suffix == CODES_SUFFIX:
                    out[view] = unpack(arr, t[view + PACKED_SUFFIX])
                break
        else:
            out[name] = arr
    return out
