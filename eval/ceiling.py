"""The ceiling of adaptation on the heavier pendulum: planner always on the exact equations.

A model that adapted perfectly within the episode would plan as CEM plans on the changed world's
true equations. This study plays planner always (CEM, no policy, no proposal) on
:class:`~hybrid.envs.pendulum_model.PendulumEquations` in ``hybrid/PendulumHeavy-v1`` (the
model's bob turns 1.5 times heavier at the world's change step, as the env's does) and in
Pendulum-v1, episode ``j`` of both from reset seed ``seed + j`` (the change-point study's start
states for the same seed), and prints the after-change returns and their paired difference: what
the heavier bob costs even a planner that knows it exactly, of the return that
``recovered`` (:func:`hybrid.eval.perturbation.recovery`) measures against the nominal world.

    python -m hybrid.eval.ceiling [--episodes 20] [--seed 20000] [--horizon 15]
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import hybrid  # noqa: F401  (registers the changed worlds)
from hybrid.envs.pendulum_model import PendulumEquations
from hybrid.envs.perturb import HEAVY_PENDULUM_SCALE, variant
from hybrid.eval.stats import mean_interval, paired_difference
from hybrid.models.device import set_threads
from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.tasks import task_for

CHANGED = "hybrid/PendulumHeavy-v1"


def after_change_returns(
    changed: bool, episodes: int, seed: int, sampling: SamplingConfig, progress: bool = False
) -> list[float]:
    """Planner always on the exact equations in the heavier world (``changed``) or the nominal
    one: each episode's return from the change step on (the reward of that step's transition
    included, as :func:`hybrid.eval.perturbation.recovery` counts it)."""
    world = variant(CHANGED)
    returns = []
    for episode in tqdm(range(episodes), disable=not progress, desc="heavier" if changed else "nominal"):
        env = gym.make(CHANGED if changed else world.nominal)
        model = PendulumEquations()
        config = dataclasses.replace(sampling, seed=sampling.seed + episode)
        planner = CEMPlanner(model, task_for(env), env.action_space, config)
        obs, _ = env.reset(seed=seed + episode)
        after = 0.0
        for step in range(world.max_episode_steps):
            model.mass = HEAVY_PENDULUM_SCALE if changed and step >= world.change_step else 1.0
            action = planner.plan(torch.as_tensor(obs)).actions[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            after += float(reward) if step >= world.change_step else 0.0
            if terminated or truncated:
                break
        env.close()
        returns.append(after)
    return returns


def _at_least_two(text: str) -> int:
    """An episode count with an interval (argparse type)."""
    if not text.isdigit() or int(text) < 2:
        raise argparse.ArgumentTypeError(
            f"needs an integer >= 2 (an interval needs two episodes), got {text!r}"
        )
    return int(text)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=_at_least_two, default=20)
    parser.add_argument("--seed", type=int, default=20_000)
    parser.add_argument("--horizon", type=int, default=SamplingConfig().horizon)
    args = parser.parse_args(argv)
    set_threads(1)
    sampling = SamplingConfig(horizon=args.horizon)
    heavier = after_change_returns(True, args.episodes, args.seed, sampling, progress=True)
    nominal = after_change_returns(False, args.episodes, args.seed, sampling, progress=True)
    for name, returns in (("heavier world", heavier), ("nominal world", nominal)):
        interval = mean_interval(returns)
        print(
            f"exact equations, {name}: after the change {interval.mean:.1f} "
            f"[{interval.low:.1f}, {interval.high:.1f}] (n = {interval.n} episodes)"
        )
    difference = paired_difference(heavier, nominal)
    print(
        f"heavier - nominal (paired): {difference.mean:+.1f} [{difference.low:+.1f}, "
        f"{difference.high:+.1f}], {difference.positive}/{difference.n} episodes > 0; per episode: "
        + " ".join(f"{h - n:+.1f}" for h, n in zip(heavier, nominal, strict=True))
    )
    broken = int(np.sum(np.asarray(heavier) < np.asarray(nominal) - 10.0))
    print(f"episodes the heavier bob costs more than 10: {broken} of {len(heavier)}")


if __name__ == "__main__":
    main()
