"""Policy: squashed into the box, learns a known map, heads differ, refits keep the function."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from hybrid.models import ConfigError, FitSchedule, InputError, Policy, PolicyConfig

SMALL = PolicyConfig(heads=4, hidden_size=64)


def target(obs: torch.Tensor) -> torch.Tensor:
    """A smooth map into [-2, 3] that saturates at the bounds for some inputs."""
    return (0.5 + 3.0 * torch.sin(obs[:, :1]) * obs[:, 1:2]).clamp(-2.0, 3.0)


def test_actions_stay_in_the_box_for_any_input() -> None:
    torch.manual_seed(0)
    policy = Policy(3, torch.tensor([-2.0]), torch.tensor([3.0]), SMALL)
    with torch.no_grad():
        heads = policy.head_actions(torch.randn(500, 3) * 1e4)
        action, spread = policy(torch.randn(500, 3) * 1e4)
    assert float(heads.min()) >= -2.0 and float(heads.max()) <= 3.0
    assert float(action.min()) >= -2.0 and float(action.max()) <= 3.0
    assert bool((spread >= 0).all()) and bool((spread <= 1).all())


def test_fit_learns_a_known_map_and_heads_differ() -> None:
    torch.manual_seed(0)
    policy = Policy(3, torch.tensor([-2.0]), torch.tensor([3.0]), SMALL)
    obs = torch.rand(2000, 3) * 4 - 2
    metrics = policy.fit(obs, target(obs), FitSchedule(max_epochs=80))
    test = torch.rand(500, 3) * 4 - 2
    with torch.no_grad():
        action, spread = policy(test)
    error = ((action - target(test)) ** 2).mean()
    baseline = ((target(test) - target(test).mean()) ** 2).mean()
    assert float(error) < 0.02 * float(baseline)
    assert metrics["policy/val_mse"] < 0.01 and metrics["policy/best_epoch"] >= 0
    assert float(spread.mean()) > 0  # bootstrap + init make the heads differ


def test_refit_keeps_the_function_and_weights_round_trip(tmp_path) -> None:
    torch.manual_seed(0)
    policy = Policy(3, torch.tensor([-2.0]), torch.tensor([3.0]), SMALL)
    obs = torch.rand(500, 3)  # inputs in [0, 1]
    policy.fit(obs, target(obs), FitSchedule(max_epochs=20))
    probe = torch.rand(100, 3)
    with torch.no_grad():
        before = policy(probe)[0]
    # new labels from a wider input range move the normaliser; a vanishing step leaves the weights
    wide = torch.rand(500, 3) * 10 - 5
    policy.fit(wide, target(wide), FitSchedule(max_epochs=1, learning_rate=1e-12))
    with torch.no_grad():
        torch.testing.assert_close(policy(probe)[0], before, rtol=1e-4, atol=1e-5)
    save_file(policy.state_dict(), tmp_path / "policy.safetensors")
    loaded = Policy(3, torch.tensor([0.0]), torch.tensor([1.0]), SMALL)  # bounds come from the file
    loaded.load_state_dict(load_file(tmp_path / "policy.safetensors"))
    with torch.no_grad():
        assert torch.equal(loaded(probe)[0], policy(probe)[0])


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ConfigError):
        Policy(3, torch.tensor([1.0]), torch.tensor([1.0]))
    with pytest.raises(ConfigError):
        Policy(3, torch.tensor([-float("inf")]), torch.tensor([1.0]))
    with pytest.raises(ConfigError):
        PolicyConfig(heads=0)
    policy = Policy(3, torch.tensor([-1.0]), torch.tensor([1.0]), SMALL)
    with pytest.raises(InputError):
        policy(torch.zeros(3))
    with pytest.raises(InputError):
        policy.fit(torch.zeros(10, 3), torch.zeros(9, 1))
    with pytest.raises(InputError):
        policy.fit(torch.full((10, 3), float("nan")), torch.zeros(10, 1))
