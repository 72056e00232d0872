"""Metrics against hand computation (and scikit-learn when it happens to be installed)."""

from __future__ import annotations

import numpy as np
import pytest

from bcsac.difficulty.evaluate import (
    average_precision,
    average_ranks,
    base_rate,
    binary_metrics,
    brier_score,
    expected_calibration_error,
    roc_auc,
)


def test_average_ranks_share_ties() -> None:
    np.testing.assert_array_equal(average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1, 3.5, 2])


def test_roc_auc_by_hand() -> None:
    # positives 0.35 and 0.8 against negatives 0.1 and 0.4: 3 of 4 pairs ordered
    assert roc_auc(np.array([0, 0, 1, 1]), np.array([0.1, 0.4, 0.35, 0.8])) == 0.75
    # a positive tied with a negative counts one half: (0.5 + 1 + 2) / 4
    assert roc_auc(np.array([0, 1, 0, 1]), np.array([0.5, 0.5, 0.2, 0.9])) == 0.875
    assert roc_auc(np.array([True, False]), np.array([1.0, 0.0])) == 1.0
    assert np.isnan(roc_auc(np.array([1, 1]), np.array([0.2, 0.3])))


def test_average_precision_by_hand() -> None:
    # thresholds 0.9, 0.8, 0.7, 0.1: recall steps 0.5 at precision 1 and 0.5 at precision 2/3
    ap = average_precision(np.array([1, 0, 1, 0]), np.array([0.9, 0.8, 0.7, 0.1]))
    assert ap == pytest.approx(0.5 * 1.0 + 0.5 * 2.0 / 3.0)
    # tied scores enter together: at 0.5 precision 1/2 and recall 1/2, then 2/3 and 1
    ap = average_precision(np.array([1, 0, 1]), np.array([0.5, 0.5, 0.2]))
    assert ap == pytest.approx(0.5 * 0.5 + 0.5 * 2.0 / 3.0)
    assert np.isnan(average_precision(np.array([0, 0]), np.array([0.2, 0.3])))


def test_calibration_by_hand() -> None:
    y = np.array([0, 1, 1, 0])
    p = np.array([0.05, 0.15, 0.95, 0.95])
    # bins 0, 1 and 9: |0 - .05| + |1 - .15| + 2 |.5 - .95|, over 4 rows
    assert expected_calibration_error(y, p) == pytest.approx((0.05 + 0.85 + 0.9) / 4)
    assert expected_calibration_error(np.array([1]), np.array([1.0])) == 0.0  # p = 1: last bin
    assert base_rate(y) == 0.5
    assert brier_score(y, p) == pytest.approx(np.mean((p - y) ** 2))
    with pytest.raises(ValueError, match="probabilities"):
        expected_calibration_error(y, p + 1.0)


def test_bad_inputs_and_json_block() -> None:
    with pytest.raises(ValueError, match="0 or 1"):
        roc_auc(np.array([0, 2]), np.array([0.1, 0.2]))
    with pytest.raises(ValueError, match="length"):
        roc_auc(np.array([0, 1]), np.array([0.1]))
    block = binary_metrics(np.array([1, 1]), np.array([0.2, 0.4]))
    assert block["roc_auc"] is None and block["n"] == 2 and block["positives"] == 2


def test_against_sklearn_if_installed() -> None:
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    y = rng.random(500) < 0.2
    p = np.round(np.clip(0.3 * y + rng.random(500) * 0.7, 0, 1), 2)  # many ties
    assert roc_auc(y, p) == pytest.approx(metrics.roc_auc_score(y, p))
    assert average_precision(y, p) == pytest.approx(metrics.average_precision_score(y, p))
