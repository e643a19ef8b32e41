"""The gate's response to a changed world, and ``hybrid-eval --perturb``, on a short trained agent."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybrid.adaptation import AdaptationConfig
from hybrid.agent import HybridAgent
from hybrid.envs.drone import DroneAltitudeEnv
from hybrid.envs.perturb import ExternalForce, MassScale
from hybrid.eval import ceiling
from hybrid.eval.benchmarks import gate_studies
from hybrid.eval.cli import main
from hybrid.eval.perturbation import NOMINAL_ADAPTED, NOMINAL_PLANNER, format_study
from hybrid.gates import DisagreementGate, SurpriseGate

pytestmark = pytest.mark.timeout(300)

CHANGE = 30


def signals_around_the_change(agent: HybridAgent, scale: float) -> dict[str, tuple[float, float]]:
    """Mean disagreement and surprise over the 15 steps before and after step ``CHANGE`` of four
    episodes that start hovering at the reference, in a world whose mass is scaled then."""
    world = MassScale(DroneAltitudeEnv(), scale, at_step=CHANGE)
    gates = {"disagreement": DisagreementGate(0.0), "surprise": SurpriseGate(0.0)}
    before: dict[str, list[float]] = {name: [] for name in gates}
    after: dict[str, list[float]] = {name: [] for name in gates}
    for episode in range(4):
        obs, _ = world.reset(seed=episode, options={"height": 3.0, "reference": 3.0})
        agent.reset()
        for step in range(CHANGE + 15):
            choice = agent.choose(obs)
            if step >= CHANGE - 15:
                for name, gate in gates.items():
                    (before if step < CHANGE else after)[name].append(gate.decide(choice.proposal).score)
            obs, _, terminated, _, _ = world.step(choice.action)
            assert not terminated  # thinking on every step, the short agent holds its height
    return {name: (float(np.mean(before[name])), float(np.mean(after[name]))) for name in gates}


def test_a_payload_makes_surprise_jump_while_disagreement_stays_blind(trained) -> None:
    """The model's miss on the last transition (surprise) rises at once when a 50% payload is
    picked up; the ensemble's disagreement along the imagined trajectory does not move, because
    the states it is asked about are still the familiar ones. (Measured: surprise ~9x, on the
    3000-step drone run ~800x; disagreement -7% and 0%.)"""
    agent = HybridAgent.from_checkpoint(trained.run, gate="always")
    changed = signals_around_the_change(agent, 1.5)
    nominal = signals_around_the_change(agent, 1.0)
    surprise_before, surprise_after = changed["surprise"]
    assert surprise_after > 5 * surprise_before and surprise_after > 5 * nominal["surprise"][1]
    disagreement_before, disagreement_after = changed["disagreement"]
    assert disagreement_after < 1.5 * disagreement_before


def test_hybrid_eval_perturb_writes_the_sweep_and_the_study_of_the_stale_and_the_adapted_agents(
    trained, short_wind, tmp_path, capsys
) -> None:
    out = tmp_path / "perturbed"
    flags = ["--run", str(trained.run), "--out", str(out), "--perturb", short_wind]
    flags += ["--adapt", "bias", "--rates", "0.5", "--gates", "surprise", "--seeds", "0", "--episodes", "1"]
    flags += ["--workers", "1", "--calibration-episodes", "1", "--study-episodes", "1", "--no-progress"]
    main(flags)
    printed = capsys.readouterr().out
    assert "random@surprise" in printed and "planner always" in printed and "recovered" in printed
    for name in ("sweep.csv", "sweep.json", "pareto.png", "perturb.json", "perturb.png"):
        assert (out / name).is_file(), name
    study = json.loads((out / "perturb.json").read_text())
    agents = study["agents"]
    stale = {"policy alone", "hybrid", "planner always", "hybrid, nominal world", NOMINAL_PLANNER}
    adapted = {"policy alone, adapted", "hybrid, adapted", "planner always, adapted", NOMINAL_ADAPTED}
    assert set(agents) == stale | adapted
    assert study["change_step"] == 30 and len(study["curves"]["offset"]) == 60
    assert study["curves"]["offset"][30] == 0 and set(study["notice"]) == {"disagreement", "surprise"}
    assert {"score surprise adapted", "planned adapted", "reward hybrid, adapted"} <= set(study["curves"])
    assert study["adaptation"]["kind"] == "bias"
    for name, row in agents.items():  # before and after add up to the episode's return
        assert row["longest_episode"] <= 60, name  # the nominal world too, though registered for 200
        after = 0.0 if row["episodes_reaching_change"] == 0 else row["return_after"]
        assert row["return_before"] + after == pytest.approx(row["return"], abs=1e-6), name
    # the recovery rows are the paired after-change differences, recomputed here from the episodes
    planner = study["recovery"]["planner always, adapted"]
    pairs = zip(
        agents["planner always, adapted"]["returns_after"],
        agents["planner always"]["returns_after"],
        strict=True,
    )
    gains = np.array([a - b for a, b in pairs if a is not None and b is not None])  # episodes that reached it
    assert planner["difference"]["n"] == len(gains) == 1
    assert planner["difference"]["mean"] == pytest.approx(gains.mean())
    lost = agents[NOMINAL_PLANNER]["return_after"] - agents["planner always"]["return_after"]
    gain = agents["planner always, adapted"]["return_after"] - agents["planner always"]["return_after"]
    assert planner["recovered"] == pytest.approx(gain / lost)
    policy = study["recovery"]["policy alone, adapted"]  # corrected by the bias (compensate's default)
    reached = [
        a is not None and b is not None
        for a, b in zip(
            agents["policy alone, adapted"]["returns_after"],
            agents["policy alone"]["returns_after"],
            strict=True,
        )
    ]  # the tiny run's policy alone may crash before the change
    assert policy["difference"]["n"] == sum(reached) and np.isnan(policy["recovered"])
    # the ceiling: the run's agent on the downdraft's exact model from the same start state,
    # played again here step by step
    exact = study["ceiling"]
    replayed = ceiling.after_change_returns(
        short_wind, True, 1, 20_000, ceiling.run_agent(trained.run, "hybrid/DroneAltitudeWind-v0")
    )
    assert exact["returns_after"] == pytest.approx(replayed)
    exact_gain = exact["return_after"] - agents["planner always"]["return_after"]
    assert planner["of_ceiling"] == pytest.approx(gain / exact_gain)
    best = agents["planner always, adapted"]["returns_after"][0] - exact["returns_after"][0]
    assert planner["versus_ceiling"]["mean"] == pytest.approx(best)
    assert "of ceiling" in printed and "ceiling: planner always on the exact model" in printed
    # the docs publish a study by rendering its file: the lines hybrid-eval printed, again
    gate_studies.main(["--render", str(out / "perturb.json")])
    rendered = capsys.readouterr().out.splitlines()
    assert rendered[0] == "change-point study perturb.json"
    study_lines = format_study(study).splitlines()
    assert rendered[1:] == study_lines and "\n".join(study_lines) in printed
    with pytest.raises(SystemExit, match="changes Pendulum-v1"):
        main(["--run", str(trained.run), "--perturb", "hybrid/PendulumHeavy-v1", "--no-progress"])


def test_with_adaptation_surprise_falls_once_the_model_has_caught_up(trained) -> None:
    """Pushed down by 4 N from step ``CHANGE`` (hovering at the reference, thinking every
    step), the adaptive model's surprise 10-40 steps after the change is far below the stale
    model's: the bias residual has learned the push."""
    surprise = {}
    for name, adaptation in (("stale", None), ("adapted", AdaptationConfig("bias"))):
        agent = HybridAgent.from_checkpoint(trained.run, gate="always", adaptation=adaptation)
        world = ExternalForce(DroneAltitudeEnv(), -4.0, at_step=CHANGE)
        scores = []
        for episode in range(2):
            obs, _ = world.reset(seed=episode, options={"height": 3.0, "reference": 3.0})
            agent.reset()
            for step in range(CHANGE + 40):
                choice = agent.choose(obs)
                if step >= CHANGE + 10:
                    scores.append(float(choice.proposal.surprise))
                obs, *_ = world.step(choice.action)
        surprise[name] = np.mean(scores)
    assert surprise["adapted"] < 0.5 * surprise["stale"]
