"""The ceiling of adaptation: planner always on the changed world's exact model.

A model that adapted perfectly within the episode would plan as the planner plans on the changed
world's true physics. This study plays planner always on an exact model that switches to the
changed world at its change step, as the env does, in the changed and in the nominal world,
episode ``j`` of both from reset seed ``seed + j`` (the change-point study's start states for
the same seed), and prints the after-change returns and their paired
difference: what the change costs even a planner that knows it exactly, of the return that
``recovered`` (:func:`hybrid.eval.perturbation.recovery`) measures against the nominal world.

The exact models (:data:`WORLDS`): ``hybrid/PendulumHeavy-v1`` on
:class:`~hybrid.envs.pendulum_model.PendulumEquations` (the bob 1.5 times heavier), the drone's
payload and downdraft on its exact linear model (:class:`~hybrid.linear_dynamics.LinearDynamics`
of the changed physics), and the changed InvertedPendulum-v5 worlds on
:class:`~hybrid.envs.mujoco_model.MujocoEquations` (the env's own MuJoCo physics, with the push
switched on, or the pole made twice as heavy).
``--run`` plays that run's own agent with the exact model in place of its learned one
(:func:`run_agent`: its CEM settings, its learned value, which InvertedPendulum's 5-step planner
needs even in the nominal world, and its policy's sequences among the samples); without it, the
default CEM with no value and no policy (:func:`plain_cem`).

    python -m hybrid.eval.ceiling [--world hybrid/PendulumHeavy-v1] [--run RUN] [--episodes 20]
        [--seed 20000] [--horizon H] [--out FILE.json]
    python -m hybrid.eval.ceiling --render FILE.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

import hybrid  # noqa: F401  (registers the changed worlds)
from hybrid.core import DynamicsModel
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.envs.pendulum_model import PendulumEquations
from hybrid.envs.perturb import HEAVY_PENDULUM_SCALE, ExternalForce, MassScale, variant
from hybrid.errors import ConfigError
from hybrid.eval.stats import mean_interval, paired_difference, where_all_present
from hybrid.gates import AlwaysPlan
from hybrid.linear_dynamics import LinearDynamics
from hybrid.models.device import set_threads
from hybrid.outputs import write_atomic
from hybrid.planners.cem import CEMPlanner, SamplingConfig
from hybrid.tasks import task_for

CHANGED = "hybrid/PendulumHeavy-v1"
"""The default world."""

Switch = Callable[[bool], None]
"""Puts an exact model in the changed world (``True``) or the nominal one."""

W = TypeVar("W", bound=gym.Wrapper)


def _heavier_pendulum(env: gym.Env) -> tuple[DynamicsModel, Switch]:
    model = PendulumEquations()

    def switch(changed: bool) -> None:
        model.mass = HEAVY_PENDULUM_SCALE if changed else 1.0

    return model, switch


def _pushed_pole(env: gym.Env) -> tuple[DynamicsModel, Switch]:
    """The env's own physics, pushed as its :class:`ExternalForce` pushes."""
    from hybrid.envs.mujoco_model import MujocoEquations

    push = _external_force(env)
    model = MujocoEquations(env, body=push.body)

    def switch(changed: bool) -> None:
        model.force = push.force if changed else np.zeros(3)

    return model, switch


def _heavier_pole(env: gym.Env) -> tuple[DynamicsModel, Switch]:
    """The env's own physics, its bodies made heavier as its :class:`MassScale` makes them."""
    from hybrid.envs.mujoco_model import MujocoEquations

    heavier = _wrapper(env, MassScale)
    model = MujocoEquations(env)

    def switch(changed: bool) -> None:
        model.scale_masses(heavier.body_ids, heavier.scale if changed else 1.0)

    return model, switch


def _external_force(env: gym.Env) -> ExternalForce:
    """The :class:`ExternalForce` among ``env``'s wrappers."""
    return _wrapper(env, ExternalForce)


def _wrapper(env: gym.Env, kind: type[W] | tuple[type[W], ...]) -> W:
    """The outermost wrapper of type ``kind`` (or of one of the types) among ``env``'s layers."""
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, kind):
            return layer
        layer = layer.env
    raise ConfigError(f"{env} has no {kind} wrapper")


class _Switched:
    """The drone's exact model of the nominal world or of the changed one (a
    :class:`~hybrid.core.DynamicsModel` by delegation to the active one)."""

    def __init__(self, nominal: DynamicsModel, changed: DynamicsModel) -> None:
        self.nominal, self.changed, self.active = nominal, changed, nominal

    def __getattr__(self, name: str) -> Any:
        return getattr(self.active, name)


def _changed_drone(env: gym.Env) -> tuple[DynamicsModel, Switch]:
    """The drone's exact observation model before and after its world's change: the payload of a
    :class:`MassScale` or the force of an :class:`ExternalForce`, as the wrapper applies it."""
    raw = typing.cast(DroneAltitudeEnv, env.unwrapped)
    changed_drone = DroneAltitudeEnv(raw.config)
    change: gym.Wrapper = _wrapper(env, (MassScale, ExternalForce))
    if isinstance(change, MassScale):
        changed_drone.change_physics(payload=raw.config.payload + (change.scale - 1.0) * raw.config.mass)
    else:
        force = float(typing.cast(ExternalForce, change).force)
        changed_drone.change_physics(disturbance=raw.config.disturbance + force)
    switched = _Switched(
        LinearDynamics(raw.observation_model()), LinearDynamics(changed_drone.observation_model())
    )

    def switch(changed: bool) -> None:
        switched.active = switched.changed if changed else switched.nominal

    return typing.cast(DynamicsModel, switched), switch


WORLDS: dict[str, Callable[[gym.Env], tuple[DynamicsModel, Switch]]] = {
    CHANGED: _heavier_pendulum,
    "hybrid/DroneAltitudePayload-v0": _changed_drone,
    "hybrid/DroneAltitudeWind-v0": _changed_drone,
    "hybrid/InvertedPendulumHeavyPole-v5": _heavier_pole,
    "hybrid/InvertedPendulumPushedPole-v5": _pushed_pole,
    "hybrid/InvertedPendulumHardPush-v5": _pushed_pole,
}
"""The changed worlds with an exact model: id -> builder, from a made env of that world, of the
model and of its switch."""


Play = Callable[[DynamicsModel, gym.Env, int], Callable[[np.ndarray], np.ndarray]]
"""``(exact model, env, episode) -> act``: what plays an episode of the ceiling on that model."""


@dataclass(frozen=True)
class Ceiling:
    """The planner the ceiling plays on the exact model, and what the tables call it."""

    play: Play
    description: str


def plain_cem(sampling: SamplingConfig) -> Ceiling:
    """CEM with ``sampling`` (its seed moved by the episode), no value and no policy."""

    def play(model: DynamicsModel, env: gym.Env, episode: int) -> Callable[[np.ndarray], np.ndarray]:
        config = dataclasses.replace(sampling, seed=sampling.seed + episode)
        planner = CEMPlanner(model, task_for(env), env.action_space, config)
        return lambda obs: planner.plan(torch.as_tensor(obs)).actions[0].numpy()

    return Ceiling(play, f"CEM, horizon {sampling.horizon}, no value, no policy")


def after_change_returns(
    world_id: str, changed: bool, episodes: int, seed: int, ceiling: Ceiling, progress: bool = False
) -> list[float | None]:
    """Planner always (``ceiling``) on the exact model in the changed world ``world_id``
    (``changed``) or its nominal one: each episode's return from the change step on (the reward
    of that step's transition included, as :func:`hybrid.eval.perturbation.recovery` counts it;
    ``None`` for an episode that ended before the change, as the change-point study has it)."""
    world = variant(world_id)
    returns = []
    for episode in tqdm(range(episodes), disable=not progress, desc="changed" if changed else "nominal"):
        env = gym.make(world_id if changed else world.nominal)
        model, switch = WORLDS[world_id](gym.make(world_id))
        act = ceiling.play(model, env, episode)
        obs, _ = env.reset(seed=seed + episode)
        after: float | None = None
        for step in range(world.max_episode_steps):
            switch(changed and step >= world.change_step)
            action = act(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            if step >= world.change_step:
                after = (after or 0.0) + float(reward)
            if terminated or truncated:
                break
        env.close()
        returns.append(after)
    return returns


def run_agent(run: str | Path, world_id: str, horizon: int | None = None) -> Ceiling:
    """The agent of the run in ``run`` (trained on ``world_id``'s nominal env) planning on every
    step with the exact model in place of its learned one: its CEM settings (``horizon`` if
    given; the seed moved by the episode), its value, and its policy, whose sequences the
    planner samples among, as on the learned model: what a perfectly adapted model would give
    that agent. :class:`ConfigError` for a run of another env or one whose planner is not CEM
    (the exact models have no Jacobians for the QP planner)."""
    from hybrid.agent import HybridAgent
    from hybrid.eval.perturbation import check_variant

    check_variant(run, variant(world_id))
    trained = HybridAgent.from_checkpoint(run, gate="always")
    if not isinstance(trained.planner, CEMPlanner):
        raise ConfigError(
            f"the ceiling plans with CEM; the run in {run} plans with {type(trained.planner).__name__}"
        )
    sampling = trained.planner.config
    if horizon is not None:
        sampling = dataclasses.replace(sampling, horizon=horizon)

    def play(model: DynamicsModel, env: gym.Env, episode: int) -> Callable[[np.ndarray], np.ndarray]:
        config = dataclasses.replace(sampling, seed=sampling.seed + episode)
        planner = CEMPlanner(model, task_for(env), env.action_space, config, trained.value)
        box = typing.cast(gym.spaces.Box, env.action_space)
        agent = HybridAgent(
            trained.policy, model, planner, AlwaysPlan(), box, trained.config, trained.value, trained.gate_fit
        )
        return agent.act

    value = "the run's value" if trained.value is not None else "no value"
    return Ceiling(play, f"the run's CEM, horizon {sampling.horizon}, {value}, its policy")


def _at_least_two(text: str) -> int:
    """An episode count with an interval (argparse type)."""
    if not text.isdigit() or int(text) < 2:
        raise argparse.ArgumentTypeError(
            f"needs an integer >= 2 (an interval needs two episodes), got {text!r}"
        )
    return int(text)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", choices=sorted(WORLDS), default=CHANGED)
    parser.add_argument("--run", default=None, help="plan with this run's CEM settings and value")
    parser.add_argument("--episodes", type=_at_least_two, default=20)
    parser.add_argument("--seed", type=int, default=20_000)
    parser.add_argument("--horizon", type=int, default=None, help="default: the run's (or CEM's default)")
    parser.add_argument("--out", default=None, help="also write the returns and summary to this JSON")
    parser.add_argument("--render", default=None, help="print the study of an --out file, run nothing")
    args = parser.parse_args(argv)
    if args.render:
        try:
            document = json.loads(Path(args.render).read_text())
            if not isinstance(document, dict):
                raise ConfigError(f"expected a JSON object, got {type(document).__name__}")
            print(render(document))
        except (OSError, ValueError, ConfigError) as error:
            parser.exit(2, f"hybrid.eval.ceiling: {args.render}: {error}\n")
        return
    set_threads(1)
    try:
        if args.run:
            ceiling = run_agent(args.run, args.world, args.horizon)
        else:
            sampling = SamplingConfig()
            if args.horizon is not None:
                sampling = dataclasses.replace(sampling, horizon=args.horizon)
            ceiling = plain_cem(sampling)
    except ConfigError as error:  # a run of another env or planner, a horizon out of bounds
        parser.exit(2, f"hybrid.eval.ceiling: {error}\n")
    changed = after_change_returns(args.world, True, args.episodes, args.seed, ceiling, progress=True)
    nominal = after_change_returns(args.world, False, args.episodes, args.seed, ceiling, progress=True)
    paired_changed, paired_nominal = where_all_present(changed, nominal)
    document = {
        "command": " ".join(["python -m hybrid.eval.ceiling", *(sys.argv[1:] if argv is None else argv)]),
        "world": args.world,
        "planner": ceiling.description,
        "seeds": [args.seed + j for j in range(args.episodes)],
        "changed": changed,
        "nominal": nominal,
        "changed_minus_nominal": dataclasses.asdict(paired_difference(paired_changed, paired_nominal)),
    }
    print(render(document))
    if args.out:
        write_atomic(Path(args.out), json.dumps(document, indent=1))


def render(document: dict[str, Any]) -> str:
    """The study's printout from its ``--out`` document: each world's after-change returns
    with a 95% t-interval over episodes, their paired difference, the share kept (where the
    returns are non-negative) and the episodes the change costs more than 10."""
    changed, nominal = document.get("changed"), document.get("nominal")
    if not (
        isinstance(changed, list)
        and isinstance(nominal, list)
        and len(changed) == len(nominal) >= 2
        and all(x is None or (isinstance(x, int | float) and math.isfinite(x)) for x in changed + nominal)
    ):
        raise ConfigError("a ceiling file needs 'changed' and 'nominal': equal lists of >= 2 finite returns")
    changed, nominal = where_all_present(changed, nominal)
    if len(changed) < 2:
        raise ConfigError("a ceiling file needs >= 2 episodes that reached the change in both worlds")
    # decimals: three where the returns are small (the drone's after-change returns)
    d = 3 if max(abs(float(np.mean(changed))), abs(float(np.mean(nominal)))) < 10.0 else 1
    lines = [f"planner always on the exact model of {document.get('world')} ({document.get('planner')}):"]
    for name, returns in (("changed world", changed), ("nominal world", nominal)):
        interval = mean_interval(returns)
        lines.append(
            f"exact model, {name}: after the change {interval.mean:.{d}f} "
            f"[{interval.low:.{d}f}, {interval.high:.{d}f}] (n = {interval.n} episodes)"
        )
    difference = paired_difference(changed, nominal)
    lines.append(
        f"changed - nominal (paired): {difference.mean:+.{d}f} [{difference.low:+.{d}f}, "
        f"{difference.high:+.{d}f}], {difference.positive}/{difference.n} episodes > 0; per episode: "
        + " ".join(f"{c - n:+.{d}f}" for c, n in zip(changed, nominal, strict=True))
    )
    if min(np.min(changed), np.min(nominal)) >= 0 and np.mean(nominal) > 0:  # a share means something
        kept = float(np.mean(changed) / np.mean(nominal))
        lines.append(f"the changed world keeps {kept:.1%} of the nominal world's return (mean over mean)")
    broken = int(np.sum(np.asarray(changed) < np.asarray(nominal) - 10.0))
    lines.append(f"episodes the change costs more than 10: {broken} of {len(changed)}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
