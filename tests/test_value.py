"""ValueEnsemble: lambda-returns and fitted values against closed forms, bootstraps, round trips."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from safetensors.torch import load, save

from hybrid.errors import ConfigError, InputError
from hybrid.models.value import ValueConfig, ValueEnsemble, ValueFitConfig, lambda_returns, segment_ends

pytestmark = pytest.mark.timeout(120)


def chain(obs: np.ndarray, next_obs: np.ndarray, reward, terminated, truncated) -> SimpleNamespace:
    n = len(obs)
    return SimpleNamespace(
        obs=obs.astype(np.float32),
        next_obs=next_obs.astype(np.float32),
        reward=np.broadcast_to(np.asarray(reward, np.float32), (n,)).copy(),
        terminated=np.asarray(terminated, bool),
        truncated=np.asarray(truncated, bool),
    )


def test_lambda_returns_match_the_recursion_written_out() -> None:
    """Three rows: a step, a termination, then a truncated segment of one row."""
    reward = np.array([1.0, 2.0, 3.0])
    terminated = np.array([False, True, False])
    ends = np.array([False, True, True])
    next_values = np.array([[10.0, 20.0, 30.0]])
    gamma, lam = 0.9, 0.5
    g2 = 3.0 + gamma * 30.0  # truncated: bootstraps from V(s'_2)
    g1 = 2.0  # terminated: no bootstrap
    g0 = 1.0 + gamma * ((1 - lam) * 10.0 + lam * g1)
    returns = lambda_returns(reward, terminated, ends, next_values, gamma, lam)
    np.testing.assert_allclose(returns[0], [g0, g1, g2])


def test_a_row_that_does_not_continue_the_last_one_ends_its_segment() -> None:
    obs = np.array([[0.0], [1.0], [5.0], [6.0]])
    next_obs = np.array([[1.0], [2.0], [6.0], [7.0]])  # row 2 does not start at row 1's next obs
    ends = segment_ends(obs, next_obs, np.zeros(4, bool), np.zeros(4, bool))
    assert ends.tolist() == [False, True, False, True]


def test_an_alive_chain_truncated_by_a_time_limit_has_value_one_over_one_minus_gamma() -> None:
    """Reward 1 forever, segments cut every 80 steps by a time limit: V = 1 / (1 - 0.99) = 100
    everywhere, including the states right before a truncation (it must not pull V down)."""
    rng = np.random.default_rng(0)
    n, seed = 320, 0
    obs = rng.uniform(-1, 1, (n + 1, 2))
    truncated = (np.arange(n) % 80) == 79
    data = chain(obs[:-1], obs[1:], 1.0, np.zeros(n, bool), truncated)
    torch.manual_seed(seed)
    value = ValueEnsemble(2, ValueConfig(ensemble_size=3, hidden_size=32, device="cpu"))
    metrics = value.fit(data, ValueFitConfig(target_updates=40, max_epochs=10, batch_size=64, seed=seed))
    with torch.no_grad():
        estimates = value.values(torch.as_tensor(obs[:-1], dtype=torch.float32)).mean(dim=0).numpy()
    assert abs(estimates.mean() - 100.0) < 2.0, metrics
    assert abs(estimates[truncated].mean() - estimates[~truncated].mean()) < 0.5


@pytest.mark.parametrize("seed", [0, 1])
def test_a_state_one_step_before_termination_has_value_one(seed: int) -> None:
    """Countdown episodes: the observation is the steps left; the last step pays 1 and
    terminates. V(k steps left) = (1 - gamma^k) / (1 - gamma), so V(1) = 1."""
    gamma = 0.99
    k = np.tile(np.arange(10, 0, -1), 40).astype(np.float64)
    terminated = k == 1
    data = chain(k[:, None] / 10, (k[:, None] - 1) / 10, 1.0, terminated, np.zeros(len(k), bool))
    torch.manual_seed(seed)
    value = ValueEnsemble(1, ValueConfig(ensemble_size=2, hidden_size=64, discount=gamma, device="cpu"))
    value.fit(data, ValueFitConfig(target_updates=30, max_epochs=10, batch_size=64, seed=seed))
    steps_left = torch.tensor([[0.1], [0.5], [1.0]])
    with torch.no_grad():
        estimates = value.values(steps_left).mean(dim=0).numpy()
    expected = (1 - gamma ** np.array([1, 5, 10])) / (1 - gamma)
    np.testing.assert_allclose(estimates, expected, atol=0.1)


def test_members_train_on_their_own_bootstrap_and_disagree_off_the_data() -> None:
    rng = np.random.default_rng(1)
    torch.manual_seed(1)
    obs = rng.uniform(-1, 1, (201, 1))
    data = chain(obs[:-1], obs[1:], obs[:-1, 0], np.zeros(200, bool), np.zeros(200, bool))
    value = ValueEnsemble(1, ValueConfig(ensemble_size=4, hidden_size=32, device="cpu"))
    metrics = value.fit(data, ValueFitConfig(target_updates=2, seed=0))
    far = value.values(torch.tensor([[8.0]])).detach()[:, 0]
    assert metrics["value/spread"] > 0.0
    assert float(far.std()) > metrics["value/spread"]  # more spread far from the data than on it


def test_a_refit_keeps_the_function_until_it_trains_and_the_state_round_trips() -> None:
    rng = np.random.default_rng(2)
    torch.manual_seed(2)
    obs = rng.uniform(-1, 1, (101, 3))
    data = chain(obs[:-1], obs[1:], 1.0, np.zeros(100, bool), np.zeros(100, bool))
    value = ValueEnsemble(3, ValueConfig(ensemble_size=2, hidden_size=16, device="cpu"))
    value.fit(data, ValueFitConfig(target_updates=2, seed=0))
    probe = torch.as_tensor(rng.uniform(-2, 2, (7, 3)), dtype=torch.float32)
    before = value.values(probe).detach()
    value._renormalize(probe * 3 + 1, torch.full((2, 7), 50.0) + torch.arange(7.0))
    torch.testing.assert_close(value.values(probe).detach(), before, rtol=1e-4, atol=1e-4)
    copy = ValueEnsemble(3, ValueConfig(ensemble_size=2, hidden_size=16, device="cpu"))
    copy.load_state_dict(load(save(value.state_dict())))
    torch.testing.assert_close(copy.values(probe), value.values(probe), rtol=0, atol=0)


def test_bad_configs_and_data_are_refused() -> None:
    for bad in ({"discount": 1.0}, {"discount": 0.0}, {"ensemble_size": 0}, {"hidden_size": 1.5}):
        with pytest.raises(ConfigError):
            ValueConfig(**bad)
    for bad in ({"td_lambda": 1.5}, {"target_updates": 0}):
        with pytest.raises(ConfigError):
            ValueFitConfig(**bad)
    value = ValueEnsemble(1, ValueConfig(ensemble_size=1, hidden_size=8, device="cpu"))
    obs = np.zeros((3, 1))
    with pytest.raises(InputError, match="not finite"):
        value.fit(chain(obs, obs, [1.0, np.nan, 1.0], np.zeros(3, bool), np.zeros(3, bool)))
    with pytest.raises(InputError, match="shape"):
        value.fit(chain(np.zeros((3, 2)), np.zeros((3, 2)), 1.0, np.zeros(3, bool), np.zeros(3, bool)))
    with pytest.raises(InputError):
        value.values(torch.zeros(2, 5))
