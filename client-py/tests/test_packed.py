"""The ``packed`` observation encoding: decoded views have the bits of ``f32``
(every task and view, ``final_*`` and autoreset, over HTTP and zenoh), the
raw form is there for those who want it, bad packed data is refused, and
the Gymnasium env turns it on with one keyword."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from codimad import RemoteBatch
from codimad.packed import CELLS, U, W, unpack, unpack_views

VIEWS = ["oracle_local", "oracle_global", "student", "state"]


def _same_bits(a: npt.NDArray[Any], b: npt.NDArray[Any]) -> bool:
    return (
        a.dtype == b.dtype
        and a.shape == b.shape
        and bool(np.array_equal(a.view(np.uint8), b.view(np.uint8)))
    )


def _views(t: dict[str, npt.NDArray[Any]]) -> dict[str, npt.NDArray[Any]]:
    return {k: v for k, v in t.items() if k in VIEWS or (k.startswith("final_") and k[6:] in VIEWS)}


@pytest.mark.parametrize("task", ["coverage", "pursuit", "box"])
@pytest.mark.parametrize("autoreset", ["same_step", "next_step"])
def test_packed_views_have_the_bits_of_f32(url: str, task: str, autoreset: str) -> None:
    kw: dict[str, Any] = {
        "url": url,
        "seed": 5,
        "views": VIEWS,
        "autoreset": autoreset,
        "config": {"common": {"horizon": 6}},
    }
    with RemoteBatch(task, 3, **kw) as f, RemoteBatch(task, 3, obs_encoding="packed", **kw) as p:
        assert p.obs_encoding == "packed" and f.obs_encoding == "f32"
        a, b = f.reset(seeds=[1, 2, 3]), p.reset(seeds=[1, 2, 3])
        assert a.keys() == b.keys() and all(_same_bits(a[k], b[k]) for k in a)
        rng = np.random.default_rng(0)
        finals = 0
        for _ in range(15):
            act = rng.uniform(-60, 60, (3, 3, 2)).astype(np.float32)
            x, y = _views(f.step(act).tensors), _views(p.step(act).tensors)
            assert x.keys() == y.keys()
            for k in x:
                assert _same_bits(x[k], y[k]), k
            finals += any(k.startswith("final_") for k in x)
        assert finals > 0 if autoreset == "same_step" else finals == 0


def test_the_raw_packed_form_is_there_on_request(server_url: str) -> None:
    with RemoteBatch("pursuit", 2, url=server_url, obs_encoding="packed", unpack=False) as raw:
        t = raw.reset(seeds=[4, 5])
        assert t["student.codes"].dtype == np.uint8 and t["student.codes"].shape == (2, 3, 4)
        assert "student" not in t
        with RemoteBatch("pursuit", 2, url=server_url) as f:
            ref = f.reset(seeds=[4, 5])["student"]
        assert _same_bits(unpack(t["student.codes"], t["student.packed"]), ref)
        # f32 bytes against packed bytes: at least 10x.
        assert ref.nbytes >= 10 * (t["student.codes"].nbytes + t["student.packed"].nbytes)


def test_every_plane_form_decodes() -> None:
    rng = np.random.default_rng(1)
    bits = rng.integers(0, 2, CELLS).astype(np.float32)
    tern = rng.integers(0, 3, CELLS).astype(np.float32) / np.float32(2)
    a, b = np.float32(0.3712), np.float32(-0.9001)
    lin = (a * U[None, :] + b * W[:, None]).reshape(-1)
    raw = rng.standard_normal(CELLS).astype(np.float32)
    payload = (
        np.packbits(bits.astype(np.uint8), bitorder="little").tobytes()
        + bytes(
            int(sum(int(tern[4 * i + k] * 2) << (2 * k) for k in range(4)))
            for i in range(CELLS // 4)
        )
        + np.array([a, b], dtype="<f4").tobytes()
        + raw.astype("<f4").tobytes()
    )
    out = unpack(np.array([[[0, 1, 2, 3, 4]]], np.uint8), np.frombuffer(payload, np.uint8))
    assert out.shape == (1, 1, 5, 32, 32)
    want = np.stack([np.zeros(CELLS, np.float32), bits, tern, lin, raw]).reshape(1, 1, 5, 32, 32)
    assert _same_bits(out, want)


def test_bad_packed_data_is_refused() -> None:
    with pytest.raises(ValueError, match="plane 0 has unknown code 7"):
        unpack(np.array([[[7]]], np.uint8), np.zeros(0, np.uint8))
    with pytest.raises(ValueError, match="need 128 bytes, 3 were sent"):
        unpack(np.array([[[1]]], np.uint8), np.zeros(3, np.uint8))
    with pytest.raises(ValueError, match=r"student\.packed is missing"):
        unpack_views({"student.codes": np.zeros((1, 1, 4), np.uint8)})
    with pytest.raises(ValueError, match=r"final_student\.codes is missing"):
        unpack_views({"final_student.packed": np.zeros(0, np.uint8)})
    with pytest.raises(ValueError, match="ternary cell holds 3"):
        unpack(np.array([[[2]]], np.uint8), np.full(256, 0xFF, np.uint8))
    with pytest.raises(ValueError, match="must be"):
        unpack(np.array([1], np.uint8), np.zeros(128, np.uint8))
    # Names that only look packed pass through.
    other = {"notes.codes": np.zeros(2, np.uint8), "reward": np.zeros(2, np.float32)}
    assert unpack_views(other).keys() == other.keys()


def test_gymnasium_turns_it_on_with_one_keyword(server_url: str) -> None:
    from codimad.gym_env import CodimadVectorEnv

    envs = [
        CodimadVectorEnv("coverage", 2, url=server_url, seed=3, obs_encoding=e)
        for e in ("f32", "packed")
    ]
    try:
        (o1, _), (o2, _) = (e.reset(seed=3) for e in envs)
        assert _same_bits(o1, o2)
        act = np.zeros(envs[0].action_space.shape, np.float32)
        s1, s2 = envs[0].step(act)[0], envs[1].step(act)[0]
        assert s1.dtype == np.float32
        assert _same_bits(s1, s2)
    finally:
        for e in envs:
            e.close()
