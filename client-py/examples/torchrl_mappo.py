"""TorchRL multi-agent PPO (MAPPO) on Coverage, after TorchRL's own multi-agent PPO recipe.

The env is :class:`codimad.torchrl.CodimadTorchRLEnv`: one server batch of M
envs, batch size ``[M]``, a ``robots`` group. The actor is one CNN shared by
the robots (``MultiAgentConvNet`` then ``MultiAgentMLP``, a TanhNormal over
``[-1, 1]^2``) on each robot's student view; the critic reads the global
``state`` (centralised, as in MAPPO). A ``Collector`` gathers frames,
GAE gives the advantages, ``ClipPPOLoss`` the update. Progress every
collection; at the end the deterministic actor and a random team each play
one episode on every held-out seed, and the result goes to ``--out``.

    pip install 'codimad[torchrl]'
    codimad serve &
    python examples/torchrl_mappo.py --minutes 28 --threads 2 --out torchrl.json

Figures in docs/python-trainers.md.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MultiAgentConvNet, MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from codimad.torchrl import CodimadTorchRLEnv

G = "robots"


def make_actor(env: CodimadTorchRLEnv) -> ProbabilisticActor:
    n = env.n_robots
    c = env.observation_spec[G, "observation"].shape[-3]
    net = nn.Sequential(
        MultiAgentConvNet(
            n,
            centralized=False,
            share_params=True,
            in_features=c,
            num_cells=[16, 32, 32],
            kernel_sizes=3,
            strides=2,
            paddings=1,
            activation_class=nn.ReLU,
        ),
        MultiAgentMLP(
            n_agent_inputs=32 * 4 * 4,
            n_agent_outputs=4,
            n_agents=n,
            centralized=False,
            share_params=True,
            depth=1,
            num_cells=128,
            activation_class=nn.Tanh,
        ),
        NormalParamExtractor(),
    )
    module = TensorDictModule(
        net, in_keys=[(G, "observation")], out_keys=[(G, "loc"), (G, "scale")]
    )
    spec = env.full_action_spec[G, "action"]
    return ProbabilisticActor(
        module=module,
        spec=env.full_action_spec,
        in_keys=[(G, "loc"), (G, "scale")],
        out_keys=[(G, "action")],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
    )


class StateCritic(nn.Module):
    """V(state), one value per robot (the same for all: the team's)."""

    def __init__(self, state_dim: int, n: int) -> None:
        super().__init__()
        self.n = n
        self.net = nn.Sequential(
            nn.Linear(state_dim, 128), nn.Tanh(), nn.Linear(128, 128), nn.Tanh(), nn.Linear(128, 1)
        )

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        v: torch.Tensor = self.net(state).unsqueeze(-2)
        return v.expand(*v.shape[:-2], self.n, 1)


def evaluate(
    actor: Any, seeds: list[int], url: str | None, random: bool, **cfg: Any
) -> list[float]:
    """Metric of the first episode of each seed (every episode ends by the horizon)."""
    env = CodimadTorchRLEnv("coverage", len(seeds), url=url, **cfg)
    try:
        env.set_env_seeds(seeds)
        policy = None if random else actor
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = env.rollout(env.batch.horizon, policy=policy, break_when_any_done=False)
        done = td["next", "done"][..., 0]
        return [float(td["next", "episode", "metric"][e][done[e]][0]) for e in range(len(seeds))]
    finally:
        env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", default=None, help="server address (default $CODIMAD_URL)")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--frames", type=int, default=2_000_000, help="env-steps to collect (x3 robots)")
    p.add_argument("--minutes", type=float, default=None, help="stop training after this long")
    p.add_argument("--frames-per-batch", type=int, default=1024, help="env-steps per collection")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--minibatch", type=int, default=256, help="env-steps per minibatch")
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--entropy", type=float, default=0.0, help="entropy bonus coefficient")
    p.add_argument("--raw-advantage", action="store_true", help="do not normalise advantages")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-seeds", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--out", default=None, help="write the result as JSON here")
    p.add_argument("--save", default=None, help="save the actor's state_dict here (torch.save)")
    args = p.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = {} if args.horizon is None else {"horizon": args.horizon}
    env = CodimadTorchRLEnv("coverage", args.envs, url=args.url, seed=args.seed, **cfg)
    actor = make_actor(env)
    critic = TensorDictModule(
        StateCritic(env.batch.state_dim, env.n_robots),
        in_keys=["state"],
        out_keys=[(G, "state_value")],
    )
    collector = Collector(
        env,
        actor,
        frames_per_batch=args.frames_per_batch,
        total_frames=args.frames,
        device="cpu",
        auto_register_policy_transforms=False,  # the actor has no recurrent state
    )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(args.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=args.minibatch,
    )
    # Advantages normalised per minibatch, as SB3's PPO does by default (without
    # it the first run here peaked at 70 % and fell back to 45 %: docs).
    loss = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        entropy_coeff=args.entropy,
        normalize_advantage=not args.raw_advantage,
    )
    loss.set_keys(
        reward=(G, "reward"),
        action=(G, "action"),
        value=(G, "state_value"),
        done=(G, "done"),
        terminated=(G, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    optim = torch.optim.Adam(loss.parameters(), args.lr)

    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    frames = 0
    for td in collector:
        frames += td.numel()
        with torch.no_grad():
            loss.value_estimator(
                td,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        buffer.extend(td.reshape(-1))
        for _ in range(args.epochs):
            for _ in range(td.numel() // args.minibatch):
                out = loss(buffer.sample())
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
                optim.step()
        collector.update_policy_weights_()
        done = td["next", "done"][..., 0]
        metrics = td["next", "episode", "metric"][..., 0][done]
        wall = time.perf_counter() - t0
        row = {
            "frames": frames,
            "wall_s": round(wall, 1),
            "episodes": int(done.sum()),
            "metric": float(metrics.mean()) if len(metrics) else None,
        }
        rows.append(row)
        metric = "-" if row["metric"] is None else f"{row['metric']:.1f} %"
        print(
            f"{frames:>8}/{args.frames} env-steps  {wall:6.0f} s  {frames / wall:5.0f}/s  "
            f"episodes {row['episodes']:>3}  metric {metric}",
            flush=True,
        )
        if args.minutes is not None and wall > 60 * args.minutes:
            break
    collector.shutdown()
    train_s = time.perf_counter() - t0
    if args.save:
        torch.save(actor.state_dict(), args.save)
    env.close()

    seeds = list(range(10_000, 10_000 + args.eval_seeds))
    trained = evaluate(actor, seeds, args.url, random=False, **cfg)
    random = evaluate(actor, seeds, args.url, random=True, **cfg)
    mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
    print(
        f"held-out seeds ({len(seeds)}): trained {mean(trained):.1f} %, "
        f"random {mean(random):.1f} %; trained in {train_s:.0f} s"
    )
    if args.out:
        result = {
            "args": vars(args),
            "train_s": round(train_s, 1),
            "trained": trained,
            "random": random,
            "trained_mean": mean(trained),
            "random_mean": mean(random),
            "progress": rows,
        }
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
