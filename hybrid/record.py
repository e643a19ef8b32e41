"""The run record: what a checkpoint's ``record.json`` holds, as one typed object.

It is written in one place (:meth:`RunRecord.to_json`, by training for every checkpoint of a
run and by :meth:`~hybrid.agent.HybridAgent.save` for one agent) and read in one place
(:func:`read_record`, by :meth:`~hybrid.agent.HybridAgent.from_checkpoint`, the resume, the
sweep and the CLIs). A record is untrusted input: :func:`read_record` checks every field for
type and limits (``hybrid.configs.from_dict``) before anything is built from it, and
:func:`make_env` makes the env without importing anything the record names.

Format versions (``hybrid.checkpoint.FORMAT_VERSION``, in the manifest and the record):

1. hybrid <= 0.2.0: training runs only. No ``kind``; a run from before the learned value has
   no ``train.use_value`` (it trained without one).
2. ``kind`` says what wrote the record: ``"run"`` (training: ``train``, ``counters``,
   ``preset`` and ``changes`` are set) or ``"agent"`` (:meth:`HybridAgent.save`: they are
   not). Version 1 records are migrated on read (:func:`migrate`); the files are not rewritten.

Fields added within a version keep what the older records meant (:func:`migrate`): sampling
settings without the iCEM fields are plain CEM; a planning budget without a ``controller`` is
the proportional one it was written with; a training config's ``env_kwargs`` written as JSON
text (before 0.9) is read as the object it holds; a record without ``constraints`` (before 0.12)
is of an agent under none. A field retired since is dropped on read: the QP
planner's ``regularization_growth`` (before 0.10, when each SQP iteration had its own line
search).
"""

from __future__ import annotations

import dataclasses
import math
import platform
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import gymnasium as gym
import numpy as np
import proxsuite
import torch

from hybrid.checkpoint import Checkpoint, read_checkpoint
from hybrid.configs import AgentConfig, from_dict, to_dict
from hybrid.constraints import Constraints, Objective, constraints_from_record
from hybrid.core import Actor, DynamicsModel, Gate, Planner, ValueFunction
from hybrid.errors import CheckpointCorruptError, CheckpointIncompatibleError, ConfigError
from hybrid.gates import (
    FEATURE_SIGNALS,
    SIGNALS,
    AlwaysPlan,
    Budget,
    BudgetedGate,
    CombinedGate,
    GateFit,
    LearnedGate,
    NeverPlan,
    RandomGate,
    signal_names,
)
from hybrid.json_limits import parse_bounded
from hybrid.models.benefit import MAX_FEATURES, BenefitConfig, BenefitModel
from hybrid.models.critic import CriticConfig, PolicyValue
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.limits import check_count, check_seed
from hybrid.models.policy import Policy, PolicyConfig
from hybrid.models.value import ValueConfig, ValueEnsemble
from hybrid.planners import PLAIN_CEM, PLANNERS, QPPlannerConfig, SamplingConfig


class SavedAgent(Protocol):
    """What :func:`agent_checkpoint` reads of an agent (a :class:`~hybrid.agent.HybridAgent`)."""

    model: DynamicsModel
    policy: Policy | Actor
    value: ValueFunction | None
    planner: Planner | None
    gate: Gate
    gate_fit: GateFit | None
    action_space: gym.spaces.Box
    config: AgentConfig
    constraints: Constraints | None
    constraint_objective: Objective


JSONScalar = bool | int | float | str | None
"""A value of ``env_kwargs``: nothing that could name code or grow without bound."""

MAX_CALIBRATION_SCORES = 200_000
"""Most gate scores a record may store (one per step of the calibration episodes: 2,000 for
two 1,000-step episodes; the JSON element limit, ``hybrid.json_limits``, sits above it)."""
MAX_SPACE_SIZE = 100_000
"""Most entries an observation or action space may have (its bounds are two lists of this
length in the record, within the JSON element limit of ``hybrid.json_limits``)."""


@dataclass(frozen=True)
class BoxRecord:
    """A ``gymnasium.spaces.Box``: shape, flattened bounds, dtype name."""

    shape: tuple[int, ...]
    low: tuple[float, ...] = field(metadata={"max_length": MAX_SPACE_SIZE})
    high: tuple[float, ...] = field(metadata={"max_length": MAX_SPACE_SIZE})
    dtype: str

    def __post_init__(self) -> None:
        size = math.prod(self.shape) if all(d >= 0 for d in self.shape) else -1
        if not (0 < size <= MAX_SPACE_SIZE and len(self.shape) <= 8):
            raise ConfigError(
                f"a space's shape must be 1 to 8 positive sizes of at most {MAX_SPACE_SIZE} entries"
            )
        if not (len(self.low) == len(self.high) == size):
            raise ConfigError(f"a space of shape {self.shape} needs {size} low and high bounds")
        if not all(low <= high for low, high in zip(self.low, self.high, strict=True)):
            raise ConfigError("a space's low bounds must be <= its high bounds (and not NaN)")

    @classmethod
    def of(cls, space: gym.Space) -> BoxRecord:
        """The record of ``space``; :class:`ConfigError` unless it is a Box."""
        if not isinstance(space, gym.spaces.Box):
            raise ConfigError(f"hybrid needs Box spaces, got {type(space).__name__}")
        return cls(
            tuple(int(d) for d in space.shape),
            tuple(float(v) for v in np.asarray(space.low).reshape(-1)),
            tuple(float(v) for v in np.asarray(space.high).reshape(-1)),
            str(space.dtype),
        )


@dataclass(frozen=True)
class Spaces:
    """An env's observation and action spaces."""

    observation: BoxRecord
    action: BoxRecord

    @classmethod
    def of(cls, env: gym.Env) -> Spaces:
        return cls(BoxRecord.of(env.observation_space), BoxRecord.of(env.action_space))


@dataclass(frozen=True)
class PlannerRecord:
    """The planner by name (:func:`hybrid.planners.planner_names`), with both built-in
    planners' settings (the ones it does not read are their defaults)."""

    name: str
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    qp: QPPlannerConfig = field(default_factory=QPPlannerConfig)

    def __post_init__(self) -> None:
        _check_name("planner", self.name)


@dataclass(frozen=True)
class GateRecord:
    """The gate by name (:func:`hybrid.gates.gate_names`); ``threshold`` is the calibrated one."""

    name: str
    threshold: float | None = None
    rate: float | None = None
    seed: int = 0
    target_rate: float | None = None
    budget: Budget | None = None
    """The planning budget of a :class:`~hybrid.gates.BudgetedGate` around the signal ``name``."""
    scales: dict[str, float] = field(default_factory=dict)
    """The combined gate's signal scales (:attr:`hybrid.gates.GateFit.scales`)."""
    benefit: BenefitRecord | None = None
    """The learned gate's network (its weights are ``gate.safetensors``), or none."""

    def __post_init__(self) -> None:
        _check_name("gate", self.name)
        check_seed("GateRecord", "seed", self.seed)
        GateFit(self.scales, benefit_signals=self.benefit.signals if self.benefit else ())  # checks


@dataclass(frozen=True)
class BenefitRecord:
    """The learned gate's :class:`~hybrid.models.benefit.BenefitModel`: architecture, inputs and
    the signals it reads."""

    config: BenefitConfig
    feature_size: int
    signals: tuple[str, ...]

    def __post_init__(self) -> None:
        check_count("BenefitRecord", "feature_size", self.feature_size, MAX_FEATURES)
        if self.feature_size <= len(self.signals):
            raise ConfigError(
                f"a learned gate over {self.signals} needs more than {len(self.signals)} features"
            )


def _check_name(what: str, name: str) -> None:
    """A registry name read from a record: short (it goes into error messages)."""
    if not 0 < len(name) <= 64:
        raise ConfigError(f"a {what} name must have 1 to 64 characters, got {len(name)}")


@dataclass(frozen=True)
class Counters:
    """How far a training run got."""

    iteration: int = 0
    episodes: int = 0
    calibration_steps: int = 0
    env_steps: int = 0

    def __post_init__(self) -> None:
        if min(self.iteration, self.episodes, self.calibration_steps, self.env_steps) < 0:
            raise ConfigError("counters must be >= 0")


@dataclass(frozen=True)
class RunRecord:
    """A checkpoint's record (format version 2; see the module docstring)."""

    kind: Literal["run", "agent"]
    """``"run"``: written by training; ``"agent"``: by :meth:`HybridAgent.save`."""
    env_id: str
    """The gymnasium id the agent acts in."""
    spaces: Spaces
    dynamics: EnsembleConfig
    policy: PolicyConfig
    planner: PlannerRecord
    gate: GateRecord
    agent: AgentConfig = field(default_factory=AgentConfig)
    env_kwargs: dict[str, JSONScalar] = field(default_factory=dict)
    """Keyword arguments of ``gym.make``, reapplied when the agent is loaded."""
    value: ValueConfig | None = None
    """The learned value's architecture (its weights are ``value.safetensors``), or none."""
    critic: CriticConfig | None = None
    """The critic's architecture (its weights, online and target, are ``critic.safetensors``;
    the agent's value is then ``Q(s, pi(s))``), or none. At most one of ``value`` and ``critic``."""
    calibration_scores: tuple[float, ...] = field(default=(), metadata={"max_length": MAX_CALIBRATION_SCORES})
    """The gate scores the threshold was calibrated on (``target_rate`` recalibrates on them)."""
    threads: int | None = None
    """torch threads of the process that wrote it."""
    versions: dict[str, str] = field(default_factory=dict)
    """Package versions of the process that wrote it."""
    train: dict[str, object] | None = None
    """A run's ``hybrid.training.TrainConfig`` as a dict (read and checked by ``training``)."""
    counters: Counters | None = None
    """A run's counters."""
    preset: dict[str, object] | None = None
    """A run's preset: its name and the overrides it applied."""
    changes: tuple[dict[str, object], ...] = ()
    """A run's settings changed on resume: ``{iteration, field, from, to}`` each."""
    constraints: dict[str, object] | None = None
    """The constraint set the agent acts under (:meth:`~hybrid.constraints.Constraints.to_record`
    and its ``objective``), or none: a loaded agent is constrained again
    (:func:`stored_constraints` reads it as untrusted input)."""

    def __post_init__(self) -> None:
        if not self.env_id or len(self.env_id) > 200:
            raise ConfigError(
                f"env_id must be a non-empty string of at most 200 characters, got {self.env_id!r}"
            )
        checked_env_kwargs(self.env_kwargs, "env_kwargs")
        numbers = [self.gate.threshold, self.gate.rate, self.gate.target_rate]
        if not all(x is None or math.isfinite(x) for x in [*numbers, *self.calibration_scores]):
            raise ConfigError("the gate's threshold, rate and calibration scores must be finite")
        if len(self.calibration_scores) > MAX_CALIBRATION_SCORES:
            raise ConfigError(f"calibration_scores holds more than {MAX_CALIBRATION_SCORES} entries")
        if self.value is not None and self.critic is not None:
            raise ConfigError("a record holds a value or a critic, not both")
        if self.kind == "run" and (self.train is None or self.counters is None):
            raise ConfigError("a run's record needs its train settings and counters")

    def check_gate_inputs(self, where: str) -> None:
        """:class:`~hybrid.errors.CheckpointCorruptError` (at ``where``) unless the gate reads
        only what the agent gives (checked once the spaces are known to be the env's): a
        learned gate's stored signals are signals the agent has, in the one order its features
        are built in, and its feature size is theirs plus the state and the action (else it
        would raise on every act, or, with two signals swapped, be silently wrong); a value or
        heads gate needs the value or the heads."""
        try:
            self._check_gate_inputs()
        except ConfigError as error:
            raise CheckpointCorruptError(f"{where}/record.json: {error}") from error

    def _check_gate_inputs(self) -> None:
        has = {
            "policy_disagreement": self.policy.heads > 1,
            "value_disagreement": self.value is not None or self.critic is not None,
        }
        if not has.get(self.gate.name, True):
            raise ConfigError(
                f"the gate {self.gate.name!r} reads what this agent does not have (no value, or "
                "one policy head)"
            )
        benefit = self.gate.benefit
        if benefit is None:
            return
        canonical = tuple(name for name in FEATURE_SIGNALS if name in benefit.signals)
        if benefit.signals != canonical or len(set(benefit.signals)) != len(benefit.signals):
            raise ConfigError(
                f"the learned gate's signals {benefit.signals} are not in the order its features are built "
                f"in ({', '.join(FEATURE_SIGNALS)}), or repeat one: its weights would read them wrong"
            )
        missing = [name for name in benefit.signals if not has.get(name, True)]
        if missing:
            raise ConfigError(f"the learned gate reads {missing}, which this agent does not have")
        size = (
            len(benefit.signals)
            + math.prod(self.spaces.observation.shape)
            + math.prod(self.spaces.action.shape)
        )
        if benefit.feature_size != size:
            raise ConfigError(
                f"the learned gate reads {benefit.feature_size} features, but its {len(benefit.signals)} "
                f"signals, the state and the action give {size}"
            )

    def to_json(self) -> dict[str, Any]:
        """The record as JSON-safe nested dicts (what ``record.json`` holds)."""
        return to_dict(self)


def migrate(record: dict[str, Any], version: int) -> dict[str, Any]:
    """A record of format ``version`` as a version 2 record (module docstring); sampling
    settings without the iCEM fields keep the plain CEM they were written for (:data:`PLAIN_CEM`),
    a budget without a controller the proportional one; the QP settings lose the retired
    ``regularization_growth``."""
    record = {key: value for key, value in record.items() if key != "format_version"}
    if version == 1:
        record["kind"] = "run"
        if isinstance(record.get("train"), dict):
            record["train"] = {"use_value": False, **record["train"]}
    for part in ("planner", "train"):
        settings = record.get(part)
        if isinstance(settings, dict) and isinstance(settings.get("sampling"), dict):
            record[part] = {**settings, "sampling": {**PLAIN_CEM, **settings["sampling"]}}
        settings = record.get(part)
        if isinstance(settings, dict) and isinstance(settings.get("qp"), dict):
            retired = {key: value for key, value in settings["qp"].items() if key != "regularization_growth"}
            record[part] = {**settings, "qp": retired}
    train = record.get("train")
    if isinstance(train, dict) and isinstance(train.get("env_kwargs"), str):
        record["train"] = {**train, "env_kwargs": parse_bounded(train["env_kwargs"], "train.env_kwargs")}
    gate = record.get("gate")
    if isinstance(gate, dict) and isinstance(gate.get("budget"), dict):
        record["gate"] = {**gate, "budget": {"controller": "proportional", **gate["budget"]}}
    return record


def constraints_record(constraints: Constraints | None, objective: Objective) -> dict[str, object] | None:
    """What :attr:`RunRecord.constraints` holds for an agent under ``constraints`` with the
    planner's ``objective`` (``None``: none); :class:`ConfigError` for a set with state
    functions, which no record can hold."""
    return None if constraints is None else {**constraints.to_record(), "objective": objective}


def stored_constraints(
    data: dict[str, object], observation_size: int, action_size: int
) -> tuple[Constraints, Objective]:
    """The constraint set and objective of :attr:`RunRecord.constraints`, checked field by field
    (:func:`~hybrid.constraints.constraints_from_record`); :class:`ConfigError` naming the field."""
    fields = dict(data)
    objective = fields.pop("objective", None)
    if objective not in ("planner", "filter"):
        raise ConfigError(f"constraints.objective must be 'planner' or 'filter', got {objective!r:.50}")
    return constraints_from_record(fields, observation_size, action_size), objective


def read_record(checkpoint: Checkpoint) -> RunRecord:
    """The checked :class:`RunRecord` of ``checkpoint``, migrated from its format version;
    :class:`~hybrid.errors.CheckpointCorruptError` naming the first bad or missing field."""
    where = f"checkpoint {checkpoint.directory}/record.json"
    data = migrate(checkpoint.record, checkpoint.format_version)
    try:
        return from_dict(RunRecord, data, "record")
    except ConfigError as error:
        raise CheckpointCorruptError(f"{where}: {error}") from error


def checked_env_id(env_id: str, where: str, trust_env_module: bool = False) -> str:
    """``env_id`` of a record, refused when it names a module for gymnasium to import
    (``module:EnvId``) unless ``trust_env_module``, or is not a registered id."""
    if ":" in env_id and not trust_env_module:
        raise CheckpointIncompatibleError(
            f"{where} names the env {env_id!r}, and gymnasium would import the module "
            f"{env_id.split(':', 1)[0]!r} to make it: code from a file hybrid did not write. Refused; "
            "if you trust that module, pass trust_env_module=True (hybrid-eval --trust-env-module)"
        )
    if ":" not in env_id and env_id not in gym.registry:
        raise CheckpointIncompatibleError(
            f"{where} was trained on {env_id!r}, which is not a registered gymnasium id here "
            "(register it, e.g. by importing the package that defines it, before loading)"
        )
    return env_id


MAX_EPISODE_STEPS = 10_000_000
"""The longest episode ``max_episode_steps`` may ask for (a TimeLimit that never ends is refused)."""


def checked_env_kwargs(kwargs: object, where: str) -> dict[str, Any]:
    """``env_kwargs`` read from a record or a flag: a JSON object of at most 64 finite numbers,
    short strings, booleans and nulls (nothing that could name code or grow without bound);
    ``max_episode_steps`` an integer in ``[1, 10^7]``. Else :class:`ConfigError` naming the key."""
    scalars = (bool, int, float, str, type(None))
    if not isinstance(kwargs, dict) or len(kwargs) > 64:
        raise ConfigError(
            f"{where}: env_kwargs must be a JSON object of at most 64 entries, got {kwargs!r:.200}"
        )
    for key, value in kwargs.items():
        if not (isinstance(key, str) and 0 < len(key) <= 100 and isinstance(value, scalars)):
            raise ConfigError(
                f"{where}: env_kwargs must map names to numbers, strings or booleans, got "
                f"{key!r:.100}: {value!r:.100}"
            )
        if isinstance(value, str) and len(value) >= 1000:
            raise ConfigError(
                f"{where}: env_kwargs {key!r} is a string of {len(value)} characters (at most 999)"
            )
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}: env_kwargs {key!r} is {value}: every number must be finite")
        if isinstance(value, int) and not isinstance(value, bool) and not -(2**63) <= value < 2**63:
            raise ConfigError(f"{where}: env_kwargs {key!r} is an integer outside [-2^63, 2^63)")
    steps = kwargs.get("max_episode_steps")
    if "max_episode_steps" in kwargs and (
        isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= MAX_EPISODE_STEPS
    ):
        raise ConfigError(
            f"{where}: max_episode_steps must be an integer in [1, {MAX_EPISODE_STEPS:,}], got {steps!r}"
        )
    return dict(kwargs)


def make_recorded_env(record: RunRecord, where: str, trust_env_module: bool = False) -> gym.Env:
    """The env of ``record``, made without importing anything the record names (see
    :func:`checked_env_id`) with its ``env_kwargs``; its spaces must be the recorded ones."""
    env_id = checked_env_id(record.env_id, where, trust_env_module)
    try:
        env = gym.make(env_id, **typing.cast(dict[str, Any], record.env_kwargs))
    except Exception as error:  # gymnasium raises many types for a bad id or kwargs
        raise CheckpointIncompatibleError(f"{where}: cannot make {env_id!r} here ({error})") from error
    found = Spaces.of(env)
    if found != record.spaces:
        differs = [
            name for name in ("observation", "action") if getattr(found, name) != getattr(record.spaces, name)
        ]
        raise CheckpointIncompatibleError(
            f"{where} is incompatible: the {' and '.join(differs)} space of {env_id!r} here is "
            f"{[getattr(found, name) for name in differs]}, the record's "
            f"{[getattr(record.spaces, name) for name in differs]}"
        )
    return env


def stored_env(path: str | Path, trust_env_module: bool = False) -> tuple[str, dict[str, Any]]:
    """``(env id, env kwargs)`` a checkpoint (or a run's newest) acts in, from its record
    alone, checked (:func:`checked_env_id`): safe for ``gym.make``."""
    checkpoint = read_checkpoint(path, parts=())
    record = read_record(checkpoint)
    env_id = checked_env_id(record.env_id, f"checkpoint {checkpoint.directory}", trust_env_module)
    return env_id, dict(record.env_kwargs)


def package_versions() -> dict[str, str]:
    """The versions a record stores: hybrid, its stack, Python."""
    import hybrid

    return {
        "hybrid": hybrid.__version__,
        "torch": torch.__version__,
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "proxsuite": getattr(proxsuite, "__version__", "unknown"),
        "python": platform.python_version(),
    }


def gate_record(gate: Gate, fit: GateFit | None = None) -> GateRecord:
    """The record of a gate of :mod:`hybrid.gates` (a random gate's stream restarts from its
    seed when rebuilt), with the run's ``fit`` for the combined and learned gates (the agent's
    :attr:`~hybrid.agent.HybridAgent.gate_fit`); :class:`ConfigError` for any other gate."""
    if isinstance(gate, BudgetedGate):
        inner = gate_record(gate.signal, fit)
        if inner.name not in signal_names():
            raise ConfigError(f"a BudgetedGate is saved around a signal's gate, not a {inner.name!r} gate")
        return dataclasses.replace(inner, budget=gate.budget)
    fitted = fit_record(fit)
    if isinstance(gate, CombinedGate | LearnedGate):
        name = "combined" if isinstance(gate, CombinedGate) else "learned"
        if fit is None or (
            gate.scales != fit.scales if isinstance(gate, CombinedGate) else gate.model is not fit.benefit
        ):
            raise ConfigError(f"a {name} gate is saved with the agent's gate_fit it was made from")
        return dataclasses.replace(fitted, name=name, threshold=float(gate.threshold))
    for name, kind in SIGNALS.items():
        if type(gate) is kind:
            return dataclasses.replace(fitted, name=name, threshold=float(gate.threshold))  # type: ignore[attr-defined]
    if isinstance(gate, RandomGate):
        return dataclasses.replace(fitted, name="random", rate=gate.rate, seed=gate.seed)
    if isinstance(gate, AlwaysPlan | NeverPlan):
        return dataclasses.replace(fitted, name="always" if isinstance(gate, AlwaysPlan) else "never")
    raise ConfigError(
        f"cannot save a {type(gate).__name__}: not a gate of hybrid.gates or of the signal registry "
        "(hybrid.gates.register_signal)"
    )


def fit_record(fit: GateFit | None) -> GateRecord:
    """A gate record (named ``never``, to be renamed) holding ``fit``'s scales and the learned
    gate's architecture."""
    if fit is None:
        return GateRecord("never")
    benefit = None
    if fit.benefit is not None:
        benefit = BenefitRecord(fit.benefit.config, fit.benefit.feature_size, fit.benefit_signals)
    return GateRecord("never", scales=dict(fit.scales), benefit=benefit)


def gate_tensors(fit: GateFit | None) -> dict[str, dict[str, torch.Tensor]]:
    """``{"gate": weights}`` of ``fit``'s learned gate, ``{}`` without one."""
    return {"gate": fit.benefit.state_dict()} if fit is not None and fit.benefit is not None else {}


def benefit_builder(record: GateRecord) -> Callable[[str], BenefitModel] | None:
    """``device -> BenefitModel`` of the record's learned gate (to load ``gate.safetensors``
    into), ``None`` without one."""
    benefit = record.benefit
    if benefit is None:
        return None
    return lambda on: BenefitModel(benefit.feature_size, dataclasses.replace(benefit.config, device=on))


def agent_checkpoint(
    agent: SavedAgent, env_id: str | None, env_kwargs: dict[str, Any]
) -> tuple[RunRecord, dict[str, dict[str, torch.Tensor]]]:
    """The ``"agent"`` record and the weights of ``agent`` (see :meth:`HybridAgent.save`)."""
    model, policy, value, planner = agent.model, agent.policy, agent.value, agent.planner
    if not isinstance(model, EnsembleDynamics):
        advice = (
            ": save the trained agent and pass adaptation= when loading it"
            if hasattr(model, "base") and isinstance(model.base, EnsembleDynamics)
            else ": needs an EnsembleDynamics"
        )
        raise ConfigError(f"cannot save an agent whose model is a {type(model).__name__}{advice}")
    if not isinstance(policy, Policy):
        raise ConfigError(f"cannot save an agent whose policy is a {type(policy).__name__}: needs a Policy")
    if value is not None and not isinstance(value, ValueEnsemble | PolicyValue):
        raise ConfigError(
            f"cannot save an agent whose value is a {type(value).__name__}: needs a ValueEnsemble "
            "or a PolicyValue"
        )
    if isinstance(value, PolicyValue) and value.policy is not policy:
        raise ConfigError("cannot save an agent whose PolicyValue is of another policy than the agent's")
    if planner is None:
        planned = PlannerRecord("cem")
    else:
        named = [name for name, entry in PLANNERS.items() if entry.built(planner)]
        if not named:
            raise ConfigError(
                f"cannot save a {type(planner).__name__}: not in the planner registry "
                "(hybrid.planners.register_planner)"
            )
        sampling, qp = PLANNERS[named[0]].settings(planner)
        planned = PlannerRecord(named[0], sampling, qp)
    if getattr(agent, "terminal_cost", None) is not None:
        raise ConfigError(
            "cannot save an agent with a terminal cost given at run time (set_terminal_cost): it is "
            "not stored; set_terminal_cost(None), save, and set it again on the loaded agent"
        )
    if planner is not None and getattr(getattr(planner, "scorer", None), "value", value) is not value:
        raise ConfigError(
            "cannot save an agent whose planner plans without the agent's value (or with another): "
            "a loaded agent's planner plans with the saved value"
        )
    task = getattr(getattr(planner, "scorer", None), "task", None)
    env_id = env_id or (task.env_id if task is not None else None)
    if env_id is None:
        raise ConfigError(
            "the agent does not say its env (no planner, or one without scorer.task): pass "
            "save(..., env_id=...)"
        )
    env_kwargs = checked_env_kwargs(env_kwargs, "save")
    try:
        env = gym.make(env_id, **env_kwargs)
    except Exception as error:  # gymnasium raises many types for a bad id or kwargs
        raise ConfigError(f"save: cannot make {env_id!r} ({error}); pass the agent's env_id") from error
    spaces = Spaces.of(env)
    env.close()
    observation_size = math.prod(spaces.observation.shape)
    if BoxRecord.of(agent.action_space) != spaces.action or observation_size != model.observation_size:
        raise ConfigError(f"the agent's spaces are not those of {env_id!r}: pass the agent's env_id")
    record = RunRecord(
        kind="agent",
        env_id=env_id,
        spaces=spaces,
        dynamics=model.config,
        policy=policy.config,
        planner=planned,
        gate=gate_record(agent.gate, agent.gate_fit),
        agent=agent.config,
        env_kwargs=env_kwargs,
        value=value.config if isinstance(value, ValueEnsemble) else None,
        critic=value.critic.config if isinstance(value, PolicyValue) else None,
        threads=torch.get_num_threads(),
        versions=package_versions(),
        constraints=constraints_record(agent.constraints, agent.constraint_objective),
    )
    tensors = {"dynamics": model.state_dict(), "policy": policy.state_dict(), **gate_tensors(agent.gate_fit)}
    if isinstance(value, ValueEnsemble):
        tensors["value"] = value.state_dict()
    if isinstance(value, PolicyValue):
        tensors["critic"] = value.critic.state_dict()
    return record, tensors
