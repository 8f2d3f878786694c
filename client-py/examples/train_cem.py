"""Cross-entropy method in plain numpy: a shared linear policy learns Pursuit-Evasion.

Every pursuer runs the same linear policy on features read from the global
state (docs/observations.md): the evader's offset from the robot, the
evader's velocity and the robot's own velocity,
``a_i = max_speed * tanh(W @ f_i)`` with ``W`` a 2 x 6 matrix. Each CEM
generation samples a population of ``W``, runs each candidate on a few
episode seeds in the envs of one server batch (one request steps the whole
population), keeps the elite and refits the Gaussian. The return of the mean
policy on held-out seeds rises from that of a random linear policy (robots
bump into walls) to one that chases and captures the evader.

    codimad serve &
    python examples/train_cem.py [--generations 12] [--population 24]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import codimad
from codimad.gym_env import CodimadVectorEnv

FEATURES = 6


def features(state: np.ndarray, n: int) -> np.ndarray:
    """``[M, N, 6]`` per-robot features out of the ``[M, S]`` pursuit state.

    Translation-invariant on purpose (no absolute position, no bias): with
    those, most random candidates drift into a wall and the first
    generations learn little but to stand still.
    """
    m = state.shape[0]
    robots = state[:, 1 : 1 + 4 * n].reshape(m, n, 4)  # x, y (/L), vx, vy (/max_speed)
    evader = state[:, 1 + 4 * n : 5 + 4 * n]  # x, y, vx, vy
    f = np.empty((m, n, FEATURES), dtype=np.float64)
    # The offset in units of a quarter arena, so that it weighs about as much
    # as the velocities (in units of their maximum).
    f[..., 0:2] = 4.0 * (evader[:, None, 0:2] - robots[..., 0:2])
    f[..., 2:4] = evader[:, None, 2:4]
    f[..., 4:6] = robots[..., 2:4]
    return f


def episode_returns(
    envs: CodimadVectorEnv, weights: np.ndarray, seeds: list[int], max_speed: float
) -> tuple[np.ndarray, np.ndarray]:
    """Return and capture of one episode per env, env ``e`` run by ``weights[e]``."""
    m, n = envs.num_envs, envs.single_action_space.shape[0]
    envs.reset(seed=seeds)
    alive = np.ones(m, dtype=bool)
    total = np.zeros(m)
    success = np.zeros(m, dtype=bool)
    while alive.any():
        a = max_speed * np.tanh(np.einsum("mkf,mnf->mnk", weights, features(envs.state(), n)))
        _, r, term, trunc, infos = envs.step(a.astype(np.float32))
        total += np.where(alive, r, 0.0)
        if "task_episode" in infos:
            success |= alive & infos["_task_episode"] & infos["task_episode"]["success"]
        # Envs whose episode ended keep stepping (NextStep autoreset resets
        # them) until the last one ends; their rewards are masked out.
        alive &= ~(term | trunc)
    return total, success


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default=codimad.default_url())
    p.add_argument("--generations", type=int, default=12)
    p.add_argument("--population", type=int, default=24)
    p.add_argument("--episodes", type=int, default=4, help="seeds per candidate")
    p.add_argument("--elite", type=int, default=6)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init-std", type=float, default=1.0)
    a = p.parse_args()

    pop, k = a.population, a.episodes
    envs = CodimadVectorEnv(
        "pursuit",
        pop * k,
        url=a.url,
        autoreset_mode="next_step",
        seed=a.seed,
        horizon=a.horizon,
    )
    max_speed = float(envs.single_action_space.high.max())
    rng = np.random.default_rng(a.seed)
    mean = np.zeros((2, FEATURES))
    std = np.full_like(mean, a.init_std)
    held_out = [10_000 + e % k for e in range(pop * k)]
    history: list[float] = []
    t0 = time.perf_counter()
    for g in range(a.generations + 1):
        # The mean policy on k held-out seeds (every env of the batch runs it).
        er, es = episode_returns(
            envs, np.broadcast_to(mean, (pop * k, *mean.shape)), held_out, max_speed
        )
        history.append(float(er[:k].mean()))
        print(
            f"generation {g:2d}  mean policy on held-out seeds: return {er[:k].mean():7.2f}, "
            f"captures {es[:k].mean():4.0%}  [{time.perf_counter() - t0:5.1f} s]"
        )
        if g == a.generations:
            break
        # All candidates meet the same k episode seeds of this generation:
        # the ranking compares policies, not the luck of the draw.
        seeds = [int(s) for s in rng.integers(2**31, size=k)] * pop
        w = mean + std * rng.standard_normal((pop, *mean.shape))
        ret, _ = episode_returns(envs, np.repeat(w, k, axis=0), seeds, max_speed)
        score = ret.reshape(pop, k).mean(axis=1)
        elite = w[np.argsort(score)[-a.elite :]]
        mean = elite.mean(axis=0)
        std = elite.std(axis=0) + 0.1  # a floor keeps exploring
        print(f"              population: return {score.mean():7.2f}, best {score.max():6.2f}")
    envs.close()
    print(f"mean-policy return on held-out seeds: {history[0]:.2f} -> {history[-1]:.2f}")


if __name__ == "__main__":
    main()
