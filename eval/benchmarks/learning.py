"""Learning curves of ``hybrid-train`` against SAC (stable-baselines3) at the same env steps.

    python -m hybrid.eval.benchmarks.learning [--env InvertedPendulum-v5] [--seeds 0 1 2] [--episodes 20]
        [--workers 2] [--out docs]
    python -m hybrid.eval.benchmarks.learning --sac-only --steps 5000 10000 ... [--env ...] [--out ...]

For every training seed, ``hybrid-train`` runs (in its own process) with the env's preset
(``hybrid.training.presets``), every round's checkpoint kept. After each round, the System 1 policy
*alone* (no imagination, no planning: what the amortised policy has learned) is evaluated on
``--episodes`` start states
(reset seeds ``10_000 + j``, never used in training); after the last round the hybrid agent
(its calibrated gate, planning when unsure) too. SAC with stable-baselines3's defaults
(``pip install -e ".[bench]"``) trains with the same seed for as many env steps, and its
deterministic policy is evaluated at the hybrid's round boundaries on the same start states.
Every job runs in its own process on one torch thread (``--workers`` at a time).

Prints a table (mean return over training seeds, its min and max, and ``n``) and writes
``OUT/learning_<env>.png`` (the mean with a min-max band over training seeds) and
``OUT/learning_<env>.json`` (every episode's return).

``--sac-only`` trains and evaluates SAC alone at the given ``--steps`` (the reference curve of an
env, measured once and read by later runs of the hybrid): ``OUT/learning_sac_<env>.json``.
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
from hybrid.episodes import evaluate

EVAL_SEED = 10_000
"""Evaluation episode ``j`` resets with seed ``EVAL_SEED + j`` (the training runs use others)."""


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


def hybrid_curve(env_id: str, seed: int, episodes: int) -> dict[str, Any]:
    """One training seed of ``hybrid-train`` (its own process, the env's preset, every round's
    checkpoint kept), evaluated after every round."""
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as directory:
        command = [sys.executable, "-m", "hybrid.training.cli", "--env", env_id, "--seed", str(seed)]
        command += ["--out", directory, "--eval-episodes", "0", "--keep-checkpoints", "1000", "--no-progress"]
        subprocess.run(command, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True)
        checkpoints = list_checkpoints(directory)
        steps, policy_returns = [], []
        for checkpoint in checkpoints:
            if checkpoint.name.endswith("_calibrated"):
                continue
            steps.append(int(read_checkpoint(checkpoint, parts=()).record["counters"]["env_steps"]))
            policy = HybridAgent.from_checkpoint(checkpoint, gate="never").policy
            policy_returns.append(episode_returns(PolicyActor(policy).act, env_id, episodes))
        final = read_checkpoint(checkpoints[-1], parts=()).record["counters"]["env_steps"]
        hybrid = evaluate(HybridAgent.from_checkpoint(checkpoints[-1]), env_id, episodes, EVAL_SEED)
    return {
        "steps": steps,
        "policy": policy_returns,
        "hybrid": hybrid.returns.tolist(),
        "hybrid_planner_share": hybrid.planner_share,
        "env_steps": int(final),
    }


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


def summary(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``curves (seeds, points, episodes)`` -> mean, min and max over seeds of each seed's mean."""
    per_seed = curves.mean(axis=2)
    return per_seed.mean(axis=0), per_seed.min(axis=0), per_seed.max(axis=0)


def plot(path: Path, env_id: str, steps: list[int], series: dict[str, np.ndarray], seeds: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    figure, axes = pyplot.subplots(figsize=(6.4, 4.0))
    for name, curves in series.items():
        mean, low, high = summary(curves)
        axes.plot(steps, mean, marker="o", label=name)
        axes.fill_between(steps, low, high, alpha=0.2)
    axes.set_xlabel("env steps")
    axes.set_ylabel(f"return (mean of {curves.shape[2]} episodes)")
    axes.set_title(f"{env_id}\nmean and min-max over n = {seeds} training seeds", fontsize=10)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    pyplot.close(figure)


def sac_reference(
    env_id: str, seeds: Sequence[int], steps: Sequence[int], episodes: int, workers: int, out: Path
) -> None:
    """SAC alone on ``seeds``, evaluated at ``steps``: prints the table, writes
    ``out/learning_sac_<env>.json`` (every episode's return)."""
    with ProcessPoolExecutor(workers) as pool:
        runs = [job.result() for job in [pool.submit(sac_curve, env_id, s, steps, episodes) for s in seeds]]
    returns = np.array([run["sac"] for run in runs])
    print(f"{env_id}: SAC, {episodes} evaluation episodes per point, n = {len(seeds)} training seeds")
    for index, step in enumerate(steps):
        mean, low, high = (v[index] for v in summary(returns))
        print(f"{step:>9}  {mean:8.1f} [{low:7.1f}, {high:7.1f}]")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"learning_sac_{env_id.replace('/', '_')}.json"
    document = {"env": env_id, "seeds": list(seeds), "steps": list(steps), "episodes": episodes, "sac": runs}
    path.write_text(json.dumps(document, indent=1))
    print(f"wrote {path}")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per point")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs")
    parser.add_argument("--sac-only", action="store_true", help="SAC alone, evaluated at --steps")
    parser.add_argument("--steps", type=int, nargs="+", help="with --sac-only: the evaluation points")
    args = parser.parse_args(argv)
    if len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds must be distinct, got {args.seeds}")
    if args.sac_only:
        if not args.steps or sorted(set(args.steps)) != args.steps or args.steps[0] <= 0:
            parser.error(f"--sac-only needs increasing positive --steps, got {args.steps}")
        sac_reference(args.env, args.seeds, args.steps, args.episodes, args.workers, Path(args.out))
        return
    with ProcessPoolExecutor(args.workers) as pool:
        hybrid = [pool.submit(hybrid_curve, args.env, s, args.episodes) for s in args.seeds]
        hybrid = [job.result() for job in hybrid]
        steps = hybrid[0]["steps"]
        if any(run["steps"] != steps for run in hybrid):
            raise RuntimeError(
                f"the runs ended their rounds at different steps: {[r['steps'] for r in hybrid]}"
            )
        sac = [pool.submit(sac_curve, args.env, s, steps, args.episodes) for s in args.seeds]
        sac = [job.result() for job in sac]
    policy = np.array([run["policy"] for run in hybrid])
    sac_returns = np.array([run["sac"] for run in sac])
    n = len(args.seeds)
    print(f"{args.env}: {args.episodes} evaluation episodes per point, n = {n} training seeds")
    print(f"{'env steps':>9}  {'hybrid: policy alone':>26}  {'SAC':>26}")
    for index, step in enumerate(steps):
        cells = []
        for curves in (policy, sac_returns):
            mean, low, high = (v[index] for v in summary(curves))
            cells.append(f"{mean:8.1f} [{low:7.1f}, {high:7.1f}]")
        print(f"{step:>9}  {cells[0]:>26}  {cells[1]:>26}")
    final = np.array([np.mean(run["hybrid"]) for run in hybrid])
    share = np.mean([run["hybrid_planner_share"] for run in hybrid])
    used = [run["env_steps"] for run in hybrid]
    print(
        f"hybrid agent after the last round ({min(used)}-{max(used)} env steps, calibration included): "
        f"{final.mean():.1f} [{final.min():.1f}, {final.max():.1f}] (n = {n}), "
        f"planning on {share:.0%} of steps"
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = args.env.replace("/", "_")
    series = {"hybrid: policy alone": policy, "SAC (stable-baselines3)": sac_returns}
    plot(out / f"learning_{name}.png", args.env, steps, series, n)
    document = {"env": args.env, "seeds": args.seeds, "steps": steps, "hybrid": hybrid, "sac": sac}
    (out / f"learning_{name}.json").write_text(json.dumps(document, indent=1))
    print(f"wrote {out / f'learning_{name}.png'}, {out / f'learning_{name}.json'}")


if __name__ == "__main__":
    main()
