"""The user-error family: each class is also the built-in a Python caller expects, and the stages
raise one of them (not a bare built-in) for a user's mistake, but keep built-ins for bugs."""

from __future__ import annotations

from pathlib import Path

import pytest

from bcsac.datasets import load_segments
from bcsac.difficulty.config import DifficultyConfig
from bcsac.errors import (
    AlreadyExistsError,
    ConfigError,
    DataError,
    NotFoundError,
    RequestError,
    UserError,
)
from bcsac.sim.load import load_scenes
from bcsac.sim.selection import bucket_members, check_segments, select_segments
from bcsac.training.config import TrainConfig
from bcsac.training.replay import ReplayBuffer


@pytest.mark.parametrize(
    ("cls", "builtin"),
    [
        (ConfigError, ValueError),
        (DataError, ValueError),
        (RequestError, ValueError),
        (NotFoundError, FileNotFoundError),
        (AlreadyExistsError, FileExistsError),
    ],
)
def test_each_class_is_a_user_error_and_its_builtin(cls: type, builtin: type) -> None:
    exc = cls("what to change")
    assert isinstance(exc, UserError) and isinstance(exc, builtin)
    with pytest.raises(builtin, match="what to change"):  # `except ValueError` callers still work
        raise exc


def test_a_config_field_out_of_range_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="algo must be one of"):
        TrainConfig(algo="nope")
    with pytest.raises(ConfigError, match="val_fraction"):
        DifficultyConfig(val_fraction=2.0)


def test_a_missing_dataset_is_not_found(tmp_path: Path) -> None:
    with pytest.raises(NotFoundError, match="not a bcsac dataset"):
        load_segments(tmp_path / "nope")


def test_an_unknown_segment_or_split_is_a_request_error(sim_ds: Path) -> None:
    with pytest.raises(RequestError, match="nope_000000"):
        check_segments(sim_ds, "train", ["nope_000000"])
    with pytest.raises(RequestError, match="unknown split"):
        select_segments(sim_ds, "validation")
    with pytest.raises(RequestError, match="not in split"):  # was a KeyError
        load_scenes(sim_ds, "train", segment_ids=["nope_000000"])


def test_a_dataset_without_a_stage_is_a_data_error(sim_ds: Path) -> None:
    with pytest.raises(DataError, match="bcsac bucket"):
        bucket_members(sim_ds, "train", "top10")


def test_an_internal_invariant_stays_a_builtin() -> None:
    with pytest.raises(RuntimeError, match="empty") as info:
        ReplayBuffer(4).sample(2)
    assert not isinstance(info.value, UserError)
