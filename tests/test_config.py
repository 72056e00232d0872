"""``bcsac.config``: ``--set`` overrides and TOML tables coerced to the fields' types."""

from __future__ import annotations

from pathlib import Path

import pytest

from bcsac.config import from_mapping, load, replace_from
from bcsac.dynamics import BicycleParams
from bcsac.errors import ConfigError
from bcsac.inverse_dynamics.config import InverseDynamicsConfig
from bcsac.sim.config import SimConfig
from bcsac.sim.policies import IdmPolicy, TrackerPolicy
from bcsac.training.config import TrainConfig


@pytest.mark.parametrize(
    ("text", "expected"),
    [("false", False), ("False", False), ("0", False), ("no", False), ("true", True), ("1", True)],
)
def test_bool_overrides_take_toml_and_python_spellings(text: str, expected: bool) -> None:
    cfg = replace_from(TrainConfig(), [f"auto_alpha={text}"])
    assert cfg.auto_alpha is expected
    assert from_mapping(TrainConfig, {"auto_alpha": text}).auto_alpha is expected


def test_a_bool_override_that_is_no_bool_is_refused() -> None:
    with pytest.raises(ValueError, match="auto_alpha must be true or false"):
        replace_from(TrainConfig(), ["auto_alpha=maybe"])


def test_numbers_are_coerced() -> None:
    cfg = replace_from(TrainConfig(), ["alpha=0", "steps=12", "actor_lr=1e-5"])
    assert (cfg.alpha, cfg.steps, cfg.actor_lr) == (0.0, 12, 1e-5)
    assert isinstance(cfg.alpha, float)


def test_dotted_overrides_set_nested_configs() -> None:
    cfg = replace_from(
        TrainConfig(),
        ["reward.collision_weight=1.5", "sim.agents=idm", "network.encoder.d_model=16", "steps=3"],
    )
    assert cfg.reward.collision_weight == 1.5 and cfg.sim.agents == "idm"
    assert cfg.network.encoder.d_model == 16 and cfg.steps == 3
    assert cfg.reward.offroad_weight == TrainConfig().reward.offroad_weight  # the rest stays
    with pytest.raises(ConfigError, match="RewardConfig has no field 'nope'"):
        replace_from(TrainConfig(), ["reward.nope=1"])
    with pytest.raises(ConfigError, match="TrainConfig has no field 'rewards'"):
        replace_from(TrainConfig(), ["rewards.binary=true"])
    with pytest.raises(ConfigError, match="has no fields"):
        replace_from(TrainConfig(), ["steps.x=1"])


def test_shared_tables_load_into_nested_configs_and_the_nested_table_wins(tmp_path: Path) -> None:
    """One [sim] table serves bcsac simulate and bcsac train; [train.sim] wins field by field."""
    path = tmp_path / "bcsac.toml"
    path.write_text(
        "[sim]\nagents = 'idm'\nnear_miss_m = 0.5\n"
        "[reward]\nbinary = true\n"
        "[train]\nsteps = 7\n"
        "[train.sim]\nnear_miss_m = 2.0\n"
    )
    cfg = load(TrainConfig, path, "train")
    assert cfg.steps == 7 and cfg.reward.binary is True
    assert cfg.sim == SimConfig(agents="idm", near_miss_m=2.0)
    assert load(SimConfig, path, "sim") == SimConfig(agents="idm", near_miss_m=0.5)


def test_one_source_for_the_bicycle() -> None:
    """The bicycle's geometry and action bounds come from BicycleParams in every config that
    repeats them (simulator, inverse dynamics, the IDM and tracker policies)."""
    bike = BicycleParams()
    names = ("wheelbase_fraction", "rear_fraction")
    bounds = ("max_steer_rad", "min_accel_mps2", "max_accel_mps2")
    for cfg in (SimConfig(), InverseDynamicsConfig(), TrackerPolicy()):
        assert {n: getattr(cfg, n) for n in names + bounds} == {
            n: getattr(bike, n) for n in names + bounds
        }
    assert {n: getattr(IdmPolicy(), n) for n in names} == {n: getattr(bike, n) for n in names}
    assert InverseDynamicsConfig().bicycle() == bike
