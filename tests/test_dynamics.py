"""EnsembleDynamics: it learns, its members are independent and differ, it round-trips."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from hybrid.models import ConfigError, EnsembleConfig, EnsembleDynamics, FitConfig, InputError, dynamics
from tests.transitions import RandomTransitions, random_transitions

SMALL = EnsembleConfig(ensemble_size=4, hidden_size=64, hidden_layers=2)


@pytest.fixture(scope="module", params=["Pendulum-v1", "hybrid/DroneAltitude-v0"])
def fitted(
    request: pytest.FixtureRequest,
) -> tuple[EnsembleDynamics, RandomTransitions, dict[str, float], str]:
    torch.manual_seed(0)
    data = random_transitions(request.param, 3000, seed=1)
    model = EnsembleDynamics(data.obs.shape[1], data.action.shape[1], SMALL)
    metrics = model.fit(data, FitConfig(max_epochs=60, patience=8))
    return model, data, metrics, request.param


def test_one_step_error_is_far_below_predicting_no_change(fitted) -> None:
    model, _, metrics, _ = fitted
    assert metrics["dynamics/val_mse"] < 0.05 * metrics["dynamics/val_mse_no_change"]
    for e in range(model.ensemble_size):
        assert metrics[f"dynamics/member_{e}/val_mse"] < 0.1 * metrics["dynamics/val_mse_no_change"]
    assert np.isfinite(metrics["dynamics/train_nll"])


def test_held_out_error_matches_an_independent_computation(fitted) -> None:
    model, _, _, env_id = fitted
    fresh = random_transitions(env_id, 500, seed=99)
    with torch.no_grad():
        mean = model.predict(torch.as_tensor(fresh.obs), torch.as_tensor(fresh.action)).mean.mean(0).numpy()
    error = ((mean - fresh.next_obs) ** 2).mean()
    no_change = ((fresh.obs - fresh.next_obs) ** 2).mean()
    assert error < 0.1 * no_change


def test_members_differ_but_agree_on_seen_data(fitted) -> None:
    model, data, _, _ = fitted
    with torch.no_grad():
        mean = model.predict(torch.as_tensor(data.obs[:200]), torch.as_tensor(data.action[:200])).mean
    spread = mean.std(dim=0)
    assert float(spread.min()) >= 0 and float(spread.mean()) > 1e-5
    scale = float(np.abs(data.next_obs - data.obs).mean())
    assert float(spread.mean()) < scale


def test_batched_ensemble_equals_each_member_on_its_own(fitted) -> None:
    model, data, _, _ = fitted
    obs, action = torch.as_tensor(data.obs[:64]), torch.as_tensor(data.action[:64])
    single = EnsembleDynamics(
        model.observation_size, model.action_size, dataclasses.replace(model.config, ensemble_size=1)
    )
    with torch.no_grad():
        batched = model.predict(obs, action)
        for e in range(model.ensemble_size):
            single.load_state_dict(
                {
                    name: value[e : e + 1] if value.ndim == 3 else value
                    for name, value in model.state_dict().items()
                }
            )
            alone = single.predict(obs, action)
            torch.testing.assert_close(alone.mean[0], batched.mean[e], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(alone.std[0], batched.std[e], rtol=1e-5, atol=1e-7)
            torch.testing.assert_close(alone.reward[0], batched.reward[e], rtol=1e-5, atol=1e-6)


def test_each_member_propagates_its_own_particles(fitted) -> None:
    model, data, _, _ = fitted
    E = model.ensemble_size
    obs = torch.as_tensor(data.obs[: 8 * E]).reshape(E, 8, -1)
    action = torch.as_tensor(data.action[: 8 * E]).reshape(E, 8, -1)
    with torch.no_grad():
        own = model.predict(obs, action)
        for e in range(E):
            shared = model.predict(obs[e], action[e])
            torch.testing.assert_close(own.mean[e], shared.mean[e])
            torch.testing.assert_close(own.reward[e], shared.reward[e])


def test_weights_and_normalisers_round_trip_through_safetensors(fitted, tmp_path) -> None:
    model, data, _, _ = fitted
    path = tmp_path / "dynamics.safetensors"
    save_file(model.state_dict(), path)
    torch.manual_seed(123)
    loaded = EnsembleDynamics(model.observation_size, model.action_size, model.config)
    loaded.load_state_dict(load_file(path))
    assert bool(loaded.input_normalizer.fitted) and bool(loaded.target_normalizer.fitted)
    obs, action = torch.as_tensor(data.obs[:100]), torch.as_tensor(data.action[:100])
    with torch.no_grad():
        before, after = model.predict(obs, action), loaded.predict(obs, action)
    assert torch.equal(before.mean, after.mean) and torch.equal(before.std, after.std)
    assert torch.equal(before.reward, after.reward)


def test_renormalising_leaves_the_function_unchanged() -> None:
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 2, SMALL)
    obs, action = torch.randn(50, 3) * 3 + 1, torch.randn(50, 2)
    with torch.no_grad():
        before = model.predict(obs, action)
        model.renormalize(
            torch.tensor([1.0, -2.0, 0.5, 3.0, 0.0]),
            torch.tensor([2.0, 0.5, 4.0, 1.0, 10.0]),
            torch.tensor([0.3, -0.1, 2.0, -5.0]),
            torch.tensor([0.1, 3.0, 0.7, 20.0]),
        )
        after = model.predict(obs, action)
    torch.testing.assert_close(after.mean, before.mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(after.std, before.std, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(after.reward, before.reward, rtol=1e-4, atol=1e-4)


def test_refit_on_data_with_other_statistics_keeps_the_learned_function() -> None:
    torch.manual_seed(0)
    data = random_transitions("Pendulum-v1", 3000, seed=2)
    spinning_back = data.obs[:, 2] < 0  # the first fit sees only negative angular velocities
    first = RandomTransitions(*(getattr(data, f.name)[spinning_back] for f in dataclasses.fields(data)))
    model = EnsembleDynamics(3, 1, SMALL)
    model.fit(first, FitConfig(max_epochs=40))
    obs, action = torch.as_tensor(first.obs), torch.as_tensor(first.action)
    with torch.no_grad():
        before = model.predict(obs, action)
    # the normalisers are refitted on all the data; a vanishing learning rate leaves the weights be
    model.fit(data, FitConfig(max_epochs=1, learning_rate=1e-12))
    assert not torch.allclose(model.input_normalizer.mean[2], torch.as_tensor(first.obs[:, 2].mean()))
    with torch.no_grad():
        after = model.predict(obs, action)
    torch.testing.assert_close(after.mean, before.mean, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(after.reward, before.reward, rtol=1e-4, atol=1e-4)


def test_each_member_keeps_the_weights_of_its_best_epoch() -> None:
    data = random_transitions("Pendulum-v1", 300, seed=4)
    config = FitConfig(max_epochs=40, patience=3, learning_rate=3e-3, batch_size=32)

    def trained(max_epochs: int) -> tuple[EnsembleDynamics, dict[str, float]]:
        torch.manual_seed(7)
        model = EnsembleDynamics(3, 1, SMALL)
        return model, model.fit(data, dataclasses.replace(config, max_epochs=max_epochs))

    model, metrics = trained(config.max_epochs)
    best = [int(metrics[f"dynamics/member_{e}/best_epoch"]) for e in range(SMALL.ensemble_size)]
    assert metrics["dynamics/epochs"] > min(best) + 1, "no member was trained past its best epoch"
    for e, epoch in enumerate(best):
        shorter, _ = trained(epoch + 1)
        for name, value in model.named_parameters():
            torch.testing.assert_close(value[e], dict(shorter.named_parameters())[name][e], rtol=0, atol=1e-6)


def test_termination_head_learns_a_termination_rule() -> None:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (3000, 3)).astype(np.float32)
    action = rng.uniform(-1, 1, (3000, 1)).astype(np.float32)
    next_obs = obs + 0.1 * np.concatenate([action, obs[:, :1], -obs[:, 2:]], axis=1)
    terminated = next_obs[:, 0] > 0.5  # a quarter of the transitions
    data = RandomTransitions(obs, action, next_obs, -(next_obs**2).sum(1), terminated)
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1, dataclasses.replace(SMALL, learn_termination=True))
    model.fit(data, FitConfig(max_epochs=60))
    test_obs = torch.as_tensor(rng.uniform(-1, 1, (1000, 3)), dtype=torch.float32)
    test_action = torch.as_tensor(rng.uniform(-1, 1, (1000, 1)), dtype=torch.float32)
    with torch.no_grad():
        probability = model.predict(test_obs, test_action).terminated.mean(0)
    truth = (test_obs[:, 0] + 0.1 * test_action[:, 0]) > 0.5
    assert float(((probability > 0.5) == truth).float().mean()) > 0.95


def test_bad_transitions_and_configs_are_refused() -> None:
    data = random_transitions("Pendulum-v1", 50, seed=6)
    model = EnsembleDynamics(3, 1, SMALL)
    broken = dataclasses.replace(data, obs=data.obs.copy())
    broken.obs[10, 1] = np.nan
    with pytest.raises(InputError, match="transition 10 is not finite"):
        model.fit(broken)
    with pytest.raises(InputError, match=r"next_obs must have shape \(N, 3\)"):
        model.fit(dataclasses.replace(data, next_obs=data.next_obs[:, :2]))
    with pytest.raises(InputError, match="share one length"):
        model.fit(dataclasses.replace(data, reward=data.reward[:-1]))
    with pytest.raises(InputError, match="expected obs"):
        model.predict(torch.zeros(4, 2), torch.zeros(4, 1))
    with pytest.raises(ConfigError):
        EnsembleConfig(ensemble_size=0)
    with pytest.raises(ConfigError):
        EnsembleConfig(initial_min_log_variance=1.0, initial_max_log_variance=0.0)
    with pytest.raises(ConfigError, match="float32"):  # finite in float64, not in the parameter's float32
        EnsembleConfig(initial_max_log_variance=3.402823466385289e38)
    with pytest.raises(ConfigError):
        FitConfig(validation_fraction=1.0)
    with pytest.raises(ConfigError):
        EnsembleDynamics(0, 1)


def test_evaluation_in_chunks_gives_the_same_metrics(monkeypatch) -> None:
    data = random_transitions("Pendulum-v1", 300, seed=8)

    def metrics() -> dict[str, float]:
        torch.manual_seed(3)
        return EnsembleDynamics(3, 1, SMALL).fit(data, FitConfig(max_epochs=3))

    whole = metrics()
    monkeypatch.setattr(dynamics, "_EVALUATION_ROWS", 7)
    chunked = metrics()
    assert whole.keys() == chunked.keys()
    for key, value in whole.items():
        assert chunked[key] == pytest.approx(value, rel=1e-5, abs=1e-9), key


def test_the_forward_mode_jacobian_is_autograds_and_the_qp_planner_plans_the_same_with_it() -> None:
    """``mean_jacobian`` (one forward pass with the tangents as extra rows) against autograd's
    Jacobian of the members' mean prediction, on normalisers that are not the identity; the QP
    planner, which uses it for an ``EnsembleDynamics``, plans the same actions as with autograd."""
    import gymnasium as gym

    from hybrid.planners import QPPlanner, QPPlannerConfig
    from hybrid.planners.qp import row_jacobians
    from hybrid.tasks import task_for

    torch.manual_seed(0)
    model = EnsembleDynamics(3, 1, EnsembleConfig(ensemble_size=4, hidden_size=32, hidden_layers=3))
    model.input_normalizer.set_statistics(
        torch.tensor([0.1, -0.2, 0.3, 0.5]), torch.tensor([0.7, 1.3, 2.0, 0.9])
    )
    model.target_normalizer.set_statistics(
        torch.tensor([0.01, 0.02, -0.03, 0.4]), torch.tensor([0.5, 0.2, 1.5, 3.0])
    )
    z = torch.randn(12, 4)
    expected, values = row_jacobians(
        lambda rows: model.predict(rows[:, :3], rows[:, 3:]).mean.mean(dim=0), z, outputs=3
    )
    next_obs, jacobian = model.mean_jacobian(z[:, :3], z[:, 3:])
    torch.testing.assert_close(next_obs, values, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(jacobian, expected, rtol=1e-5, atol=1e-6)

    env = gym.make("Pendulum-v1")
    config = QPPlannerConfig(horizon=6, sqp_iterations=2)
    forward = QPPlanner(model, task_for(env), env.action_space, config).plan(torch.tensor([0.8, 0.6, 0.3]))

    class Autograd:  # the same model without mean_jacobian: the planner's reverse passes
        def __init__(self, inner: EnsembleDynamics) -> None:
            self.inner = inner

        def __getattr__(self, name: str) -> object:
            if name == "mean_jacobian":
                raise AttributeError(name)
            return getattr(self.inner, name)

    reverse = QPPlanner(Autograd(model), task_for(env), env.action_space, config)  # type: ignore[arg-type]
    backward = reverse.plan(torch.tensor([0.8, 0.6, 0.3]))
    assert forward.ok and backward.ok
    torch.testing.assert_close(forward.actions, backward.actions, rtol=1e-4, atol=1e-4)


def test_a_members_subset_predicts_as_those_members_and_refuses_bad_indices() -> None:
    torch.manual_seed(0)
    model = EnsembleDynamics(3, 2, EnsembleConfig(ensemble_size=5, hidden_size=16, hidden_layers=2))
    for parameter in model.parameters():
        torch.nn.init.normal_(parameter, std=0.3)
    obs, action = torch.randn(7, 3), torch.randn(7, 2)
    every = model.predict(obs, action)
    state = torch.random.get_rng_state()
    subset = model.members([4, 1])
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's random stream untouched
    part = subset.predict(obs, action)
    assert subset.ensemble_size == 2
    for name in ("mean", "std", "reward"):
        torch.testing.assert_close(getattr(part, name), getattr(every, name)[[4, 1]])
    for bad in ([], [1, 1], [5], [-1]):
        with pytest.raises(InputError, match="distinct indices"):
            model.members(bad)
