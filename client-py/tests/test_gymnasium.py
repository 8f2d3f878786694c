"""Gymnasium: registered team envs (check_env) and the batched VectorEnv's autoreset modes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import codimad
from codimad import ServerError
from codimad.gym_env import CodimadTeamEnv, CodimadVectorEnv


@pytest.mark.parametrize("env_id", sorted(codimad.GYM_IDS))
def test_registered_team_env_passes_check_env(url: str, env_id: str) -> None:
    env = gym.make(env_id, url=url, horizon=30)
    try:
        assert isinstance(env.unwrapped, CodimadTeamEnv)
        check_env(env.unwrapped, skip_render_check=True)
        obs, _ = env.reset(seed=3)
        assert obs.shape == (3, 4, 32, 32) and env.observation_space.contains(obs)
        done, steps = False, 0
        while not done:
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs) and isinstance(r, float)
            done, steps = term or trunc, steps + 1
        assert info["task_episode"]["length"] == steps <= 30
    finally:
        env.close()


def test_team_env_oracle_view_and_state(url: str) -> None:
    env = CodimadTeamEnv("pursuit", url=url, view="oracle", n_robots=2)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2, 5, 32, 32) and env.observation_space.contains(obs)
    assert env.state().shape == (1 + 4 * 2 + 4,)
    env.close()


def test_make_vec_uses_the_server_batch(url: str) -> None:
    envs = gym.make_vec(
        "codimad/PursuitEvasion-v0",
        num_envs=4,
        vectorization_mode="vector_entry_point",
        url=url,
    )
    try:
        assert isinstance(envs.unwrapped, CodimadVectorEnv)
        obs, _ = envs.reset(seed=0)
        assert obs.shape == (4, 3, 4, 32, 32)
    finally:
        envs.close()


def _vec(url: str, mode: str, m: int = 3, **kw: object) -> CodimadVectorEnv:
    return CodimadVectorEnv("coverage", m, url=url, autoreset_mode=mode, seed=0, horizon=6, **kw)


def _actions(rng: np.random.Generator, m: int) -> np.ndarray:
    return rng.uniform(-50, 50, (m, 3, 2)).astype(np.float32)


def test_vector_spaces_and_metadata(url: str) -> None:
    for mode, enum in [
        ("next_step", AutoresetMode.NEXT_STEP),
        ("same_step", AutoresetMode.SAME_STEP),
        ("disabled", AutoresetMode.DISABLED),
    ]:
        v = _vec(url, mode)
        assert v.metadata["autoreset_mode"] == enum
        assert v.num_envs == 3
        assert v.single_observation_space.shape == (3, 4, 32, 32)
        assert v.observation_space.shape == (3, 3, 4, 32, 32)
        assert v.action_space.shape == (3, 3, 2)
        obs, infos = v.reset(seed=1)
        assert v.observation_space.contains(obs) and infos == {}
        assert v.state().shape == (3, 78)
        v.close()


def test_same_step_final_obs_matches_next_step(url: str) -> None:
    # Same seeds, same actions: SameStep's final_obs is NextStep's last
    # observation, and SameStep's reset observation is what NextStep
    # returns one step later.
    ns, ss = _vec(url, "next_step"), _vec(url, "same_step")
    rng = np.random.default_rng(1)
    ns.reset(seed=4)
    ss.reset(seed=4)
    for _ in range(6):
        a = _actions(rng, 3)
        o1, r1, te1, tr1, i1 = ns.step(a)
        o2, r2, te2, tr2, i2 = ss.step(a)
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(te1 | tr1, te2 | tr2)
    assert (tr2 | te2).all() and i2["_final_obs"].all() and "task_episode" in i1
    for e in range(3):
        np.testing.assert_array_equal(i2["final_obs"][e], o1[e])
    ep1, ep2 = i1["task_episode"], i2["final_info"]["task_episode"]
    for k in ("metric", "length", "episode_return", "collisions"):
        np.testing.assert_array_equal(ep1[k], ep2[k])
    assert (ep2["length"] == 6).all() and ep2["_length"].all()
    # NextStep: the next step resets (action ignored), reward 0, flags false.
    o1, r1, te1, tr1, i1 = ns.step(_actions(rng, 3))
    np.testing.assert_array_equal(o1, o2)
    assert (r1 == 0).all() and not te1.any() and not tr1.any() and "task_episode" not in i1
    ns.close()
    ss.close()


def test_disabled_reset_mask(url: str) -> None:
    v = _vec(url, "disabled")
    rng = np.random.default_rng(2)
    v.reset(seed=0)
    for _ in range(6):
        obs, _, _, trunc, _ = v.step(_actions(rng, 3))
    assert trunc.all()
    with pytest.raises(ServerError) as e:
        v.step(_actions(rng, 3))
    assert e.value.code == "needs_reset"
    mask = np.array([True, False, True])
    obs2, _ = v.reset(seed=[10, 11, 12], options={"reset_mask": mask})
    np.testing.assert_array_equal(obs2[1], obs[1])  # outside the mask: unchanged
    fresh = _vec(url, "disabled")
    ref, _ = fresh.reset(seed=[10, 11, 12])
    np.testing.assert_array_equal(obs2[0], ref[0])
    np.testing.assert_array_equal(obs2[2], ref[2])
    with pytest.raises(ServerError):  # env 1 still ended
        v.step(_actions(rng, 3))
    v.reset(options={"reset_mask": ~mask})
    v.step(_actions(rng, 3))
    v.close()
    fresh.close()


def test_vector_reset_seed_is_deterministic(url: str) -> None:
    a, b = _vec(url, "next_step", m=2), _vec(url, "next_step", m=2)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=[7, 8])
    np.testing.assert_array_equal(oa, ob)
    rng = np.random.default_rng(0)
    for _ in range(10):  # across an autoreset (horizon 6)
        act = _actions(rng, 2)
        for x, y in zip(a.step(act)[:4], b.step(act)[:4], strict=True):
            np.testing.assert_array_equal(x, y)
    a.close()
    b.close()


@pytest.mark.parametrize("mode", ["next_step", "same_step"])
def test_gymnasium_episode_statistics_wrapper(url: str, mode: str) -> None:
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    v = RecordEpisodeStatistics(_vec(url, mode, m=2))
    v.reset(seed=0)
    rng = np.random.default_rng(0)
    ours, theirs = [], []
    for _ in range(13):  # two episodes of 6 (+1 reset step in NextStep)
        _, _, _, _, infos = v.step(_actions(rng, 2))
        if "episode" in infos:
            theirs.append(infos["episode"]["l"][infos["_episode"]])
        ep = infos.get("final_info", infos).get("task_episode")
        if ep is not None:
            ours.append(ep["length"][ep["_length"]])
    assert len(theirs) == len(ours) == 2
    for a, b in zip(theirs, ours, strict=True):
        np.testing.assert_array_equal(a, b)
    v.close()
