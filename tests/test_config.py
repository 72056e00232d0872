"""``bcsac.config``: ``--set`` overrides and TOML tables coerced to the fields' types."""

from __future__ import annotations

import pytest

from bcsac.config import from_mapping, replace_from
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
