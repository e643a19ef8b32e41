"""Per-env presets: applied under the flags, printed, recorded, idempotent."""

from __future__ import annotations

import dataclasses

import pytest

from hybrid.errors import ConfigError
from hybrid.training import TrainConfig
from hybrid.training.cli import parse
from hybrid.training.presets import NAMED, PRESETS, describe, with_preset

pytestmark = pytest.mark.timeout(30)

ROW = PRESETS["InvertedPendulum-v5"]


def test_the_envs_row_sets_the_defaults_and_every_flag_overrides_it() -> None:
    config = parse(["--env", "InvertedPendulum-v5"])
    assert config.preset == "InvertedPendulum-v5"
    assert (config.seed_steps, config.iterations, config.sampling.horizon) == (
        ROW["seed_steps"],
        ROW["iterations"],
        ROW["sampling.horizon"],
    )
    flagged = parse(["--env", "InvertedPendulum-v5", "--seed-steps", "7", "--sampling.horizon", "12"])
    assert (flagged.seed_steps, flagged.sampling.horizon) == (7, 12)
    assert flagged.iterations == ROW["iterations"] and flagged.sampling.choose == ROW["sampling.choose"]
    assert (
        flagged.sampling.momentum == 0.1 and flagged.dynamics.hidden_size == 200
    )  # outside the row: defaults
    assert with_preset(flagged) == flagged  # the trainer applies nothing twice


def test_none_keeps_the_plain_defaults_and_an_env_without_a_row_says_none() -> None:
    plain = parse(["--env", "InvertedPendulum-v5", "--preset", "none"])
    assert dataclasses.replace(plain, env="Pendulum-v1") == dataclasses.replace(TrainConfig(), preset="none")
    assert parse([]).preset == "none" and describe(parse([])).startswith("preset: none")
    assert "--seed-steps 500" in describe(parse(["--env", "InvertedPendulum-v5"]))


def test_the_library_gets_the_row_too_and_unknown_names_are_refused() -> None:
    applied = with_preset(TrainConfig(env="InvertedPendulum-v5"))
    assert applied.seed_steps == ROW["seed_steps"] and applied.preset == "InvertedPendulum-v5"
    with pytest.raises(ConfigError, match="unknown preset"):
        with_preset(TrainConfig(preset="fast"))
    with pytest.raises(SystemExit):
        parse(["--preset", "fast"])


def test_smoke_is_a_named_row_for_any_env_and_flags_still_override_it() -> None:
    smoke = parse(["--preset", "smoke", "--seed", "3"])
    assert smoke.preset == "smoke" and smoke.seed == 3 and smoke.iterations == NAMED["smoke"]["iterations"]
    assert smoke.env == "Pendulum-v1" and smoke.dynamics.hidden_size == NAMED["smoke"]["dynamics.hidden_size"]
    on_mujoco = parse(["--env", "InvertedPendulum-v5", "--preset", "smoke"])
    assert not on_mujoco.use_value and on_mujoco.iterations == NAMED["smoke"]["iterations"]  # not the env row
    assert with_preset(smoke) == smoke and describe(smoke).startswith("preset smoke: --seed-steps 100")


def test_a_config_that_asks_for_a_preset_gets_it_under_the_fields_it_sets() -> None:
    """``TrainConfig(preset="smoke")`` from Python runs the smoke row (it used to run the full
    defaults while its config said smoke); a field set by hand is kept, and a config that holds
    its row already (what hybrid-train passes, overrides included) is left as it is."""
    asked = with_preset(TrainConfig(preset="smoke", seed=3, iterations=4))
    assert (asked.seed, asked.iterations) == (3, 4)
    assert asked.seed_steps == NAMED["smoke"]["seed_steps"] and asked.dynamics.hidden_size == 32
    assert with_preset(asked) == asked
    mine = with_preset(TrainConfig(env="InvertedPendulum-v5", iterations=3))
    assert mine.iterations == 3 and mine.seed_steps == ROW["seed_steps"]
    from hybrid.training.loop import Trainer

    assert Trainer(TrainConfig(preset="smoke")).config.iterations == NAMED["smoke"]["iterations"]
