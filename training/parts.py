"""What one run is made of (:class:`RunParts`): the env, the models, and the planner, gate and
agent of a round, built from a :class:`~hybrid.training.config.TrainConfig`. The stages of the
loop (``collect``, ``labelling``, ``fitting``, ``calibration``, ``evaluation``, ``checkpoints``)
each take the parts and the :class:`~hybrid.training.run_state.RunState`."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hybrid.agent import HybridAgent
from hybrid.constraint_sets import constraints_for
from hybrid.constraints import Constraints
from hybrid.core import DynamicsModel, Gate, Planner, Task
from hybrid.env_faults import EnvFaults
from hybrid.envs import make_env
from hybrid.episodes import EvalReport, evaluate
from hybrid.errors import ConfigError
from hybrid.gate_learning import feature_signals
from hybrid.gates import (
    CALIBRATION_TOLERANCE,
    Budget,
    calibration_episodes,
    episode_steps,
    make_gate,
    scorable_signals,
)
from hybrid.models.critic import PolicyValue, QEnsemble
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.limits import offset_seed
from hybrid.models.policy import Policy
from hybrid.models.value import ValueEnsemble
from hybrid.planners import SamplingConfig, make_planner
from hybrid.record import Spaces
from hybrid.spaces import box_bounds
from hybrid.tasks import task_for
from hybrid.training.config import TrainConfig
from hybrid.training.run_state import RunState

Logger = Callable[[dict[str, float], int], None]
"""``(metrics, env_steps)``: where the loop reports (TensorBoard unless the caller gives one)."""

RUN_SEED_STRIDE = 1_000_003
"""Run seeds' streams and reset seeds lie this far apart (``seed * RUN_SEED_STRIDE + offset``)."""


def check_step_api(
    env_id: str, env_kwargs: dict[str, Any] | None = None, factory: Callable[[], gym.Env] | None = None
) -> None:
    """Refuse, up front, an env with the old gym API (4-tuple ``step``, bare ``reset``) or
    non-bool ``terminated`` / ``truncated`` flags: one probe step on a separate instance (made
    by ``factory`` when given)."""
    env = (
        factory() if factory is not None else make_env(env_id, disable_env_checker=True, **(env_kwargs or {}))
    )
    raw = env.unwrapped  # the wrappers would fail on an old-API env before saying why
    try:
        try:
            reset = raw.reset(seed=0)
        except TypeError as error:
            raise ConfigError(f"{env_id}.reset(seed=...) failed ({error}): the old gym API?") from error
        if not (isinstance(reset, tuple) and len(reset) == 2 and isinstance(reset[1], dict)):
            raise ConfigError(
                f"{env_id}.reset() must return (obs, info) as gymnasium envs do, got {type(reset).__name__}"
            )
        result = raw.step(env.action_space.sample())
        if not (isinstance(result, tuple) and len(result) == 5):
            count = len(result) if isinstance(result, tuple) else type(result).__name__
            raise ConfigError(
                f"{env_id}.step() must return (obs, reward, terminated, truncated, info), got "
                f"{count} values: the old gym API; port the env to gymnasium (or wrap it with shimmy)"
            )
        flags = {"terminated": result[2], "truncated": result[3]}
        for name, flag in flags.items():
            if not isinstance(flag, bool | np.bool_):
                raise ConfigError(
                    f"{env_id}.step() returned {name}={flag!r} ({type(flag).__name__}); it must be a bool"
                )
    finally:
        env.close()


def run_constraints(name: str | None, env: gym.Env) -> Constraints | None:
    """The registered set ``name`` built for ``env`` (``None``: none); :class:`ConfigError`
    before anything is written for an unknown set, one of another env, or one a record cannot
    hold (state functions)."""
    if name is None:
        return None
    constraints = constraints_for(name, env)
    constraints.to_record()  # a set with state functions cannot be stored with the run
    return constraints


@dataclass(frozen=True)
class RunParts:
    """The env and models of one run, and the round's planner, gate and agent made from them.
    The modules are trained in place; what changes from round to round is in the
    :class:`~hybrid.training.run_state.RunState`."""

    config: TrainConfig
    env_kwargs: dict[str, Any]
    env_factory: Callable[[], gym.Env] | None
    env: gym.Env
    action_space: gym.spaces.Box
    spaces: Spaces
    observation_size: int
    """``S``"""
    action_size: int
    """``A``"""
    task: Task
    dynamics_config: EnsembleConfig
    """``config.dynamics``, with termination learned where the task has no termination rule."""
    model: EnsembleDynamics
    policy: Policy
    critic: QEnsemble | None
    """The critic of the current policy (``use_critic``), trained with the policy."""
    value: ValueEnsemble | PolicyValue | None
    """What the planners, the agent and the gate read as the value: the critic's
    ``Q(s, pi(s))``, the value of the data (``use_value``), or none."""
    round_signals: tuple[str, ...]
    """The signals every round scores (the combined gate's scales come from them)."""
    feature_signals: tuple[str, ...]
    """The signals the learned gate reads."""
    constraints: Constraints | None = None
    """The set the run trains under (``config.constraint``): every planner and agent of the run
    keeps it."""

    @staticmethod
    def build(config: TrainConfig, env_factory: Callable[[], gym.Env] | None = None) -> RunParts:
        """The parts of a run of ``config`` (its preset already applied): the env checked
        (a box action space, the gymnasium step API), fresh models seeded by ``config.seed``."""
        env_kwargs = dict(config.env_kwargs)  # checked by TrainConfig
        env = env_factory() if env_factory is not None else make_env(config.env, **env_kwargs)
        box_bounds(env.action_space)
        check_step_api(config.env, env_kwargs, env_factory)
        action_space = env.action_space
        assert isinstance(action_space, gym.spaces.Box)  # box_bounds refused anything else
        spaces = Spaces.of(env)
        assert env.observation_space.shape is not None  # Spaces.of refused a space without one
        S, A = env.observation_space.shape[0], action_space.shape[0]
        task = task_for(env)
        torch.manual_seed(config.seed)
        dynamics_config = config.dynamics
        if task.reward is None and not dynamics_config.learn_reward:
            raise ConfigError(
                f"{config.env}'s reward is not known to hybrid.tasks: keep --dynamics.learn-reward"
            )
        if task.termination is None and not dynamics_config.learn_termination:
            dynamics_config = dataclasses.replace(dynamics_config, learn_termination=True)
        model = EnsembleDynamics(S, A, dynamics_config)
        low, high = torch.as_tensor(action_space.low), torch.as_tensor(action_space.high)
        policy = Policy(S, low, high, config.policy)
        critic = QEnsemble(S, low, high, config.critic) if config.use_critic else None
        value: ValueEnsemble | PolicyValue | None = (
            PolicyValue(critic, policy)
            if critic is not None
            else ValueEnsemble(S, config.value)
            if config.use_value
            else None
        )
        parts = RunParts(
            config,
            env_kwargs,
            env_factory,
            env,
            action_space,
            spaces,
            S,
            A,
            task,
            dynamics_config,
            model,
            policy,
            critic,
            value,
            scorable_signals(config.policy.heads > 1, value is not None),
            feature_signals(config.policy.heads > 1, value is not None),
            run_constraints(config.constraint, env),
        )
        if parts.constraints is not None:
            parts.planner(0)  # a planner that takes no constraints is refused before any write
        return parts

    @property
    def run(self) -> Path:
        """The run folder."""
        return Path(self.config.resume or self.config.out)

    def stream(self, seed: int, offset: int) -> int:
        """The seed of a fitting or sampling stream in a round: its own ``seed`` offset by the
        round and by the run's ``--seed`` (``RUN_SEED_STRIDE`` apart per run seed), so that
        training seeds are independent replicates; run seed 0 keeps the streams of hybrid < 0.7."""
        return offset_seed(seed, self.config.seed * RUN_SEED_STRIDE + offset)

    def sampling(self, iteration: int) -> SamplingConfig:
        """The sampling settings of ``iteration``: its seed offset by the iteration."""
        return dataclasses.replace(
            self.config.sampling, seed=self.stream(self.config.sampling.seed, iteration)
        )

    def planner(self, iteration: int, model: DynamicsModel | None = None) -> Planner:
        """Round ``iteration``'s planner (``iteration == iterations``: the final agent's), with
        the terminal value from round ``value_from_iteration`` on; on ``model`` when given (the
        learned gate's labels plan on some of the members), else the run's ensemble."""
        config = self.config
        planning_value = min(config.value_from_iteration, config.iterations) <= iteration
        planner = make_planner(
            config.planner,
            self.model if model is None else model,
            self.task,
            self.action_space,
            self.sampling(iteration),
            config.qp,
            self.value if planning_value else None,
        )
        if self.constraints is not None:
            constrain = getattr(planner, "constrain", None)
            if not callable(constrain):
                raise ConfigError(
                    f"--constraint: the {config.planner!r} planner takes no constraints (no "
                    "constrain(constraints, objective)): use --planner cem or qp"
                )
            constrain(self.constraints, "planner")
        return planner

    def budget(self, state: RunState) -> Budget | None:
        """The planning budget of the gate (``budget``), seeded by the round."""
        if not self.config.budget:
            return None
        return Budget(self.config.target_plan_rate, seed=offset_seed(self.config.seed, state.iteration))

    def gate(self, state: RunState) -> Gate:
        """The configured gate at the state's threshold and fit."""
        config = self.config
        if config.gate == "random":
            return make_gate(
                "random", rate=config.target_plan_rate, seed=offset_seed(config.seed, state.iteration)
            )
        return make_gate(
            config.gate, threshold=state.threshold, budget=self.budget(state), fit=state.gate_fit
        )

    def agent(self, gate: Gate, state: RunState) -> HybridAgent:
        """The agent of the models as they are, with round ``state.iteration``'s planner (under
        the run's constraints, if any)."""
        agent = HybridAgent(
            self.policy,
            self.model,
            self.planner(state.iteration),
            gate,
            self.action_space,
            self.config.agent,
            self.value,
            state.gate_fit,
        )
        if self.constraints is not None:
            agent.constrain(self.constraints, "planner")
        return agent

    def env_faults(self) -> EnvFaults:
        """The env-fault rule for one loop over the env (a round, the seed steps, calibration)."""
        advice = (
            f"; finished rounds are saved in {self.run}: fix the env, then hybrid-train --resume {self.run}"
        )
        return EnvFaults(self.config.env, self.config.max_env_failures, advice)

    def calibration_episodes(self) -> int:
        """``config.calibration_episodes``, or where it is ``None`` the binomial rule's count for
        the target share on this env's episodes (:func:`hybrid.gates.calibration_episodes`)."""
        if self.config.calibration_episodes is not None:
            return self.config.calibration_episodes
        steps = episode_steps(self.env)
        return calibration_episodes(self.config.target_plan_rate, CALIBRATION_TOLERANCE, steps)

    def episodes(
        self,
        agent: HybridAgent,
        episodes: int,
        seed: int,
        *,
        signals: tuple[str, ...] = (),
        max_steps: int | None = None,
        calibrating: bool = False,
    ) -> EvalReport:
        """``episodes`` episodes of ``agent`` from reset seeds ``seed, seed + 1, ...`` on the
        episode runner, under the run's env-fault rule (traced, with the scores of ``signals``,
        when ``signals`` are given). ``calibrating``: a faulted episode is replaced by one from
        the next seed, so that calibration sees its full count of episodes (the faulted one's
        steps before the fault are real states and keep their scores)."""
        return evaluate(
            agent,
            self.config.env,
            episodes,
            seed,
            self.env_kwargs,
            trace=bool(signals),
            signals=signals,
            max_env_failures=self.config.max_env_failures,
            env_factory=self.env_factory,
            max_steps=max_steps,
            replace_faults=calibrating,
            constraints=self.constraints,
        )
