"""``python -m hybrid.eval.benchmarks.adaptation_ceilings``: adapting against each changed world's
ceiling, collected from ``hybrid-eval --perturb --adapt --budgeted`` folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybrid.eval.benchmarks import adaptation_ceilings
from hybrid.eval.cli import main as hybrid_eval
from hybrid.eval.stats import paired_difference, where_all_present

pytestmark = pytest.mark.timeout(300)


def test_the_table_is_what_the_studys_episodes_give(trained, short_wind, tmp_path, capsys) -> None:
    """Collected from a real study folder, each figure of the table is recomputed here from the
    study's own per-episode and per-seed returns; the render of the file prints the same table."""
    out = tmp_path / "wind"
    flags = ["--run", str(trained.run), "--out", str(out), "--perturb", short_wind, "--adapt", "bias"]
    flags += ["--budgeted", "--rates", "0.5", "--gates", "surprise", "--seeds", "0", "1", "--episodes", "1"]
    flags += ["--workers", "1", "--calibration-episodes", "1", "--study-episodes", "2", "--no-progress"]
    hybrid_eval(flags)
    capsys.readouterr()
    results = tmp_path / "ceilings.json"
    adaptation_ceilings.main(["--collect", str(results), str(out)])
    printed = capsys.readouterr().out
    adaptation_ceilings.main(["--render", str(results)])
    assert capsys.readouterr().out == printed
    study = json.loads((out / "perturb.json").read_text())
    (world,) = json.loads(results.read_text())["worlds"]
    names = ("planner always", "planner always, adapted", "hybrid, adapted")
    rows = [study["agents"][name]["returns_after"] for name in names] + [study["ceiling"]["returns_after"]]
    planned = [j for j in range(2) if all(row[j] is not None for row in rows[:2] + rows[3:])]
    assert planned  # the tiny run's hybrid may crash before the change; planner always does not
    after = {name: [row[j] for j in planned] for name, row in zip([*names, "exact"], rows, strict=True)}
    stale, adapted = np.mean(after["planner always"]), np.mean(after["planner always, adapted"])
    exact = np.mean(after["exact"])
    assert world["exact"] == study["ceiling"]["returns_after"]
    share = adaptation_ceilings.share_of_ceiling(
        *where_all_present(world["adapted"], world["stale"], world["exact"])
    )
    if exact - stale > 1e-12:
        assert share == pytest.approx((adapted - stale) / (exact - stale))
        assert f"{share:.0%}" in printed
    else:
        assert np.isnan(share)
    line = next(line for line in printed.splitlines() if line.startswith(short_wind) and "bias" in line)
    if len(planned) == 2:
        versus = paired_difference(after["planner always, adapted"], after["exact"])
        assert f"{versus.mean:+.3f} [{versus.low:+.3f}, {versus.high:+.3f}] {versus.positive}/2" in line
    else:
        assert "- (1 pair)" in line
    sweep = json.loads((out / "sweep.json").read_text())["rows"]

    def returns(gate: str) -> list[float]:
        return [row["return_mean"] for row in sorted(sweep, key=lambda r: r["seed"]) if row["gate"] == gate]

    gate_line = next(line for line in printed.splitlines() if "budgeted:surprise" in line)
    control = paired_difference(returns("budgeted:surprise"), returns("random@budgeted:surprise"))
    assert f"{control.mean:+.2f} [{control.low:+.2f}, {control.high:+.2f}] {control.positive}/2" in gate_line


def test_files_it_did_not_write_are_refused_with_one_line(tmp_path, capsys) -> None:
    folder = tmp_path / "study"
    folder.mkdir()
    with pytest.raises(SystemExit):  # no study there
        adaptation_ceilings.main(["--collect", str(tmp_path / "out.json"), str(folder)])
    assert "not a hybrid-eval --perturb folder" in capsys.readouterr().err
    agents = {name: {"returns_after": [1.0, 2.0]} for name in ("planner always", "planner always, adapted")}
    agents["hybrid, adapted"] = {"returns_after": "1.0 2.0", "planner_share_after": 0.5}
    study = {"agents": agents, "ceiling": {"returns_after": [3.0, 4.0]}, "adaptation": {"kind": "bias"}}
    (folder / "perturb.json").write_text(json.dumps(study))
    (folder / "sweep.json").write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit):
        adaptation_ceilings.main(["--collect", str(tmp_path / "out.json"), str(folder)])
    assert "hybrid, adapted: expected a list of returns" in capsys.readouterr().err
    agents["hybrid, adapted"]["returns_after"] = [1.0, 2.0]
    (folder / "perturb.json").write_text(json.dumps(study))
    with pytest.raises(SystemExit):  # a sweep without --budgeted
        adaptation_ceilings.main(["--collect", str(tmp_path / "out.json"), str(folder)])
    assert "needs one budgeted gate and its random control" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()
    (tmp_path / "bad.json").write_text(json.dumps({"worlds": "none"}))
    with pytest.raises(SystemExit):
        adaptation_ceilings.main(["--render", str(tmp_path / "bad.json")])
    assert "needs 'worlds'" in capsys.readouterr().err
