"""Learning curves of ``hybrid-train`` against SAC (stable-baselines3) on the same start states.

    python -m hybrid.eval.benchmarks.learning --env ENV --runs RUN [RUN ...] --sac SAC.json [--out DIR]
    python -m hybrid.eval.benchmarks.learning --env ENV --seeds 0 1 2 [--workers 2] --sac SAC.json [--out DIR]
    python -m hybrid.eval.benchmarks.learning --sac-only --env ENV --seeds 0 1 2 --steps 5000 10000 ...
    python -m hybrid.eval.benchmarks.learning --render DIR/learning_<env>.json  # and its PNG

``--runs`` reads finished ``hybrid-train`` runs (one per training seed, trained with
``--keep-checkpoints`` large enough to keep every round, and its final evaluation on): after
every round the System 1 policy *alone* (no imagination, no planning: what the amortised policy
has learned) is evaluated on ``--episodes`` start states (reset seeds ``10_000 + j``, never used
in training); the final three rows (policy alone, planner always, the hybrid at its calibrated
share) are the run's own ``evaluation.json`` (the same start states: ``hybrid-train``'s
``--eval-seed`` is 10,000). ``--seeds`` trains those runs first (each in its own process, the
env's preset, ``--workers`` at a time). ``--sac-only`` trains SAC (stable-baselines3's defaults,
``pip install -e ".[bench]"``) on each seed and evaluates its deterministic policy at ``--steps``
on the same start states: ``DIR/learning_sac_<env>.json``, the reference a hybrid curve is read
against (``--sac``).

Writes ``DIR/learning_<env>.json`` (every episode's return) and ``DIR/learning_<env>.png``
(means over training seeds with their 95% t-intervals), and prints the table that ``--render``
prints again from the JSON: at each SAC evaluation point, the hybrid's policy alone at its last
round within that many env steps, and SAC there; then the final three rows, and SAC at its first
point with at least the hybrid's env steps (else its last). Every interval is
a Student-t interval over the training seeds' mean returns, with ``n`` beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from hybrid.agent import HybridAgent
from hybrid.checkpoint import list_checkpoints, read_checkpoint
from hybrid.eval.stats import mean_interval
from hybrid.json_limits import parse_object
from hybrid.outputs import write_atomic

EVAL_SEED = 10_000
"""Evaluation episode ``j`` resets with seed ``EVAL_SEED + j`` (the training runs use others)."""
AGENTS = ("policy alone", "planner always", "hybrid")
"""The final rows, as ``hybrid-train``'s ``evaluation.json`` names them."""


class PolicyActor:
    """The System 1 policy as an :class:`~hybrid.core.Actor`: one forward per step, nothing else."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            action, _ = self.policy(torch.as_tensor(obs, dtype=torch.float32)[None])
        return action[0].cpu().numpy()

    def reset(self) -> None:
        pass


def episode_returns(act: Any, env_id: str, episodes: int) -> list[float]:
    """Returns of ``act(obs) -> action`` on episodes reset with seeds ``EVAL_SEED + j``."""
    env = gym.make(env_id)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return returns


def run_curve(run: str | Path, env_id: str, episodes: int) -> dict[str, Any]:
    """One finished run: the policy alone after every round, and the run's final evaluation."""
    torch.set_num_threads(1)
    run = Path(run)
    evaluation = parse_object((run / "evaluation.json").read_text(), f"{run}/evaluation.json")
    missing = [name for name in AGENTS if name not in evaluation]
    if missing:
        raise SystemExit(f"{run}/evaluation.json lacks {missing}: train with --eval-episodes > 0")
    config = parse_object((run / "config.json").read_text(), f"{run}/config.json")
    if config.get("env") != env_id or config.get("eval_seed") != EVAL_SEED:
        raise SystemExit(f"{run} trained {config.get('env')} evaluated from seed {config.get('eval_seed')}")
    steps, policy_returns = [], []
    checkpoints = list_checkpoints(run)
    for checkpoint in checkpoints:
        if checkpoint.name.endswith("_calibrated"):
            continue
        steps.append(int(read_checkpoint(checkpoint, parts=()).record["counters"]["env_steps"]))
        policy = HybridAgent.from_checkpoint(checkpoint, gate="never").policy
        policy_returns.append(episode_returns(PolicyActor(policy).act, env_id, episodes))
    final = read_checkpoint(checkpoints[-1], parts=()).record["counters"]["env_steps"]
    return {
        "seed": config["seed"],
        "steps": steps,
        "policy": policy_returns,
        "final": {name: evaluation[name]["returns"] for name in AGENTS},
        "hybrid_planner_share": evaluation["hybrid"]["planner_share"],
        "env_steps": int(final),
    }


def train_and_curve(env_id: str, seed: int, episodes: int) -> dict[str, Any]:
    """One training seed of ``hybrid-train`` (its own process, the env's preset, every round's
    checkpoint kept, the final evaluation on ``episodes`` start states), then :func:`run_curve`."""
    with tempfile.TemporaryDirectory() as directory:
        command = [sys.executable, "-m", "hybrid.training.cli", "--env", env_id, "--seed", str(seed)]
        command += ["--out", directory, "--eval-episodes", str(episodes), "--keep-checkpoints", "1000"]
        command += ["--eval-seed", str(EVAL_SEED), "--no-progress"]
        environment = {**os.environ, "OMP_NUM_THREADS": "1"}
        subprocess.run(command, check=True, env=environment, capture_output=True)
        return run_curve(directory, env_id, episodes)


def sac_curve(env_id: str, seed: int, steps: Sequence[int], episodes: int) -> dict[str, Any]:
    """SAC (stable-baselines3 defaults) trained to ``max(steps)``, evaluated at each of ``steps``."""
    torch.set_num_threads(1)
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", gym.make(env_id), seed=seed, verbose=0, device="cpu")
    done, returns = 0, []
    for target in steps:
        model.learn(total_timesteps=target - done, reset_num_timesteps=False, progress_bar=False)
        done = target

        def act(obs: np.ndarray) -> np.ndarray:
            return model.predict(obs, deterministic=True)[0]

        returns.append(episode_returns(act, env_id, episodes))
    return {"steps": list(steps), "sac": returns}


def cell(per_seed: Sequence[float]) -> str:
    """``mean [low, high] (n = k)``: the 95% t-interval over training seeds (one seed has no
    interval: ``mean (n = 1, no interval)``)."""
    interval = mean_interval(list(per_seed))
    if interval.n < 2:
        return f"{interval.mean:,.1f} (n = {interval.n}, no interval)"
    return f"{interval.mean:,.1f} [{interval.low:,.1f}, {interval.high:,.1f}] (n = {interval.n})"


def _at_most(steps: Sequence[int], budget: int) -> int | None:
    """Index of the last of ``steps`` that is at most ``budget``."""
    within = [index for index, step in enumerate(steps) if step <= budget]
    return within[-1] if within else None


def policy_at(runs: Sequence[dict[str, Any]], budget: int) -> list[float]:
    """Per run that has a round within ``budget`` env steps, its policy alone's mean return at
    the last such round (a run whose early checkpoints were not kept has none there, so ``n``
    is the runs that do)."""
    known = []
    for run in runs:
        index = _at_most(run["steps"], budget)
        if index is not None:
            known.append(float(np.mean(run["policy"][index])))
    return known


def upgraded(document: dict[str, Any]) -> dict[str, Any]:
    """A results file of hybrid 0.2 (``hybrid``: per training seed ``steps``, ``policy``, the final
    ``hybrid`` returns and its share; ``sac``: per seed ``sac`` at the shared ``steps``) in
    today's layout; today's files as they are. The 0.2 files hold no final policy-alone or
    planner-always rows."""
    if "runs" in document:
        return document
    runs = [
        {
            "steps": run["steps"],
            "policy": run["policy"],
            "final": {"hybrid": run["hybrid"]},
            "hybrid_planner_share": run["hybrid_planner_share"],
            "env_steps": run["env_steps"],
        }
        for run in document["hybrid"]
    ]
    sac = {"steps": document["steps"], "runs": [{"sac": seed["sac"]} for seed in document["sac"]]}
    return {"env": document["env"], "episodes": len(runs[0]["final"]["hybrid"]), "runs": runs, "sac": sac}


def render(document: dict[str, Any]) -> str:
    """The markdown table of a ``learning_<env>.json``: a caption line, then a row per SAC point
    (the hybrid's policy alone at its last round within that many env steps) and the final rows
    (``hybrid-train``'s own evaluation after the last round; SAC at its first point with at least
    the hybrid's env steps, else its last)."""
    document = upgraded(document)
    runs, sac = document["runs"], document["sac"]
    episodes, env_id = document["episodes"], document["env"]
    lines = [
        f"{env_id}: mean return of {episodes} evaluation episodes (start states {EVAL_SEED}-"
        f"{EVAL_SEED + episodes - 1}) per training seed; 95% t-interval over training seeds",
        "",
        "| env steps (at most) | hybrid | SAC (stable-baselines3) |",
        "|---|---:|---:|",
    ]
    for index, budget in enumerate(sac["steps"]):
        known = policy_at(runs, budget)
        hybrid = cell(known) if known else "(no round yet)"
        sac_cell = cell([np.mean(seed["sac"][index]) for seed in sac["runs"]])
        lines.append(f"| {budget:,}: policy alone | {hybrid} | {sac_cell} |")
    used = max(run["env_steps"] for run in runs)
    share = float(np.mean([run["hybrid_planner_share"] for run in runs]))
    at_least = [index for index, step in enumerate(sac["steps"]) if step >= used]
    index = at_least[0] if at_least else len(sac["steps"]) - 1
    sac_final = f"{cell([np.mean(seed['sac'][index]) for seed in sac['runs']])} at {sac['steps'][index]:,}"
    names = {
        "policy alone": "policy alone",
        "planner always": "planner always",
        "hybrid": f"hybrid, {share:.0%} planning",
    }
    for name in [agent for agent in AGENTS if all(agent in run["final"] for run in runs)]:
        hybrid = cell([np.mean(run["final"][name]) for run in runs])
        lines.append(
            f"| final, {used:,}: {names[name]} | {hybrid} | {sac_final if name == 'policy alone' else ''} |"
        )
    return "\n".join(lines)


def plot(path: Path, document: dict[str, Any]) -> None:
    """Means over training seeds with their t-intervals (each seed a thin line): the hybrid's
    policy alone per round, SAC at its points, and the final rows at the last round's env steps."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    document = upgraded(document)
    runs, sac = document["runs"], document["sac"]
    figure, axes = pyplot.subplots(figsize=(6.4, 4.0))
    budgets = [budget for budget in sac["steps"] if policy_at(runs, budget)]
    series = {
        "hybrid: policy alone": (budgets, [policy_at(runs, budget) for budget in budgets]),
        "SAC (stable-baselines3)": (
            sac["steps"],
            [[np.mean(seed["sac"][i]) for seed in sac["runs"]] for i in range(len(sac["steps"]))],
        ),
    }
    thin = {
        "hybrid: policy alone": [(run["steps"], [np.mean(r) for r in run["policy"]]) for run in runs],
        "SAC (stable-baselines3)": [
            (sac["steps"], [np.mean(r) for r in seed["sac"]]) for seed in sac["runs"]
        ],
    }
    for name, (xs, per_point) in series.items():
        intervals = [mean_interval(values) for values in per_point]
        line = axes.plot(xs, [i.mean for i in intervals], marker="o", label=name)[0]
        axes.fill_between(xs, [i.low for i in intervals], [i.high for i in intervals], alpha=0.15)
        for seed_steps, seed_returns in thin[name]:  # each training seed at its own points, thin
            axes.plot(seed_steps, seed_returns, color=line.get_color(), linewidth=0.6, alpha=0.5)
    last = max(run["env_steps"] for run in runs)
    for name, marker in (("planner always", "s"), ("hybrid", "D")):
        if not all(name in run["final"] for run in runs):
            continue
        interval = mean_interval([np.mean(run["final"][name]) for run in runs])
        errors = [[interval.mean - interval.low], [interval.high - interval.mean]]
        axes.errorbar([last], [interval.mean], yerr=errors, marker=marker, capsize=3, label=f"{name} (final)")
    axes.set_xlabel("env steps")
    axes.set_ylabel(f"return (mean of {document['episodes']} episodes)")
    counts = {len(policy_at(runs, budget)) for budget in budgets} | {len(runs)}
    n = f"{min(counts)}-{max(counts)}" if len(counts) > 1 else f"{len(runs)}"
    axes.set_title(f"{document['env']}\nmean and 95% t-interval over n = {n} training seeds", fontsize=10)
    axes.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    pyplot.close(figure)


def sac_reference(
    env_id: str, seeds: Sequence[int], steps: Sequence[int], episodes: int, workers: int, out: Path
) -> None:
    """SAC alone on ``seeds``, evaluated at ``steps``: prints each point, writes
    ``out/learning_sac_<env>.json`` (every episode's return)."""
    with ProcessPoolExecutor(workers) as pool:
        runs = [job.result() for job in [pool.submit(sac_curve, env_id, s, steps, episodes) for s in seeds]]
    print(f"{env_id}: SAC, {episodes} evaluation episodes per point")
    for index, step in enumerate(steps):
        print(f"{step:>9,}  {cell([np.mean(run['sac'][index]) for run in runs])}")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"learning_sac_{env_id.replace('/', '_')}.json"
    document = {"env": env_id, "seeds": list(seeds), "steps": list(steps), "episodes": episodes, "sac": runs}
    write_atomic(path, json.dumps(document, indent=1))
    print(f"wrote {path}")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="InvertedDoublePendulum-v5")
    parser.add_argument("--runs", nargs="+", help="finished hybrid-train runs, one per training seed")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per point")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--sac", help="learning_sac_<env>.json: the SAC reference (from --sac-only)")
    parser.add_argument("--out", default="docs/results")
    parser.add_argument("--sac-only", action="store_true", help="SAC alone, evaluated at --steps")
    parser.add_argument("--steps", type=int, nargs="+", help="with --sac-only: the evaluation points")
    parser.add_argument("--render", help="print the table of a learning_<env>.json, redraw its PNG")
    args = parser.parse_args(argv)
    if args.render:
        document = parse_object(Path(args.render).read_text(), args.render)
        print(render(document))
        plot(Path(args.render).with_suffix(".png"), document)
        return
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds must be distinct, got {args.seeds}")
    if args.sac_only:
        if not args.steps or sorted(set(args.steps)) != args.steps or args.steps[0] <= 0:
            parser.error(f"--sac-only needs increasing positive --steps, got {args.steps}")
        sac_reference(args.env, args.seeds, args.steps, args.episodes, args.workers, Path(args.out))
        return
    if not args.sac:
        parser.error("--sac learning_sac_<env>.json is needed (make one with --sac-only)")
    sac = parse_object(Path(args.sac).read_text(), args.sac)
    if sac["env"] != args.env or sac["episodes"] != args.episodes:
        parser.error(f"{args.sac} is SAC on {sac['env']} with {sac['episodes']} episodes a point")
    with ProcessPoolExecutor(args.workers) as pool:
        if args.runs:
            jobs = [pool.submit(run_curve, run, args.env, args.episodes) for run in args.runs]
        else:
            jobs = [pool.submit(train_and_curve, args.env, seed, args.episodes) for seed in args.seeds]
        runs = [job.result() for job in jobs]
    document = {
        "env": args.env,
        "seeds": [run["seed"] for run in runs],
        "episodes": args.episodes,
        "runs": runs,
        "sac": {"steps": sac["steps"], "runs": sac["sac"], "source": Path(args.sac).name},
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = args.env.replace("/", "_")
    write_atomic(out / f"learning_{name}.json", json.dumps(document, indent=1))
    plot(out / f"learning_{name}.png", document)
    print(render(document))
    print(f"wrote {out / f'learning_{name}.json'}, {out / f'learning_{name}.png'}")


if __name__ == "__main__":
    main()
