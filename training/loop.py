"""The outer loop: random seed steps -> fit the ensemble and the value -> act (planning, later
gated) with DAgger labels from the planner -> refit the ensemble and the value -> distil the
labels into the policy -> calibrate the gate -> checkpoint -> repeat; then evaluate.

The value (:class:`~hybrid.models.value.ValueEnsemble`, ``--use-value``; the InvertedPendulum-v5
preset turns it on) is fitted to lambda-returns of the whole replay buffer every round; the
planners add ``gamma^H V(s_H)`` to every candidate, so a short horizon sees past itself. With
the critic instead (:mod:`~hybrid.models.critic`, ``--use-critic``; the InvertedDoublePendulum-v5
and Hopper-v5 presets) the value is ``Q(s, pi(s))`` of the current policy, and the distillation
step trains the critic and the policy together from the whole buffer (the policy ascending the
critic besides imitating the labels), after the seed steps too.

Every iteration is seeded from ``(seed, iteration)`` alone (env resets, fitting, sampling), and
a checkpoint holds everything the next iteration reads (weights and normalisers, the replay
data, the labels, the gate scores and threshold, the counters), so ``resume`` continues exactly
where an interrupted run stopped: a resumed run ends with the same data as an uninterrupted one.
An iteration interrupted half-way is redone from its start (its partial data is not kept).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from hybrid.agent import ActingPolicy, HybridAgent, imagine_batch, proposal_policy
from hybrid.checkpoint import write_checkpoint
from hybrid.configs import to_dict
from hybrid.core import Gate, Planner
from hybrid.env_faults import EnvFaults
from hybrid.envs import make_env
from hybrid.episodes import EvalReport, evaluate
from hybrid.errors import ConfigError
from hybrid.gate_learning import feature_signals, fit_gate
from hybrid.gates import (
    SIGNALS,
    AlwaysPlan,
    Budget,
    GateFit,
    NeverPlan,
    calibrate,
    combined_scores,
    make_gate,
    signal_features,
)
from hybrid.json_limits import parse_bounded
from hybrid.models.critic import PolicyValue, QEnsemble, actor_critic_updates
from hybrid.models.device import set_threads
from hybrid.models.dynamics import EnsembleDynamics
from hybrid.models.limits import offset_seed
from hybrid.models.policy import Policy
from hybrid.models.value import ValueEnsemble
from hybrid.planners import SamplingConfig, TrajectoryScorer, make_planner
from hybrid.record import (
    Counters,
    PlannerRecord,
    RunRecord,
    Spaces,
    checked_env_kwargs,
    fit_record,
    gate_tensors,
    package_versions,
)
from hybrid.spaces import box_bounds
from hybrid.tasks import task_for
from hybrid.training.config import TrainConfig
from hybrid.training.data import Labels, Transitions
from hybrid.training.presets import preset_row, with_preset
from hybrid.training.run_folder import Ownership, RunFolder
from hybrid.training.run_state import RunState, resumed_state

Logger = Callable[[dict[str, float], int], None]
"""``(metrics, env_steps)``: where the loop reports (the CLI writes them to TensorBoard)."""


@dataclass(frozen=True)
class TrainResult:
    """The trained agent's parts and the final evaluation."""

    run: Path
    agent: HybridAgent
    env_steps: int
    evaluations: dict[str, EvalReport]

    def save(self, table: str) -> None:
        """Write ``evaluation.json`` (every agent's metrics and returns) and ``result.txt``
        (``table``) into the run folder, each atomically."""
        evaluation = {
            name: {**report.metrics(""), "returns": report.returns.tolist()}
            for name, report in self.evaluations.items()
        }
        ownership = Ownership(self.run)
        ownership.write("evaluation.json", json.dumps(evaluation, indent=1))
        ownership.write("result.txt", table + "\n")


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


class Trainer:
    """Composes the env, the models, the planner and the gate of one run (see the module docstring).

    ``folder``: the :class:`~hybrid.training.run_folder.RunFolder` the caller already holds (the CLI
    takes it before it opens TensorBoard); without one, :meth:`train` takes it itself.
    ``env_factory``: makes the envs of the run (training, calibration, the final evaluation)
    instead of ``gym.make(config.env, **env_kwargs)``, e.g. with wrappers of your own. The
    record still names ``config.env``: loading the run makes that id, without your wrappers.
    """

    def __init__(
        self,
        config: TrainConfig,
        log: Logger | None = None,
        folder: RunFolder | None = None,
        env_factory: Callable[[], gym.Env] | None = None,
    ) -> None:
        config = with_preset(config)
        self.config, self.log = config, log or (lambda metrics, step: None)
        self.run = Path(config.resume or config.out)
        self.folder = folder
        self.changes: list[dict[str, Any]] = []
        """Settings changed by resumes: ``{"iteration", "field", "from", "to"}``, oldest first."""
        self.env_kwargs: dict[str, Any] = checked_env_kwargs(
            parse_bounded(config.env_kwargs, "--env-kwargs"), "--env-kwargs"
        )
        self.env_factory = env_factory
        self.env = env_factory() if env_factory is not None else make_env(config.env, **self.env_kwargs)
        box_bounds(self.env.action_space)
        check_step_api(config.env, self.env_kwargs, env_factory)
        self.spaces = Spaces.of(self.env)
        self.S, self.A = self.env.observation_space.shape[0], self.env.action_space.shape[0]
        self.task = task_for(self.env)
        torch.manual_seed(config.seed)
        dynamics_config = config.dynamics
        if self.task.reward is None and not dynamics_config.learn_reward:
            raise ConfigError(
                f"{config.env}'s reward is not known to hybrid.tasks: keep --dynamics.learn-reward"
            )
        if self.task.termination is None and not dynamics_config.learn_termination:
            dynamics_config = dataclasses.replace(dynamics_config, learn_termination=True)
        self.dynamics_config = dynamics_config
        self.model = EnsembleDynamics(self.S, self.A, dynamics_config)
        low = torch.as_tensor(self.env.action_space.low)
        high = torch.as_tensor(self.env.action_space.high)
        self.policy = Policy(self.S, low, high, config.policy)
        self.critic = QEnsemble(self.S, low, high, config.critic) if config.use_critic else None
        """The critic of the current policy (``use_critic``), trained with the policy."""
        self.value: ValueEnsemble | PolicyValue | None = (
            PolicyValue(self.critic, self.policy)
            if self.critic is not None
            else ValueEnsemble(self.S, config.value)
            if config.use_value
            else None
        )
        """What the planners, the agent and the gate read as the value: the critic's
        ``Q(s, pi(s))``, the value of the data (``use_value``), or none."""
        self.gate_fit: GateFit | None = None
        """The combined and learned gates' fit of the last round (:meth:`_fit_gate`)."""
        needs = {"policy_disagreement": config.policy.heads > 1, "value_disagreement": self.value is not None}
        self.round_signals = tuple(name for name in SIGNALS if needs.get(name, True))
        """The signals every round scores (the combined gate's scales come from them)."""
        self.feature_signals = feature_signals(config.policy.heads > 1, self.value is not None)
        """The signals the learned gate reads."""

    # -- the loop -----------------------------------------------------------------------------

    def train(self) -> TrainResult:
        """Run (or resume) every iteration, then evaluate; holds the run folder throughout
        (:class:`~hybrid.training.run_folder.RunFolder`). The result is not written: call
        :meth:`TrainResult.save` (``hybrid-train`` prints the table first)."""
        set_threads(self.config.threads)
        if self.folder is not None and self.folder.held:
            return self._train(self.folder)
        mode = "resume" if self.config.resume else "overwrite" if self.config.overwrite else "new"
        with RunFolder(self.run, mode) as folder:
            return self._train(folder)

    def _train(self, folder: RunFolder) -> TrainResult:
        config = self.config
        state = self._resume() if config.resume else None  # every check before the first write
        folder.start()
        folder.ownership.write("config.json", json.dumps(to_dict(config), indent=1))
        total = config.seed_steps + config.iterations * config.steps_per_iteration
        bar = tqdm(total=total, desc="hybrid-train", disable=not config.progress)
        if state is None:
            buffer = self._collect_random()
            state = RunState(
                buffer,
                Labels(np.zeros((0, self.S), np.float32), np.zeros((0, self.A), np.float32)),
                np.zeros(0),
                None,
                0,
                1,
            )
            metrics = {**self._fit_dynamics(state, -1), **self._fit_value(state, -1)}
            if self.critic is not None:  # the critic learns from the seed steps, as SAC's does
                metrics.update(self._fit_policy(state, -1, len(buffer)))
            self.log(metrics, len(buffer))
        bar.update(len(state.buffer))
        while state.iteration < config.iterations:
            self._iterate(state, bar)
        if state.calibration_steps == 0 and config.calibration_episodes and config.gate != "random":
            bar.set_description(f"hybrid-train: calibrating on {config.calibration_episodes} episodes")
            self._calibrate(state)
            self._save(state, suffix="_calibrated")
        agent = self._agent(self._gate(state), state.iteration)
        if config.eval_episodes:
            bar.set_description(f"hybrid-train: evaluating 3 agents on {config.eval_episodes} episodes")
        evaluations = self._evaluate(state) if config.eval_episodes else {}
        bar.close()
        return TrainResult(self.run, agent, state.env_steps, evaluations)

    def _calibrate(self, state: RunState) -> None:
        """The final threshold: a quantile of the gate's scores along policy-only episodes (in
        lockstep, under the env-fault rule of :func:`~hybrid.episodes.evaluate`)."""
        signal = self.config.gate
        agent = self._agent(NeverPlan(), state.iteration)
        seed = self.config.seed * 1_000_003 + 500_000
        report = self._episodes(
            agent, self.config.calibration_episodes, seed, signals=(signal,), calibrating=True
        )
        assert report.trace is not None
        state.calibration_steps += report.steps
        state.scores = np.asarray(report.trace[f"score_{signal}"], dtype=np.float64)
        state.threshold = calibrate(state.scores, self.config.target_plan_rate)
        if self.config.hybrid_calibration_rounds:
            self._calibrate_on_the_hybrid(state)
        self.log({"gate/threshold": state.threshold}, state.env_steps)

    def _episodes(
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
        )

    def _calibrate_on_the_hybrid(self, state: RunState) -> None:
        """Bisect the threshold on the hybrid's own episodes (``hybrid_calibration_rounds``):
        the final threshold is the lowest tried at which the hybrid planned on at most
        ``target_plan_rate`` of its steps (else the highest tried, doubled)."""
        config = self.config
        assert state.threshold is not None
        threshold, too_low, enough = state.threshold, 0.0, None
        seed = config.seed * 1_000_003 + 600_000
        for round_ in range(config.hybrid_calibration_rounds):
            agent = self._agent(
                make_gate(config.gate, threshold=threshold, fit=self.gate_fit), state.iteration
            )
            report = self._episodes(
                agent, 1, seed + round_, max_steps=config.hybrid_calibration_steps, calibrating=True
            )
            state.calibration_steps += report.steps
            share = report.planner_share
            self.log(
                {"gate/hybrid_calibration_share": share, "gate/hybrid_calibration_threshold": threshold},
                state.env_steps,
            )
            if share <= config.target_plan_rate:
                enough = threshold if enough is None else min(enough, threshold)
            else:
                too_low = max(too_low, threshold)
            if enough is None:
                threshold = 2.0 * max(threshold, 1e-12)
            else:
                threshold = math.sqrt(too_low * enough) if too_low > 0.0 else enough / 2.0
        state.threshold = enough if enough is not None else threshold

    def _iterate(self, state: RunState, bar: tqdm) -> None:
        i = state.iteration
        config = self.config
        gate = (
            AlwaysPlan()
            if i < config.always_plan_iterations or state.threshold is None
            else self._gate(state)
        )
        agent = self._agent(gate, i)
        transitions, labels, round_scores, metrics = self._act(agent, state, bar)
        state.buffer = state.buffer + transitions
        state.labels = state.labels + labels
        metrics.update(self._fit_dynamics(state, i))
        metrics.update(self._fit_value(state, i))
        if self._relabels(i):
            state.labels, metrics["policy/relabel_ms"] = self._reanalyse(state.labels, i + 1)
        metrics.update(self._fit_policy(state, i, len(transitions)))
        metrics.update(self._fit_gate(state, round_scores, i))
        scores = self._gate_scores(round_scores)
        state.scores = scores
        metrics["gate/score_mean"] = float(np.mean(scores)) if len(scores) else float("nan")
        state.threshold = calibrate(scores, config.target_plan_rate) if len(scores) else None
        metrics["gate/threshold"] = state.threshold if state.threshold is not None else float("nan")
        state.iteration = i + 1
        self._save(state)
        self.log(metrics, len(state.buffer))

    def _act(
        self, agent: HybridAgent, state: RunState, bar: tqdm
    ) -> tuple[Transitions, Labels, dict[str, np.ndarray], dict]:
        """One round of ``steps_per_iteration`` steps; the states ``labels`` picks get a planner label.
        Returns the transitions, the labels, the round's scores (each of :attr:`round_signals`,
        the learned gate's ``features`` rows and the acting gate's ``decided``) and metrics."""
        rows: list[tuple] = []
        label_obs, label_actions, planned, planner_ms, returns = [], [], 0, [], []
        scorers = {name: make_gate(name, threshold=0.0) for name in self.round_signals}
        scores: dict[str, list] = {name: [] for name in (*scorers, "features", "decided")}
        obs, episode_return = self._reset(state), 0.0
        agent.reset()
        faults = self._env_faults()
        labelled = self._labelled_steps(state.iteration)
        unlabelled: list[np.ndarray] = []
        noise = np.random.default_rng([self.config.seed, state.iteration, 13])
        for step in range(self.config.steps_per_iteration):
            choice = agent.choose(obs, label=bool(labelled[step]))
            assert choice.proposal is not None
            for name, scorer in scorers.items():
                scores[name].append(scorer.decide(choice.proposal).score)
            scores["features"].append(signal_features(choice.proposal, self.feature_signals).numpy())
            scores["decided"].append(choice.score)
            planned += choice.source != "policy"
            planner_ms.append(choice.planner_ms)
            if choice.plan is not None and choice.plan.ok:
                label_obs.append(obs)
                label_actions.append(choice.plan.actions[0].detach().cpu().float().numpy())
            elif choice.plan is None and self.config.labels == "batched":
                unlabelled.append(obs)
            action = self._explore(choice.action, noise)
            result = faults.step(self.env, action)
            if result is None:
                if rows:
                    rows[-1] = (*rows[-1][:5], True)  # the episode so far ends truncated
                bar.update(1)
                obs, episode_return = self._reset(state), 0.0
                agent.reset()
                continue
            next_obs, reward, terminated, truncated, learnable = result
            if learnable:
                rows.append((obs, action, next_obs, reward, terminated, truncated))
                episode_return += reward
            bar.update(1)
            if terminated or truncated:
                returns.append(episode_return)
                bar.set_postfix(ret=f"{episode_return:.1f}", plan=f"{planned / max(len(planner_ms), 1):.0%}")
                obs, episode_return = self._reset(state), 0.0
                agent.reset()
            else:
                obs = next_obs
        transitions = Transitions.from_steps(rows, self.S, self.A)  # the round ends the episode
        labels = Labels(
            np.array(label_obs, np.float32).reshape(-1, self.S),
            np.array(label_actions, np.float32).reshape(-1, self.A),
        )
        steps = len(planner_ms)
        metrics = {
            "rollout/planner_share": planned / steps,
            "planner/ms": float(np.mean(planner_ms)),
            "rollout/env_faults": float(faults.raised),
            "rollout/rejected_steps": float(faults.rejected),
        }
        if returns:  # a round shorter than an episode finishes none: no point, rather than NaN
            metrics["rollout/return_mean"] = float(np.mean(returns))
        if unlabelled:
            batched, metrics["policy/batched_label_ms"] = self._label(
                np.array(unlabelled, np.float32), state.iteration
            )
            labels = labels + batched
        metrics["policy/label_share"] = len(labels) / steps
        arrays = {name: np.array(values, dtype=np.float64) for name, values in scores.items()}
        return transitions, labels, arrays, metrics

    def _explore(self, action: np.ndarray, noise: np.random.Generator) -> np.ndarray:
        """``action (A,)`` plus Gaussian noise of ``exploration_noise`` half-ranges, clipped to the
        box (the action itself when the noise is 0)."""
        if self.config.exploration_noise == 0.0:
            return action
        space = self.env.action_space
        half = 0.5 * (space.high - space.low)
        noisy = action + self.config.exploration_noise * half * noise.standard_normal(len(action))
        return np.clip(noisy, space.low, space.high).astype(action.dtype)

    def _labelled_steps(self, iteration: int) -> np.ndarray:
        """``(steps_per_iteration,)`` bool: the steps of round ``iteration`` planned for a label
        whatever the gate decides (``labels``; the gate's own plans are labels too)."""
        config = self.config
        steps = config.steps_per_iteration
        if config.labels == "inline":
            return np.ones(steps, dtype=bool)
        if config.labels == "stride":
            return np.arange(steps) % config.label_stride == 0
        if config.labels == "gated":
            draws = np.random.default_rng([config.seed, iteration, 7]).random(steps)
            return draws < config.label_share
        return np.zeros(steps, dtype=bool)  # batched: labelled after the round

    def _fit_gate(
        self, state: RunState, round_scores: dict[str, np.ndarray], iteration: int
    ) -> dict[str, float]:
        """Fit the combined gate's scales to the round's scores and the learned gate to the
        labels' benefits under the freshly fitted models (:func:`~hybrid.gate_learning.fit_gate`)."""
        config = self.config
        fit = dataclasses.replace(
            config.learned_gate_fit, seed=self._stream(config.learned_gate_fit.seed, iteration + 1)
        )
        propose = proposal_policy(self.policy, self.model)
        self.gate_fit, metrics = fit_gate(
            self.model,
            self.task,
            self.value,
            propose,
            config.agent.imagination_horizon,
            state.labels.obs,
            state.labels.action,
            {name: round_scores[name] for name in self.round_signals},
            self.feature_signals,
            config.learned_gate,
            fit,
        )
        return metrics

    def _gate_scores(self, round_scores: dict[str, np.ndarray]) -> np.ndarray:
        """The configured gate's scores at the round's steps (what its threshold is calibrated
        on): a signal's own, the combined and learned gates' from the signals' scores and the
        features under the round's fit, the random gate's draws."""
        name, fit = self.config.gate, self.gate_fit
        if name in SIGNALS:
            return round_scores[name]
        if name == "combined" and fit is not None and fit.scales:
            return combined_scores(round_scores, fit.scales)
        if name == "learned" and fit is not None and fit.benefit is not None:
            with torch.no_grad():
                scores = fit.benefit.gate_score(torch.as_tensor(round_scores["features"]))
            return scores.double().cpu().numpy()
        if name in ("combined", "learned"):
            return np.zeros(0)  # nothing fitted yet: the next round plans always
        return round_scores["decided"]

    def _reset(self, state: RunState) -> np.ndarray:
        """Reset the env for a new episode, seeded by the run's seed and the episode count."""
        obs, _ = self.env.reset(seed=self.config.seed * 1_000_003 + state.episodes)
        state.episodes += 1
        return obs

    def _collect_random(self) -> Transitions:
        """``seed_steps`` uniformly random steps."""
        self.env.action_space.seed(self.config.seed)
        rows = []
        obs, _ = self.env.reset(seed=self.config.seed * 1_000_003)
        faults = self._env_faults()
        for _ in range(self.config.seed_steps):
            action = self.env.action_space.sample()
            result = faults.step(self.env, action)
            if result is None:
                if rows:
                    rows[-1] = (*rows[-1][:5], True)
                obs = self.env.reset()[0]
                continue
            next_obs, reward, terminated, truncated, learnable = result
            if learnable:
                rows.append((obs, action, next_obs, reward, terminated, truncated))
            obs = self.env.reset()[0] if terminated or truncated else next_obs
        return Transitions.from_steps(rows, self.S, self.A)

    def _env_faults(self) -> EnvFaults:
        """The env-fault rule for one loop over the env (a round, the seed steps, calibration)."""
        advice = (
            f"; finished rounds are saved in {self.run}: fix the env, then hybrid-train --resume {self.run}"
        )
        return EnvFaults(self.config.env, self.config.max_env_failures, advice)

    def _fit_dynamics(self, state: RunState, iteration: int) -> dict[str, float]:
        fit = dataclasses.replace(
            self.config.dynamics_fit, seed=self._stream(self.config.dynamics_fit.seed, iteration + 1)
        )
        metrics = self.model.fit(state.buffer, fit)
        return {k: v for k, v in metrics.items() if "/member_" not in k}

    def _relabels(self, iteration: int) -> bool:
        """Whether round ``iteration`` relabels its stored states (``reanalyse``) for the next
        round's planner."""
        config = self.config
        if config.reanalyse == "every_round":
            return True
        return (
            config.reanalyse == "on_value"
            and config.use_value
            and iteration + 1 == config.value_from_iteration
        )

    def _reanalyse(self, labels: Labels, iteration: int) -> tuple[Labels, float]:
        """Every label state's action from round ``iteration``'s planner (the freshly fitted
        model and value); a state whose plan failed keeps its old label. Returns the labels and
        ms per state."""
        actions, ok, milliseconds = self._plan_states(labels.obs, iteration)
        return Labels(labels.obs, np.where(ok[:, None], actions, labels.action)), milliseconds

    def _label(self, obs: np.ndarray, iteration: int) -> tuple[Labels, float]:
        """Labels of ``obs (N, S)`` from round ``iteration``'s planner (``labels="batched"``),
        the states whose plan failed left out; and ms per state."""
        actions, ok, milliseconds = self._plan_states(obs, iteration)
        return Labels(obs[ok], actions[ok]), milliseconds

    def _plan_states(self, obs: np.ndarray, iteration: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Round ``iteration``'s planner on every row of ``obs (N, S)``, ``label_batch`` states
        per cold-started ``plan_batch`` call, seeded by the current policy's proposals (and, for
        CEM, its sequences), as the acting agent's plans are:
        ``(first actions (N, A), plan ok (N,), ms per state)``."""
        planner = self._planner(iteration)
        propose = proposal_policy(self.policy, self.model)
        attach = getattr(planner, "attach_policy", None)
        if callable(attach):  # CEM's policy sequences: the policy that acted in the round
            attach(ActingPolicy(propose))
        if not hasattr(planner, "plan_batch"):
            raise ConfigError(
                f"--labels batched and --reanalyse need a planner with plan_batch; "
                f"{self.config.planner} has none"
            )
        actions, ok = np.zeros((len(obs), self.A), np.float32), np.zeros(len(obs), dtype=bool)
        start = time.perf_counter()
        batch = self.config.label_batch
        for first in range(0, len(obs), batch):
            rows = torch.as_tensor(obs[first : first + batch], dtype=torch.float64)
            planner.reset()
            proposals = imagine_batch(propose, self.model, rows, self.config.agent.imagination_horizon)
            for offset, plan in enumerate(planner.plan_batch(rows, proposals)):
                if plan.ok:
                    actions[first + offset] = plan.actions[0].detach().cpu().float().numpy()
                    ok[first + offset] = True
        return actions, ok, (time.perf_counter() - start) * 1e3 / max(len(obs), 1)

    def _fit_policy(self, state: RunState, iteration: int, new_steps: int) -> dict[str, float]:
        """Train the policy after round ``iteration`` (-1: the seed steps), which added
        ``new_steps`` transitions. With the critic: ``updates_per_step`` gradient steps per new
        step of the critic and the policy together (the policy ascends the critic at replay
        states and imitates the labels, :func:`~hybrid.models.critic.actor_critic_updates`).
        Else the labels are distilled into it; with the value of the data and ``value_weight``
        > 0 it also ascends the one-step model return ``r + gamma V(s')`` (model and value held
        fixed)."""
        if self.critic is not None:
            fit = dataclasses.replace(
                self.config.critic_fit, seed=self._stream(self.config.critic_fit.seed, iteration + 1)
            )
            updates = max(1, round(fit.updates_per_step * new_steps))
            labels = (state.labels.obs, state.labels.action)
            return actor_critic_updates(self.critic, self.policy, state.buffer.arrays(), labels, updates, fit)
        config = dataclasses.replace(
            self.config.policy_fit, seed=self._stream(self.config.policy_fit.seed, iteration)
        )
        if not isinstance(self.value, ValueEnsemble) or config.value_weight == 0.0:
            return self.policy.fit(state.labels.obs, state.labels.action, config)
        scorer = TrajectoryScorer(self.model, self.task, value=self.value)
        held = [p for p in (*self.model.parameters(), *self.value.parameters()) if p.requires_grad]
        for parameter in held:
            parameter.requires_grad_(False)
        try:
            return self.policy.fit(state.labels.obs, state.labels.action, config, scorer.action_values)
        finally:
            for parameter in held:
                parameter.requires_grad_(True)

    def _fit_value(self, state: RunState, iteration: int) -> dict[str, float]:
        """Refit the value of the data (warm start) on the whole buffer; ``{}`` without one
        (the critic trains with the policy, :meth:`_fit_policy`)."""
        if not isinstance(self.value, ValueEnsemble):
            return {}
        fit = dataclasses.replace(
            self.config.value_fit, seed=self._stream(self.config.value_fit.seed, iteration + 1)
        )
        return self.value.fit(state.buffer, fit)

    # -- parts --------------------------------------------------------------------------------

    def _stream(self, seed: int, offset: int) -> int:
        """The seed of a fitting or sampling stream in a round: its own ``seed`` offset by the
        round and by the run's ``--seed`` (``1_000_003`` apart per run seed), so that training
        seeds are independent replicates; run seed 0 keeps the streams of hybrid < 0.7."""
        return offset_seed(seed, self.config.seed * 1_000_003 + offset)

    def _sampling(self, iteration: int) -> SamplingConfig:
        """The sampling settings of ``iteration``: its seed offset by the iteration."""
        return dataclasses.replace(
            self.config.sampling, seed=self._stream(self.config.sampling.seed, iteration)
        )

    def _planner(self, iteration: int) -> Planner:
        """Round ``iteration``'s planner (``iteration == iterations``: the final agent's), with
        the terminal value from round ``value_from_iteration`` on."""
        planning_value = min(self.config.value_from_iteration, self.config.iterations) <= iteration
        return make_planner(
            self.config.planner,
            self.model,
            self.task,
            self.env.action_space,
            self._sampling(iteration),
            self.config.qp,
            self.value if planning_value else None,
        )

    def _gate(self, state: RunState) -> Gate:
        config = self.config
        if config.gate == "random":
            return make_gate(
                "random", rate=config.target_plan_rate, seed=offset_seed(config.seed, state.iteration)
            )
        return make_gate(
            config.gate, threshold=state.threshold, budget=self._budget(state), fit=self.gate_fit
        )

    def _budget(self, state: RunState) -> Budget | None:
        """The planning budget of the gate (``budget``), seeded by the round."""
        if not self.config.budget:
            return None
        return Budget(self.config.target_plan_rate, seed=offset_seed(self.config.seed, state.iteration))

    def _agent(self, gate, iteration: int) -> HybridAgent:
        return HybridAgent(
            self.policy,
            self.model,
            self._planner(iteration),
            gate,
            self.env.action_space,
            self.config.agent,
            self.value,
            self.gate_fit,
        )

    def _evaluate(self, state: RunState) -> dict[str, EvalReport]:
        config = self.config
        agents = {
            "policy alone": self._agent(NeverPlan(), state.iteration),
            "planner always": self._agent(AlwaysPlan(), state.iteration),
            "hybrid": self._agent(self._gate(state), state.iteration),
        }
        results = {}
        for name, agent in agents.items():
            results[name] = self._episodes(agent, config.eval_episodes, config.eval_seed)
            self.log(results[name].metrics(f"eval/{name.replace(' ', '_')}"), len(state.buffer))
        return results

    # -- checkpoints --------------------------------------------------------------------------

    def _record(self, state: RunState) -> RunRecord:
        config = self.config
        return RunRecord(
            kind="run",
            env_id=config.env,
            env_kwargs=self.env_kwargs,
            spaces=self.spaces,
            dynamics=self.dynamics_config,
            policy=config.policy,
            planner=PlannerRecord(config.planner, self._sampling(state.iteration), config.qp),
            gate=dataclasses.replace(
                fit_record(self.gate_fit),
                name=config.gate if state.threshold is not None or config.gate == "random" else "always",
                threshold=state.threshold,
                rate=config.target_plan_rate if config.gate == "random" else None,
                seed=config.seed,
                target_rate=config.target_plan_rate,
                budget=self._budget(state) if state.threshold is not None else None,
            ),
            agent=config.agent,
            value=config.value if isinstance(self.value, ValueEnsemble) else None,
            critic=config.critic if self.critic is not None else None,
            calibration_scores=tuple(float(s) for s in state.scores),
            threads=torch.get_num_threads(),
            versions=package_versions(),
            train=to_dict(config),
            counters=Counters(state.iteration, state.episodes, state.calibration_steps, state.env_steps),
            preset={"name": config.preset, "overrides": preset_row(config.preset)},
            changes=tuple(self.changes),
        )

    def _save(self, state: RunState, suffix: str = "") -> None:
        write_checkpoint(
            self.run,
            f"iteration_{state.iteration:04d}{suffix}",
            self._record(state).to_json(),
            {
                "dynamics": self.model.state_dict(),
                "policy": self.policy.state_dict(),
                **({"value": self.value.state_dict()} if isinstance(self.value, ValueEnsemble) else {}),
                **({"critic": self.critic.state_dict()} if self.critic is not None else {}),
                **gate_tensors(self.gate_fit),
            },
            {
                "buffer": state.buffer.arrays(),
                "labels": {"obs": state.labels.obs, "action": state.labels.action},
                "scores": {"scores": state.scores},
            },
            keep=self.config.keep_checkpoints,
        )

    def _resume(self) -> RunState:
        """The state of the newest checkpoint of the run being resumed (``run_state.resumed_state``)."""
        modules: dict[str, torch.nn.Module] = {"dynamics": self.model, "policy": self.policy}
        if isinstance(self.value, ValueEnsemble):
            modules["value"] = self.value
        if self.critic is not None:
            modules["critic"] = self.critic
        state, self.changes, self.gate_fit = resumed_state(
            self.run, self.config, self.spaces, modules, self.dynamics_config.device
        )
        return state
