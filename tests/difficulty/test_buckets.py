"""Buckets: thresholds hold N % of the reference, ties, long format, other percentiles."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from matplotlib.figure import Figure

from bcsac.difficulty.buckets import (
    SplitScores,
    bucket_name,
    bucket_summary,
    bucket_table,
    membership,
    percentile_of,
    plot_buckets,
    thresholds,
)
from bcsac.schema import BUCKETS_SCHEMA, LABELS_SCHEMA


@pytest.mark.parametrize("n", [200, 1000, 1234])
def test_bucket_sizes_hold_n_percent_of_distinct_reference(n: int) -> None:
    scores = np.random.default_rng(n).permutation(n).astype(np.float64) / n
    tops = (1, 5, 10, 25, 50)
    names, member = membership(scores, scores, tops)
    assert names == ["top1", "top5", "top10", "top25", "top50", "all"]
    share = 100.0 * member.sum(axis=0) / n
    np.testing.assert_allclose(share[:-1], tops, atol=0.5)
    assert share[-1] == 100.0
    assert (member[:, :-1] <= member[:, 1:]).all()  # nested: top1 within top5 ... within all


def test_threshold_is_a_reference_score_and_ties_go_in_together() -> None:
    ref = np.r_[np.linspace(0.0, 0.5, 90), np.full(10, 0.9)]  # 10 % tied at the top
    thr = thresholds(ref, (1, 10, 50))
    assert thr[1] == 0.9 and thr[10] == 0.9 and thr[50] in ref
    scores = np.r_[ref, 0.9, 0.95]
    _, member = membership(scores, ref, (1, 10))
    assert member[:, 0].sum() == 12  # every tie at the threshold is in: top1 has 12, not 1
    order = np.random.default_rng(1).permutation(len(scores))
    _, shuffled = membership(scores[order], ref[::-1], (1, 10))
    np.testing.assert_array_equal(shuffled, member[order])  # independent of order


def test_long_format_table() -> None:
    ref = np.arange(100) / 100.0
    ids = np.array(["c", "a", "b"])
    table = bucket_table(ids, np.array([0.995, 0.2, 0.95]), ref)
    assert table.schema.equals(BUCKETS_SCHEMA)
    rows = list(zip(table["segment_id"].to_pylist(), table["bucket"].to_pylist(), strict=True))
    assert rows == [
        ("a", "all"),
        ("b", "top10"),
        ("b", "top50"),
        ("b", "all"),
        ("c", "top1"),
        ("c", "top10"),
        ("c", "top50"),
        ("c", "all"),
    ]
    pct = dict(zip(table["segment_id"].to_pylist(), table["percentile"].to_pylist(), strict=True))
    assert pct == {"a": 20.0, "b": 95.0, "c": 100.0}


def test_other_percentiles_and_bad_tops() -> None:
    ref = np.arange(1000) / 1000.0
    table = bucket_table(np.array(["x", "y"]), np.array([0.96, 0.5]), ref, tops=(5,))
    assert table["bucket"].to_pylist() == ["top5", "all", "all"]
    assert bucket_name(2.5) == "top2.5" and bucket_name(10) == "top10"
    assert set(thresholds(ref, (2.5,))) == {2.5}
    for bad in ((0,), (100,), (-5,)):
        with pytest.raises(ValueError, match="top percentages"):
            thresholds(ref, bad)
    with pytest.raises(ValueError, match="no reference"):
        thresholds(np.zeros(0))


def test_percentile_is_share_strictly_below() -> None:
    ref = np.array([0.1, 0.2, 0.2, 0.4])
    np.testing.assert_allclose(
        percentile_of(np.array([0.05, 0.2, 0.3, 0.5]), ref), [0.0, 25.0, 75.0, 100.0]
    )


def _labels(ids: list[str], label: list[int]) -> pa.Table:
    n = len(ids)
    return pa.table(
        {
            "segment_id": ids,
            "label": pa.array(label, pa.int8()),
            "source": ["user"] * n,
            "collision": pa.nulls(n, pa.bool_()),
            "near_miss": pa.nulls(n, pa.bool_()),
        },
        schema=LABELS_SCHEMA,
    )


def test_summary_counts_and_rates() -> None:
    ref = np.arange(100) / 100.0
    ids = np.array([f"s{i:03d}" for i in range(100)])
    table = bucket_table(ids, ref, ref)
    labels = _labels(list(ids), [int(i >= 90) for i in range(100)])  # the top 10 % are hard
    rows = bucket_summary({"train": table}, {"train": labels})
    by_name = {r["bucket"]: r for r in rows}
    assert [r["bucket"] for r in rows] == ["top1", "top10", "top50", "all"]
    assert by_name["top10"]["segments"] == 10 and by_name["top10"]["label_rate"] == 1.0
    assert by_name["all"]["label_rate"] == 0.1 and by_name["top10"]["rate_vs_all"] == 10.0
    assert by_name["top50"]["positives"] == 10 and by_name["top50"]["labelled"] == 50
    unlabelled = bucket_summary({"test": table}, None)
    assert unlabelled[0]["label_rate"] is None and unlabelled[0]["labelled"] == 0


def test_plot_returns_a_figure() -> None:
    ref = np.random.default_rng(0).random(300)
    label = (ref > 0.8).astype(np.int64)
    fig = plot_buckets(
        ref, thresholds(ref), {"train": SplitScores(ref, percentile_of(ref, ref), label)}
    )
    assert isinstance(fig, Figure) and len(fig.axes) == 2
