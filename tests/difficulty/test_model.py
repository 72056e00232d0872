"""The classifier: vehicle-day validation, determinism, calibration, save/load, scoring checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from bcsac.difficulty.config import DifficultyConfig
from bcsac.difficulty.evaluate import expected_calibration_error, roc_auc
from bcsac.difficulty.model import (
    DifficultyModel,
    load_model,
    save_model,
    train_model,
    validation_mask,
)
from bcsac.difficulty.score import check_feature_names, score_segments

CFG = DifficultyConfig(hidden_sizes=(16, 16))
NAMES = ("a_m", "b_s", "c_mps", "d_m", "noise_m")


def _data(n: int = 800, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows whose label follows a logistic model of two features (base rate about 15 %), and 40
    vehicle-days."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, len(NAMES))).astype(np.float32) * [1, 2, 3, 10, 1]
    logit = -2.2 + 1.5 * x[:, 0] - 0.6 * x[:, 1]
    y = (rng.random(n) < 1 / (1 + np.exp(-logit))).astype(np.int8)
    keys = np.array([f"veh-{i % 8}|2026-03-{i % 5 + 1:02d}" for i in range(n)])
    return x, y, keys


@pytest.fixture(scope="module")
def trained() -> tuple[DifficultyModel, np.ndarray, np.ndarray, np.ndarray]:
    x, y, keys = _data()
    return train_model(x, y, keys, CFG, NAMES), x, y, keys


def test_validation_holds_out_whole_vehicle_days() -> None:
    keys = np.array([f"veh-{i % 7}|day-{i % 11}" for i in range(2000)])
    held = validation_mask(keys, 0.2, "salt")
    assert not set(keys[held]) & set(keys[~held])  # no vehicle-day on both sides
    share = len(set(keys[held])) / len(set(keys))
    assert 0.08 < share < 0.35
    np.testing.assert_array_equal(held, validation_mask(keys, 0.2, "salt"))  # deterministic
    assert not np.array_equal(held, validation_mask(keys, 0.2, "other salt"))
    two = validation_mask(np.array(["a", "a", "b"]), 0.001, "s")  # tiny fraction, two keys
    assert two.any() and not two.all() and two[0] == two[1]


def test_training_is_deterministic(trained: tuple) -> None:
    model, x, y, keys = trained
    state = torch.get_rng_state()
    again = train_model(x, y, keys, CFG, NAMES)
    assert torch.equal(torch.get_rng_state(), state)  # the global torch RNG is left alone
    assert again.metrics == model.metrics and again.model_id == model.model_id
    for k, v in model.net.state_dict().items():
        assert torch.equal(v, again.net.state_dict()[k])
    np.testing.assert_array_equal(score_segments(again, x), score_segments(model, x))
    other = train_model(x, y, keys, DifficultyConfig(**{**CFG.__dict__, "seed": 1}), NAMES)
    assert other.model_id != model.model_id


def test_model_learns_and_stays_calibrated(trained: tuple) -> None:
    model, _, _, _ = trained
    x, y, _ = _data(4000, seed=1)  # fresh rows
    p = score_segments(model, x)
    assert p.dtype == np.float32 and ((p >= 0) & (p <= 1)).all()
    assert roc_auc(y, p) > 0.8
    # class weighting inflates the odds by pos_weight; the logit offset takes it back out
    assert model.metrics["pos_weight"] > 3 and model.logit_offset == pytest.approx(
        np.log(model.metrics["pos_weight"])
    )
    assert expected_calibration_error(y, p) < 0.03
    assert abs(float(p.mean()) - float(y.mean())) < 0.04
    m = model.metrics
    assert m["n_train"] + m["n_val"] == 800 and m["val_vehicle_days"] >= 1
    assert 1 <= m["best_epoch"] <= m["epochs"] <= CFG.max_epochs
    assert set(m["val"]) >= {"roc_auc", "pr_auc", "ece", "base_rate"}


def test_save_and_load_give_the_same_scores(trained: tuple, tmp_path: Path) -> None:
    model, x, _, _ = trained
    path = tmp_path / "models" / "difficulty.pt"
    sha = save_model(path, model)
    assert len(sha) == 64 and [p.name for p in path.parent.iterdir()] == ["difficulty.pt"]
    back = load_model(path)
    assert back.model_id == model.model_id and back.feature_names == NAMES
    assert back.metrics == model.metrics and back.config == model.config
    np.testing.assert_array_equal(score_segments(back, x), score_segments(model, x))
    np.testing.assert_array_equal(score_segments(back, x), score_segments(back, x))
    with pytest.raises(FileNotFoundError, match="difficulty train"):
        load_model(tmp_path / "nothing.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a bcsac difficulty model"):
        load_model(tmp_path / "other.pt")


def test_scoring_checks_its_input(trained: tuple) -> None:
    model, x, _, _ = trained
    with pytest.raises(ValueError, match="expects"):
        score_segments(model, x[:, :3])
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        score_segments(model, bad)
    check_feature_names(model, NAMES)
    with pytest.raises(ValueError, match="other features"):
        check_feature_names(model, NAMES[::-1])


def test_training_needs_both_classes() -> None:
    x, _, keys = _data(50)
    with pytest.raises(ValueError, match="positive and negative"):
        train_model(x, np.zeros(50, np.int8), keys, CFG)
