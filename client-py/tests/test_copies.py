"""Pickled and copied envs: each copy opens its own server session.

Used to fail: pickling any env (as SuperSuit's vector constructors and
Gymnasium's AsyncVectorEnv do) raised ``TypeError: cannot pickle
'_thread.lock' object``, from the HTTP transport's connection pool.
"""

from __future__ import annotations

import copy
import functools
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import supersuit as ss
from conftest import ServerProcess

import codimad
from codimad import RemoteBatch, ServerError
from codimad.gym_env import CodimadTeamEnv, CodimadVectorEnv

COPIES: dict[str, Callable[[Any], Any]] = {
    "pickle": lambda x: pickle.loads(pickle.dumps(x)),
    "cloudpickle": lambda x: cloudpickle.loads(cloudpickle.dumps(x)),
    "deepcopy": copy.deepcopy,
}


def _assert_session_closed(url: str, session_id: str) -> None:
    with codimad.connect(url) as t, pytest.raises(ServerError) as e:
        t.session_info(session_id)
    assert e.value.code in ("unknown_session", "session_closed")


def _step_both(a: Any, b: Any, actions: dict[str, np.ndarray]) -> None:
    """Steps two parallel envs with the same actions and asserts equal results."""
    out_a, out_b = a.step(actions), b.step(actions)
    for x, y in zip(out_a, out_b, strict=True):
        assert x.keys() == y.keys()
        for k in x:
            if isinstance(x[k], np.ndarray):
                np.testing.assert_array_equal(x[k], y[k])
            else:
                assert x[k] == y[k]
    np.testing.assert_array_equal(a.state(), b.state())


@pytest.mark.parametrize("how", sorted(COPIES))
def test_parallel_env_copy_is_a_fresh_env_on_its_own_session(url: str, how: str) -> None:
    kw: dict[str, Any] = {
        "url": url,
        "seed": 9,
        "horizon": 15,
        "capture_radius": 8.0,
        "unit_actions": True,
    }
    env, ref = codimad.parallel_env("pursuit", **kw), codimad.parallel_env("pursuit", **kw)
    rng = np.random.default_rng(0)

    def actions() -> dict[str, np.ndarray]:
        return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.possible_agents}

    try:
        env.reset()
        ref.reset()
        for _ in range(3):
            _step_both(env, ref, actions())
        env.max_cycles = ref.max_cycles = 12
        twin = COPIES[how](env)
        fresh = codimad.parallel_env("pursuit", **kw)
        try:
            assert twin.session_id not in (env.session_id, ref.session_id, fresh.session_id)
            assert twin.spec["config"] == env.spec["config"]  # task, horizon, capture_radius
            assert twin.spec["config"]["task"]["capture_radius"] == 8.0
            assert twin.unit_actions and twin.max_cycles == 12 and twin.agents == []
            assert twin.action_space("robot_0") == env.action_space("robot_0")
            # The copy replays a fresh env with the same seed...
            obs_t, _ = twin.reset()
            obs_f, _ = fresh.reset()
            for a in obs_t:
                np.testing.assert_array_equal(obs_t[a], obs_f[a])
            for _ in range(5):
                _step_both(twin, fresh, actions())
                # ...while the original goes on with its own episode.
                _step_both(env, ref, actions())
        finally:
            twin.close()
            fresh.close()
        _assert_session_closed(url, twin.session_id)
        while env.agents:  # closing the copy left the original alone
            _step_both(env, ref, actions())
    finally:
        env.close()
        ref.close()


def test_copy_of_an_unseeded_env_draws_its_own_seed(server_url: str) -> None:
    env = codimad.parallel_env("coverage", url=server_url)
    twin = copy.deepcopy(env)
    try:
        a, _ = env.reset()
        b, _ = twin.reset()
        assert not np.array_equal(a["robot_0"], b["robot_0"])
    finally:
        env.close()
        twin.close()


def test_copy_reopens_a_shared_transport_with_its_options(url: str) -> None:
    with codimad.connect(url, encoding="json", timeout=33.0) as t:
        env = codimad.parallel_env("box", transport=t, seed=2)
        twin = pickle.loads(pickle.dumps(env))
        assert twin._transport is not t and twin._owns_transport and not env._owns_transport
        assert twin._transport.encoding == "json" and twin._transport.timeout == 33.0
        assert type(twin._transport) is type(t)
        twin.reset()
        twin.close()
        env.reset()  # the shared transport is still open
        env.step({})
        env.close()
        assert t.server_info()["protocol"] == 1


def test_copy_carries_the_token(binary: Path) -> None:
    with ServerProcess(binary, "--token", "s3cret") as server:
        env = codimad.parallel_env("coverage", url=server.url, token="s3cret", seed=0)
        twin = pickle.loads(pickle.dumps(env))
        twin.reset()  # refused with `unauthorized` without the token
        assert twin.session_id != env.session_id
        twin.close()
        env.close()


def test_gymnasium_env_copies(url: str) -> None:
    env = gym.make("codimad/BoxPushing-v0", url=url, horizon=10, unit_actions=True)
    fresh = CodimadTeamEnv("box", url=url, horizon=10, unit_actions=True)
    twin = copy.deepcopy(env)  # the wrappers of gym.make and the env inside them
    try:
        inner = twin.unwrapped
        assert isinstance(inner, CodimadTeamEnv) and inner.spec is not None
        assert inner.spec.id == "codimad/BoxPushing-v0"
        assert inner.session_id not in (env.unwrapped.session_id, fresh.session_id)
        assert twin.action_space == fresh.action_space == gym.spaces.Box(-1, 1, (3, 2))
        o1, _ = twin.reset(seed=5)
        o2, _ = fresh.reset(seed=5)
        np.testing.assert_array_equal(o1, o2)
        for k in range(10):
            a = np.full((3, 2), 0.1 * k - 0.5, dtype=np.float32)
            for x, y in zip(twin.step(a)[:4], fresh.step(a)[:4], strict=True):
                np.testing.assert_array_equal(x, y)
    finally:
        for e in (env, fresh, twin):
            e.close()


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_vector_env_copies(url: str, how: str) -> None:
    kw: dict[str, Any] = {"url": url, "seed": 4, "horizon": 5, "autoreset_mode": "same_step"}
    v = CodimadVectorEnv("coverage", 2, **kw)
    fresh = CodimadVectorEnv("coverage", 2, **kw)
    twin = COPIES[how](v)
    try:
        assert twin.session_id not in (v.session_id, fresh.session_id)
        assert twin.num_envs == 2 and twin.metadata == v.metadata
        assert twin.batch.spec["config"] == v.batch.spec["config"]
        o1, _ = twin.reset()  # the creation seed went along
        o2, _ = fresh.reset()
        np.testing.assert_array_equal(o1, o2)
        rng = np.random.default_rng(0)
        for _ in range(7):
            a = rng.uniform(-50, 50, (2, 3, 2)).astype(np.float32)
            for x, y in zip(twin.step(a)[:4], fresh.step(a)[:4], strict=True):
                np.testing.assert_array_equal(x, y)
    finally:
        for e in (v, fresh, twin):
            e.close()
    _assert_session_closed(url, twin.session_id)


def test_remote_batch_and_transport_copies(url: str) -> None:
    with RemoteBatch("box", 2, url=url, seed=3, views=("state",)) as b:
        twin = pickle.loads(pickle.dumps(b))
        with twin, RemoteBatch("box", 2, url=url, seed=3, views=("state",)) as fresh:
            assert twin.session_id != b.session_id
            np.testing.assert_array_equal(twin.reset()["state"], fresh.reset()["state"])
    with codimad.connect(url) as t, copy.deepcopy(t) as t2:
        assert t2 is not t and t2.connect_args() == t.connect_args()
        assert t2.server_info()["server_id"] == t.server_info()["server_id"]


def test_supersuit_concat_vec_envs(url: str) -> None:
    # SuperSuit's documented route (docs: base_class="stable_baselines3"; the
    # gymnasium base class copies the envs the same way without needing SB3).
    base = codimad.parallel_env("coverage", url=url, seed=0, horizon=6, unit_actions=True)
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(base), 4, num_cpus=0, base_class="gymnasium"
    )
    refs = [
        codimad.parallel_env("coverage", url=url, seed=0, horizon=6, unit_actions=True)
        for _ in range(4)
    ]
    try:
        ids = [e.par_env.session_id for e in venv.vec_envs]
        assert len(set(ids)) == 4 and base.session_id not in ids
        assert venv.num_envs == 4 * 3
        obs, _ = venv.reset(seed=5)  # copy i gets seed 5 + i
        assert obs.shape == (12, 4, 32, 32)
        for i, ref in enumerate(refs):
            o, _ = ref.reset(seed=5 + i)
            np.testing.assert_array_equal(obs[3 * i : 3 * i + 3], np.stack(list(o.values())))
        rng = np.random.default_rng(0)
        ended = 0
        for _ in range(13):  # two episodes of 6 steps, autoreset by SuperSuit
            a = rng.uniform(-1, 1, (12, 2)).astype(np.float32)
            obs, rew, _, trunc, _ = venv.step(a)
            assert venv.observation_space.contains(obs[0])
            for i, ref in enumerate(refs):
                acts = {f"robot_{j}": a[3 * i + j] for j in range(3)}
                _, r, _, _, _ = ref.step(acts)
                np.testing.assert_array_equal(rew[3 * i : 3 * i + 3], list(r.values()))
                if not ref.agents:
                    ref.reset()
            ended += int(trunc.sum())
        assert ended == 2 * 12
    finally:
        venv.close()
        base.close()
        for ref in refs:
            ref.close()
    for sid in ids:
        _assert_session_closed(url, sid)


def test_async_vector_env_over_pickled_envs(server_url: str) -> None:
    # "spawn" pickles the env fns into fresh processes: each worker unpickles
    # the env and connects on its own.
    env = CodimadTeamEnv("coverage", url=server_url, horizon=8, unit_actions=True)
    blob = pickle.dumps(env)
    envs = gym.vector.AsyncVectorEnv([functools.partial(pickle.loads, blob)] * 2, context="spawn")
    ref = CodimadTeamEnv("coverage", url=server_url, horizon=8, unit_actions=True)
    try:
        ids = envs.get_attr("session_id")
        assert len({*ids, env.session_id}) == 3
        obs, _ = envs.reset(seed=[4, 4])
        o, _ = ref.reset(seed=4)
        np.testing.assert_array_equal(obs[0], o)
        np.testing.assert_array_equal(obs[1], o)
        a = np.full((2, 3, 2), 0.5, dtype=np.float32)
        obs, rew, _, _, _ = envs.step(a)
        o, r, _, _, _ = ref.step(a[0])
        np.testing.assert_array_equal(obs[0], o)
        assert rew[0] == rew[1] == np.float32(r)
    finally:
        envs.close()
        env.close()
        ref.close()
    for sid in ids:
        _assert_session_closed(server_url, sid)
