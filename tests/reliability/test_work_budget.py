"""Rows 47-52: a record's cost is bounded before it is paid. The product of its settings is held
to a work budget per plan, its JSON is parsed within limits, weights load only in the dtype
written, a learned gate's metadata must agree with what it reads, every integer is range-checked,
and env kwargs are finite and accepted by the env before anything runs."""

from __future__ import annotations

import json
import math
import re
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

import hybrid.json_limits
from hybrid.agent import HybridAgent
from hybrid.errors import CheckpointCorruptError, ConfigError, HybridError
from hybrid.json_limits import JsonLimits
from hybrid.models.dynamics import EnsembleConfig, EnsembleDynamics
from hybrid.models.limits import MAX_PLAN_ROWS
from hybrid.planners import PLAIN_CEM, CEMPlanner, QPPlanner, QPPlannerConfig, SamplingConfig
from hybrid.record import MAX_CALIBRATION_SCORES
from hybrid.training import cli
from tests.reliability.test_untrusted_checkpoints import copied, rehash, with_record
from tests.tree import tree_state

pytestmark = pytest.mark.timeout(120)


def loaded_or_refused(directory: Path, match: str) -> None:
    with pytest.raises(CheckpointCorruptError, match=match):
        HybridAgent.from_checkpoint(directory)


@pytest.mark.reliability(47)
@pytest.mark.parametrize(
    ("part", "settings", "match"),
    [
        (
            "sampling",
            {"horizon": 1000, "population": 100_000, "elites": 10, "iterations": 1000},
            "work budget",
        ),
        ("sampling", {"horizon": 1000, "population": 2000, "elites": 10, "iterations": 1}, "work budget"),
        ("qp", {"horizon": 1000, "sqp_iterations": 1000}, "work budget"),
        (
            "qp",
            {"settings": {"max_iter": 10**9, "max_iter_in": 10**9}},
            r"max_iter must be an integer in \[1, ",
        ),
        ("qp", {"settings": {"max_iter": 100_000, "max_iter_in": 100_000}}, "work budget"),
        ("qp", {"step_sizes": [0.5] * 200_000}, "step_sizes holds 200,000 entries, at most 4,096"),
        ("qp", {"step_sizes": [0.5] * 17}, "step_sizes must be 1 to 16 values"),
    ],
    ids=[
        "cem_product",
        "cem_horizon_population",
        "qp_sqp_horizon",
        "qp_solver_caps",
        "qp_solver_product",
        "qp_steps_list",
        "qp_steps",
    ],
)
def test_settings_each_within_limits_whose_product_is_huge_are_refused_on_load(
    trained, tmp_path, part, settings, match
) -> None:
    def change(record: dict) -> None:
        for key, value in settings.items():
            if isinstance(value, dict):
                record["planner"][part][key].update(value)
            else:
                record["planner"][part][key] = value
        record["planner"]["name"] = "qp" if part == "qp" else "cem"

    loaded_or_refused(with_record(copied(trained.run, tmp_path), change), match)


@pytest.mark.reliability(47)
def test_the_work_budget_bounds_the_rows_a_plan_really_spends(trained) -> None:
    """The budget is checked on an upper bound of a plan's work: a real plan of each planner
    spends at most that bound (counted by hand in tests/test_icem.py)."""
    agent = trained.agent
    model, task = agent.model, agent.planner.scorer.task
    obs = torch.zeros(model.observation_size)
    for propagation in ("split", "all"):
        config = SamplingConfig(horizon=7, population=30, elites=4, iterations=3, propagation=propagation)
        planner = CEMPlanner(model, task, agent.action_space, config)
        bound = config.sequence_steps() * (model.ensemble_size if propagation == "all" else 1)
        assert 0 < planner.plan(obs).model_rows <= bound <= MAX_PLAN_ROWS
    qp = QPPlanner(model, task, agent.action_space, QPPlannerConfig(horizon=6, sqp_iterations=2))
    S, A, E = model.observation_size, model.action_size, model.ensemble_size
    assert 0 < qp.plan(obs).model_rows <= 2 * 6 * E * (1 + S + (2 + S + A) + 3 + 1)
    with pytest.raises(ConfigError, match="work budget"):
        CEMPlanner(
            model,
            task,
            agent.action_space,
            SamplingConfig(horizon=1000, population=400, elites=40, propagation="all"),
        )
    wide = EnsembleDynamics(
        model.observation_size, model.action_size, EnsembleConfig(hidden_size=1024, hidden_layers=4)
    )
    plain = SamplingConfig(population=600, elites=40, iterations=5, **PLAIN_CEM)  # 48,600 rows
    CEMPlanner(model, task, agent.action_space, plain)
    with pytest.raises(ConfigError, match=r"model FLOP \(rows x 6,\d{3},\d{3} FLOP a row\)"):
        CEMPlanner(wide, task, agent.action_space, plain)


@pytest.mark.reliability(48)
def test_a_huge_list_under_the_byte_limit_is_refused_before_parsing(trained, tmp_path, monkeypatch) -> None:
    """The 60 MB junk list of the issue, at 10 MB (under the 16 MB record limit): refused from
    its commas, before ``json.loads`` runs, in memory of the order of the file itself."""
    checkpoint = copied(trained.run, tmp_path)
    record = (checkpoint / "record.json").read_bytes()
    junk = b"[" + b"0," * 5_000_000 + b"0]"
    (checkpoint / "record.json").write_bytes(record[:-2] + b', "junk": ' + junk + b"}")
    rehash(checkpoint)

    loads = json.loads

    def no_parse(data: bytes, **kwargs: object) -> object:
        assert len(data) < 1 << 20, "the record was parsed"
        return loads(data, **kwargs)  # the manifest, read first

    monkeypatch.setattr(hybrid.json_limits.json, "loads", no_parse)
    tracemalloc.start()
    try:
        loaded_or_refused(tmp_path, "JSON values .* refused before parsing")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 3 * len(junk), f"refusing a {len(junk)}-byte record took {peak} bytes"


@pytest.mark.reliability(48)
def test_the_largest_record_within_the_limits_loads_in_bounded_memory(trained, tmp_path) -> None:
    """A record with the most calibration scores allowed (200,000) loads, in at most 100 MB of
    Python objects; one more score is refused."""

    def scores(count: int):
        return lambda record: record.update(calibration_scores=[0.123456789012345] * count)

    full = with_record(copied(trained.run, tmp_path / "full"), scores(MAX_CALIBRATION_SCORES))
    tracemalloc.start()
    try:
        agent = HybridAgent.from_checkpoint(full.parent.parent, target_rate=0.2)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 100 << 20, f"loading took {peak / 2**20:.0f} MB"
    assert agent.action_space.contains(agent.act(np.zeros(agent.model.observation_size)))
    over = with_record(copied(trained.run, tmp_path / "over"), scores(MAX_CALIBRATION_SCORES + 1))
    loaded_or_refused(over.parent.parent, "calibration_scores holds 200,001 entries")


@pytest.mark.reliability(48, 51)
def test_long_numbers_deep_nesting_and_nan_are_refused_naming_the_file(trained, tmp_path) -> None:
    checkpoint = copied(trained.run, tmp_path)
    record = (checkpoint / "record.json").read_text()
    (checkpoint / "record.json").write_text(record.replace('"seed": 0', '"seed": ' + "9" * 5000, 1))
    rehash(checkpoint)
    loaded_or_refused(tmp_path, "record.json: a number of 5000 characters")
    manifest = json.loads((checkpoint / "manifest.json").read_text())
    (checkpoint / "manifest.json").write_text(
        json.dumps(manifest).replace('"format_version": 2', '"format_version": ' + "2" * 5000)
    )
    loaded_or_refused(tmp_path, "manifest.json: a number of 5000 characters")
    (checkpoint / "manifest.json").write_text(json.dumps(manifest))
    for text, match in (("[" * 40 + "]" * 40, "nested deeper"), ("NaN", "NaN is not a number")):
        (checkpoint / "record.json").write_text(record[:-2] + f', "extra": {text}}}')
        rehash(checkpoint)
        loaded_or_refused(tmp_path, match)
    assert JsonLimits().elements >= MAX_CALIBRATION_SCORES + 10_000


@pytest.mark.reliability(51)
@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda r: r["planner"]["sampling"].update(seed=2**80), r"sampling.seed must be an integer in \["),
        (lambda r: r["gate"].update(seed=-(2**60)), r"seed must be an integer in \[0, 2\^63\)"),
        (lambda r: r["dynamics"].update(hidden_size=2**70), "hidden_size must be an integer in"),
    ],
    ids=["planner_seed", "gate_seed", "huge_int"],
)
def test_integers_out_of_range_are_refused_on_load_not_at_plan_time(trained, tmp_path, change, match) -> None:
    loaded_or_refused(with_record(copied(trained.run, tmp_path), change), match)


@pytest.mark.reliability(49)
@pytest.mark.parametrize(
    "dtype", [torch.float64, torch.float16, torch.int32], ids=["float64_1e300", "float16", "int32"]
)
def test_weights_of_another_dtype_are_refused_naming_the_file_and_tensor(trained, tmp_path, dtype) -> None:
    checkpoint = copied(trained.run, tmp_path)
    weights = load_file(checkpoint / "dynamics.safetensors")
    name = next(key for key, value in weights.items() if value.is_floating_point())
    weights[name] = (weights[name].double() * 1e300 if dtype == torch.float64 else weights[name]).to(dtype)
    save_file(weights, checkpoint / "dynamics.safetensors")
    rehash(checkpoint)
    loaded_or_refused(tmp_path, rf"dynamics.safetensors.*tensor '{name}' is stored as {dtype}")


@pytest.mark.reliability(50)
@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda g: g["benefit"].update(signals=g["benefit"]["signals"][::-1]), "not in the order"),
        (lambda g: g["benefit"].update(feature_size=g["benefit"]["feature_size"] + 1), "features, but its"),
        (lambda g: g["benefit"].update(signals=["disagreement", "value_disagreement"]), "does not have"),
        (lambda g: g.update(name="value_disagreement"), "does not have"),
    ],
    ids=["swapped", "feature_size", "missing_value", "value_gate"],
)
def test_a_gate_whose_metadata_disagrees_with_its_inputs_is_refused_on_load(
    trained, tmp_path, change, match
) -> None:
    def tamper(record: dict) -> None:
        assert len(record["gate"]["benefit"]["signals"]) == 2  # the drone run's two signals
        change(record["gate"])

    loaded_or_refused(with_record(copied(trained.run, tmp_path), tamper), match)


@pytest.mark.reliability(51, 52)
@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--seed", "-1"], r"seed must be an integer in \[0, 2\^63\), got -1"),
        (["--seed", str(2**64)], r"seed must be an integer in \[0, 2\^63\)"),
        (["--env-kwargs", '{"bogus": 1}'], "rejected the env kwargs.*bogus"),
        (["--env-kwargs", '{"g": 1e400}'], "'g' is inf: every number must be finite"),
        (["--env-kwargs", '{"max_episode_steps": 1e20}'], r"max_episode_steps must be an integer in \[1, "),
        (["--env-kwargs", '{"g": NaN}'], "NaN is not a number"),
        (["--env-kwargs", '{"g": ' + "1" * 5000 + "}"], "a number of 5000 characters"),
    ],
    ids=["negative_seed", "huge_seed", "unknown_kwarg", "inf_kwarg", "endless", "nan", "digits"],
)
def test_bad_numbers_and_env_kwargs_on_flags_end_in_one_line(tmp_path, flags, match) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(["--out", str(tmp_path / "run"), *flags, "--no-progress"])
    message = str(exited.value.code)
    assert message.startswith("hybrid-train: ") and "\n" not in message and "Traceback" not in message
    assert re.search(match, message), message
    assert not (tmp_path / "run").exists()


@pytest.mark.reliability(52)
def test_a_recorded_env_kwarg_that_is_not_finite_is_refused(trained, tmp_path) -> None:
    checkpoint = copied(trained.run, tmp_path)
    with_record(checkpoint, lambda r: r.update(env_kwargs={"wind": 1.0}))
    text = (checkpoint / "record.json").read_text().replace('"wind": 1.0', '"wind": Infinity')
    (checkpoint / "record.json").write_text(text)
    rehash(checkpoint)
    loaded_or_refused(tmp_path, "'wind' is inf: every number must be finite")
    assert math.isinf(json.loads(text)["env_kwargs"]["wind"])


SIZE_FIELDS = [
    ("planner", "sampling", "horizon"),
    ("planner", "sampling", "population"),
    ("planner", "sampling", "elites"),
    ("planner", "sampling", "iterations"),
    ("planner", "sampling", "policy_sequences"),
    ("planner", "sampling", "seed"),
    ("planner", "qp", "horizon"),
    ("planner", "qp", "sqp_iterations"),
    ("planner", "qp", "settings", "max_iter"),
    ("planner", "qp", "settings", "max_iter_in"),
    ("agent", "imagination_horizon"),
    ("dynamics", "ensemble_size"),
    ("gate", "seed"),
    ("gate", "benefit", "feature_size"),
]
big_integers = st.one_of(
    st.integers(-5, 5),
    st.integers(0, 10**6),
    st.integers(-(2**70), 2**70),
    st.sampled_from([2**63 - 1, 2**63, -1]),
)
tampering = st.one_of(
    st.tuples(st.just("field"), st.sampled_from(SIZE_FIELDS), big_integers),
    st.tuples(
        st.just("list"), st.sampled_from(["step_sizes", "calibration_scores"]), st.integers(0, 300_000)
    ),
    st.tuples(
        st.just("dtype"),
        st.sampled_from(["dynamics", "policy"]),
        st.sampled_from(["float64", "float16", "int32"]),
    ),
    st.tuples(st.just("planner"), st.sampled_from(["cem", "qp"]), st.just(0)),
)


def tampered(checkpoint: Path, kind: str, target: object, value: object) -> None:
    record = json.loads((checkpoint / "record.json").read_text())
    if kind == "field":
        parent = record
        for key in target[:-1]:  # type: ignore[index]
            parent = parent.get(key) or {}
        parent[target[-1]] = value  # type: ignore[index]
    elif kind == "list" and target == "step_sizes":
        record["planner"]["qp"]["step_sizes"] = [0.5] * int(value)  # type: ignore[call-overload]
    elif kind == "list":
        record["calibration_scores"] = [0.25] * int(value)  # type: ignore[call-overload]
    elif kind == "planner":
        record["planner"]["name"] = target
    else:
        weights = load_file(checkpoint / f"{target}.safetensors")
        weights = {
            k: (v.to(getattr(torch, str(value))) if v.is_floating_point() else v) for k, v in weights.items()
        }
        save_file(weights, checkpoint / f"{target}.safetensors")
    (checkpoint / "record.json").write_text(json.dumps(record))
    rehash(checkpoint)


@pytest.mark.reliability(47, 48, 49, 51)
@pytest.mark.timeout(600)
@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(changes=st.lists(tampering, min_size=1, max_size=3))
def test_any_tampered_size_product_or_dtype_is_refused_or_loads_within_the_bounds(
    trained, tmp_path_factory, changes
) -> None:
    """Tampered sizes, products, list lengths and dtypes (the manifest re-hashed): the load is
    refused with a project error or gives an agent, in under 100 MB of Python objects; its plans
    spend at most the work budget of model rows; ``choose()`` gives a valid action or a
    documented error; nothing on disk changes, inside the run folder or beside it."""
    root = tmp_path_factory.mktemp("tampered")
    checkpoint = copied(trained.run, root / "run")
    (root / "neighbour").mkdir()
    (root / "neighbour" / "notes.txt").write_text("mine")
    for kind, target, value in changes:
        tampered(checkpoint, kind, target, value)
    before = tree_state(root)
    tracemalloc.start()
    try:
        try:
            agent = HybridAgent.from_checkpoint(root / "run")
        except HybridError:
            agent = None
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 100 << 20, f"the load took {peak / 2**20:.0f} MB"
    if agent is not None:
        try:
            choice = agent.choose(np.array([1.0, 0.0, 5.0]))
        except HybridError:
            choice = None
        if choice is not None:
            assert agent.action_space.contains(choice.action)
            assert choice.model_rows <= MAX_PLAN_ROWS + agent.model.ensemble_size * (
                agent.config.imagination_horizon + 1
            )
    assert tree_state(root) == before
