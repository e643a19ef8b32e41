"""The README's Python example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.mark.timeout(120)
def test_readme_python_example_runs() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)
    assert blocks, "the README shows the Python API in a python code block"
    namespace: dict[str, object] = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    solution = namespace["solution"]
    assert solution.ok and namespace["env"].unwrapped.state[0] == pytest.approx(namespace["obs"][2], abs=1e-3)
    metrics = namespace["metrics"]
    assert metrics["dynamics/val_mse"] < 0.01 * metrics["dynamics/val_mse_no_change"]
    for plan in (namespace["plan"], namespace["qp_plan"]):
        assert plan.ok and plan.actions.shape == (15, 1)
        assert float(plan.actions.abs().max()) <= 2.0
    value_plan = namespace["value_plan"]
    assert value_plan.ok and value_plan.actions.shape == (5, 1) and value_plan.expected_return < 0
    choice = namespace["choice"]
    assert choice.source in ("policy", "planner") and namespace["pendulum"].action_space.contains(
        choice.action
    )
