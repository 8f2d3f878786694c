"""codimad.sb3: the robot-slot VecEnv agrees with the vector env, and SB3 trains on it.

Needs the ``sb3`` extra (torch, stable-baselines3), which the test command
installs in its trainers stage; without it every test here is reported as
skipped.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor

from codimad.gym_env import CodimadVectorEnv
from codimad.sb3 import CodimadSB3VecEnv, cnn_policy_kwargs, evaluate

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_slots_follow_the_vector_env_step_for_step(url: str) -> None:
    # Same seed, same actions: the SB3 slots are the vector env's robots, in
    # order, and an episode end carries SB3's terminal_observation.
    m, n, horizon = 2, 3, 6
    sb3 = CodimadSB3VecEnv("coverage", m, url=url, seed=11, horizon=horizon)
    ref = CodimadVectorEnv(
        "coverage",
        m,
        url=url,
        seed=11,
        horizon=horizon,
        autoreset_mode="same_step",
        unit_actions=True,
    )
    try:
        assert sb3.num_envs == m * n
        assert sb3.observation_space.shape == (4, 32, 32)
        assert (sb3.action_space.low == -1).all() and (sb3.action_space.high == 1).all()
        obs = sb3.reset()
        ref_obs, _ = ref.reset()
        np.testing.assert_array_equal(obs, ref_obs.reshape(m * n, 4, 32, 32))
        rng = np.random.default_rng(0)
        ended = 0
        for t in range(2 * horizon + 1):
            a = rng.uniform(-1, 1, size=(m * n, 2)).astype(np.float32)
            obs, rew, done, infos = sb3.step(a)
            r_obs, r_rew, r_term, r_trunc, r_info = ref.step(a.reshape(m, n, 2))
            np.testing.assert_array_equal(obs, r_obs.reshape(m * n, 4, 32, 32))
            np.testing.assert_array_equal(rew, np.repeat(r_rew, n))
            np.testing.assert_array_equal(done, np.repeat(r_term | r_trunc, n))
            for k in range(m * n):
                e, r = divmod(k, n)
                if not done[k]:
                    assert infos[k] == {}
                    continue
                ended += 1
                np.testing.assert_array_equal(
                    infos[k]["terminal_observation"], r_info["final_obs"][e][r]
                )
                assert infos[k]["TimeLimit.truncated"] == bool(r_trunc[e] and not r_term[e])
                ep = infos[k]["task_episode"]
                assert ep["metric"] == r_info["final_info"]["task_episode"]["metric"][e]
                assert infos[k]["episode"]["l"] == ep["length"] == horizon
                assert infos[k]["episode"]["r"] == ep["episode_return"]
            if t == horizon - 1:
                assert done.all()  # the horizon ends every env at once
        assert ended == 2 * m * n
    finally:
        sb3.close()
        ref.close()


def test_seed_gives_each_env_its_first_slots_seed(server_url: str) -> None:
    sb3 = CodimadSB3VecEnv("pursuit", 2, url=server_url)
    ref = CodimadVectorEnv("pursuit", 2, url=server_url, seed=0)
    try:
        assert sb3.seed(7) == [7, 8, 9, 10, 11, 12]
        obs = sb3.reset()
        ref_obs, _ = ref.reset(seed=[7, 10])
        np.testing.assert_array_equal(obs, ref_obs.reshape(6, 4, 32, 32))
        # The seeds are used once: the next reset draws each env's next seed.
        assert sb3._seeds == [None] * 6
    finally:
        sb3.close()
        ref.close()


def test_bad_inputs_are_refused(server_url: str) -> None:
    sb3 = CodimadSB3VecEnv("box", 1, url=server_url, seed=0)
    try:
        sb3.reset()
        with pytest.raises(ValueError, match=r"shape \(3, 2\)"):
            sb3.step(np.zeros((2, 2), np.float32))
        with pytest.raises(RuntimeError, match="step_async"):
            sb3.step_wait()
        sb3.set_options({"reset_mask": [True]})
        with pytest.raises(ValueError, match="no reset options"):
            sb3.reset()
    finally:
        sb3.close()
    with pytest.raises(ValueError, match="unknown task"):
        CodimadSB3VecEnv("soccer", 1, url=server_url)


def test_copies_open_their_own_sessions(server_url: str) -> None:
    sb3 = CodimadSB3VecEnv("coverage", 2, url=server_url, seed=3)
    copy = pickle.loads(pickle.dumps(sb3))
    try:
        assert copy.session_id != sb3.session_id
        np.testing.assert_array_equal(copy.reset(), sb3.reset())
    finally:
        copy.close()
        sb3.close()


def test_ppo_learns_and_evaluation_is_reproducible(server_url: str) -> None:
    venv = VecMonitor(CodimadSB3VecEnv("coverage", 2, url=server_url, seed=0, horizon=16))
    try:
        model = PPO(
            "CnnPolicy",
            venv,
            n_steps=32,
            batch_size=64,
            n_epochs=1,
            policy_kwargs=cnn_policy_kwargs(features_dim=32),
            seed=0,
            device="cpu",
        )
        model.learn(2 * 192)
        assert model.num_timesteps == 384
        # VecMonitor sees an episode per slot every 16 steps.
        assert len(model.ep_info_buffer) == 6 * 384 // (6 * 16)
    finally:
        venv.close()
    seeds = [5, 6, 7]
    first = evaluate(model, "coverage", seeds, url=server_url, horizon=16)
    again = evaluate(model, "coverage", seeds, url=server_url, horizon=16)
    assert [e["seed"] for e in first] == seeds
    assert first == again
    assert all(e["length"] == 16 and 0 < e["metric"] <= 100 for e in first)


def test_example_runs_and_writes_its_result(server_url: str, tmp_path: Path) -> None:
    out = tmp_path / "sb3.json"
    args = ["--timesteps", "768", "--envs", "2", "--n-steps", "64", "--batch-size", "64"]
    args += ["--eval-seeds", "2", "--horizon", "20", "--out", str(out)]
    p = subprocess.run(
        [sys.executable, str(EXAMPLES / "sb3_ppo.py"), "--url", server_url, *args],
        check=True,
        capture_output=True,
        text=True,
        env={**os.environ, "CODIMAD_URL": server_url},
        timeout=300,
    )
    assert "held-out seeds (2)" in p.stdout, p.stdout
    result = json.loads(out.read_text())
    assert len(result["episodes"]["trained"]) == len(result["episodes"]["random"]) == 2
    assert [r["agent_steps"] for r in result["progress"]] == [384, 768]
    assert 0 < result["trained"]["metric_mean"] <= 100


def test_supersuit_route_with_the_sb3_base_class(server_url: str) -> None:
    # The documented route, as a user types it: four copies of an
    # unseeded env, each with its own session, in SB3's VecEnv API; PPO runs on it.
    import supersuit as ss

    import codimad

    base = codimad.parallel_env("coverage", url=server_url, horizon=8, unit_actions=True)
    venv = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(base), 4, num_cpus=0, base_class="stable_baselines3"
    )
    try:
        ids = {e.par_env.session_id for e in venv.venv.vec_envs}
        assert len(ids) == 4 and base.session_id not in ids
        assert venv.num_envs == 12
        model = PPO("MlpPolicy", venv, n_steps=16, batch_size=48, n_epochs=1, device="cpu")
        model.learn(12 * 16)
        assert model.num_timesteps == 192
    finally:
        venv.close()
        base.close()


def test_bench_trainers_reports_every_adapter(server_url: str) -> None:
    pytest.importorskip("torchrl")
    args = ["--url", server_url, "--transports", "http", "--envs", "2", "--steps", "20"]
    p = subprocess.run(
        [
            sys.executable,
            str(EXAMPLES.parent / "benchmarks" / "bench_trainers.py"),
            *args,
            "--repeats",
            "2",
            "--json",
        ],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    rows = json.loads(p.stdout.strip().splitlines()[-1])["results"]
    names = ["raw", "sb3-vecenv", "sb3-rollout", "torchrl-env", "torchrl-collector"]
    assert [r["adapter"] for r in rows] == names
    assert rows[0]["share_of_raw"] == 1.0
    assert all(r["steps_per_s"] > 0 for r in rows)


def test_plot_trainers_draws_the_shipped_runs(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    runs = EXAMPLES.parents[1] / "checkpoints" / "python"
    files = [runs / "coverage-sb3-ppo.json", runs / "coverage-rllib-ppo.json"]
    out = tmp_path / "trainers.png"
    subprocess.run(
        [sys.executable, str(EXAMPLES / "plot_trainers.py"), *map(str, files), "--out", str(out)],
        check=True,
        capture_output=True,
        timeout=120,
    )
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = subprocess.run(
        [sys.executable, str(EXAMPLES / "plot_trainers.py"), str(files[0]), "--labels", "a,b"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "2 labels for 1 results" in bad.stderr
