"""Difficulty buckets: Top-N % membership by score percentile thresholds of a reference set.

``thresholds`` turns reference scores into one threshold per bucket: the ``100 - N`` th
percentile with numpy's ``method="higher"`` (the order statistic at rank
``ceil((n - 1) (100 - N) / 100)``, 0-based, of the sorted reference), so every threshold is an
actual reference score. A segment is in ``topN`` when its score is at least that threshold: ties
at a threshold all go in (deterministic, independent of ids or order). With distinct reference
scores, ``topN`` of the reference set itself holds ``n - ceil((n - 1)(1 - N/100))`` segments:
N % of them within one segment.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import pyarrow as pa

from bcsac.errors import RequestError
from bcsac.schema import BUCKETS_SCHEMA

if TYPE_CHECKING:
    from matplotlib.figure import Figure

DEFAULT_TOPS: tuple[float, ...] = (1, 10, 50)
"""The paper's buckets: Top1, Top10, Top50 (plus All)."""
PERCENTILE_METHOD: Literal["higher"] = "higher"
"""numpy percentile method of :func:`thresholds`."""
ALL = "all"


def bucket_name(top: float) -> str:
    """``1 -> "top1"``, ``2.5 -> "top2.5"``."""
    return f"top{float(top):g}"


def _tops(tops: Sequence[float]) -> list[float]:
    out = sorted({float(t) for t in tops})
    bad = [t for t in out if not 0.0 < t < 100.0]
    if bad:
        raise RequestError(f"top percentages must be in (0, 100), not {bad}")
    return out


def thresholds(
    reference_scores: np.ndarray, tops: Sequence[float] = DEFAULT_TOPS
) -> dict[float, float]:
    """Reference scores (M,) -> ``{N: threshold}``: the ``100 - N`` th percentile (method
    ``higher``), so ``score >= threshold`` selects the top N %."""
    ref = np.asarray(reference_scores, np.float64).reshape(-1)
    if ref.size == 0:
        raise ValueError("no reference scores to take percentiles of")
    if not np.isfinite(ref).all():
        raise ValueError("reference scores contain NaN or inf")
    return {t: float(np.percentile(ref, 100.0 - t, method=PERCENTILE_METHOD)) for t in _tops(tops)}


def percentile_of(scores: np.ndarray, reference_scores: np.ndarray) -> np.ndarray:
    """(N,) scores -> (N,) float32: % of reference scores strictly below each score (0 - 100)."""
    ref = np.sort(np.asarray(reference_scores, np.float64).reshape(-1))
    below = np.searchsorted(ref, np.asarray(scores, np.float64), side="left")
    return (100.0 * below / max(len(ref), 1)).astype(np.float32)


def membership(
    scores: np.ndarray, reference_scores: np.ndarray, tops: Sequence[float] = DEFAULT_TOPS
) -> tuple[list[str], np.ndarray]:
    """Bucket names (tops ascending, then ``all``) and (N, B) bool membership."""
    thr = thresholds(reference_scores, tops)
    s = np.asarray(scores, np.float64).reshape(-1)
    names = [bucket_name(t) for t in thr] + [ALL]
    member = np.stack([s >= v for v in thr.values()] + [np.ones(len(s), bool)], axis=1)
    return names, member


def bucket_table(
    segment_ids: np.ndarray,
    scores: np.ndarray,
    reference_scores: np.ndarray,
    tops: Sequence[float] = DEFAULT_TOPS,
) -> pa.Table:
    """Long-format :data:`BUCKETS_SCHEMA` table: one row per (segment, bucket it is in), sorted by
    segment id, then tops ascending, then ``all`` (every segment is in ``all``). Scores and
    reference scores are compared as float32, the table's type."""
    ids = np.asarray(segment_ids).astype(str)
    s = np.asarray(scores, np.float32).reshape(-1)
    reference_scores = np.asarray(reference_scores, np.float32)  # as stored: compare like types
    if len(ids) != len(s):
        raise ValueError(f"{len(ids)} segment ids but {len(s)} scores")
    order = np.argsort(ids, kind="stable")
    ids, s = ids[order], s[order]
    names, member = membership(s, reference_scores, tops)
    row, col = np.nonzero(member)
    pct = percentile_of(s, reference_scores)
    return pa.Table.from_arrays(
        [
            pa.array(ids[row], pa.string()),
            pa.array(np.asarray(names, dtype=object)[col].astype(str), pa.string()),
            pa.array(s[row], pa.float32()),
            pa.array(pct[row], pa.float32()),
        ],
        schema=BUCKETS_SCHEMA,
    )


def _rate(values: np.ndarray) -> float | None:
    return round(float(values.mean()), 6) if len(values) else None


def bucket_summary(
    buckets: Mapping[str, pa.Table],
    labels: Mapping[str, pa.Table] | None = None,
    splits: Sequence[str] | None = None,
    names: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Per split (``splits``, default the keys of ``buckets``) and bucket (``names``, default
    those the tables hold; empty buckets get a row of zeros): segments, labelled segments,
    positives, label rate and its ratio to the split's ``all`` rate (None without labels), and
    the lowest score. ``buckets[split]`` is a :data:`BUCKETS_SCHEMA` table and ``labels[split]``
    a ``difficulty_labels`` table (columns ``segment_id``, ``label``)."""
    rows: list[dict[str, Any]] = []
    for split in splits if splits is not None else list(buckets):
        table = buckets[split]
        lab = (labels or {}).get(split)
        known: dict[str, int] = {}
        if lab is not None and lab.num_rows:
            known = dict(zip(lab["segment_id"].to_pylist(), lab["label"].to_pylist(), strict=True))
        bucket_of = table["bucket"].to_numpy(zero_copy_only=False).astype(str)
        ids = table["segment_id"].to_numpy(zero_copy_only=False).astype(str)
        score = table["score"].to_numpy()
        label = np.array([known.get(i, -1) for i in ids], np.int64)
        all_rate = _rate(label[(bucket_of == ALL) & (label >= 0)])
        for name in sorted(set(bucket_of.tolist()) | set(names or ()), key=_bucket_order):
            here = bucket_of == name
            got = label[here & (label >= 0)]
            rate = _rate(got)
            rows.append(
                {
                    "split": split,
                    "bucket": name,
                    "segments": int(here.sum()),
                    "labelled": int(len(got)),
                    "positives": int(got.sum()),
                    "label_rate": rate,
                    "rate_vs_all": round(rate / all_rate, 4)
                    if rate is not None and all_rate
                    else None,
                    "min_score": round(float(score[here].min()), 6) if here.any() else None,
                }
            )
    return rows


def _bucket_order(name: str) -> float:
    return 1000.0 if name == ALL else float(name[3:])


@dataclass(frozen=True)
class SplitScores:
    """One split's scores for :func:`plot_buckets`; (N,) each."""

    score: np.ndarray
    percentile: np.ndarray
    """% of reference scores below each score."""
    label: np.ndarray
    """1 hard, 0 not, -1 unlabelled."""


def plot_buckets(
    reference_scores: np.ndarray,
    thresholds_by_top: Mapping[float, float],
    splits: Mapping[str, SplitScores],
) -> Figure:
    """Left: histogram of the reference scores (log counts) with the bucket thresholds. Right:
    label rate per reference-percentile decile for each split, the overall rate dashed. Uses no
    pyplot state (save it with ``fig.savefig``)."""
    from matplotlib.figure import Figure  # imported here: matplotlib is slow to import

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax_h, ax_r = fig.subplots(1, 2)
    ref = np.asarray(reference_scores, np.float64)
    ax_h.hist(ref, bins=50, range=(0.0, 1.0), color="0.6", log=True, label="reference")
    for top, thr in thresholds_by_top.items():
        ax_h.axvline(thr, color="C3", lw=1)
        ax_h.text(
            thr,
            ax_h.get_ylim()[1],
            f" {bucket_name(top)}",
            rotation=90,
            va="top",
            fontsize=8,
            color="C3",
        )
    ax_h.set(xlabel="difficulty score", ylabel="segments", title="scores and thresholds")
    width = 0.8 / max(len(splits), 1)
    for k, (name, data) in enumerate(splits.items()):
        decile = np.minimum((np.asarray(data.percentile) // 10).astype(int), 9)
        ok = np.asarray(data.label) >= 0
        count = np.bincount(decile[ok], minlength=10)
        pos = np.bincount(decile[ok], weights=np.asarray(data.label)[ok], minlength=10)
        rate = np.divide(pos, count, out=np.full(10, np.nan), where=count > 0)
        x = np.arange(10) - 0.4 + width * (k + 0.5)
        ax_r.bar(x, rate, width, label=name, color=f"C{k}")
        if ok.any():
            ax_r.axhline(float(np.asarray(data.label)[ok].mean()), color=f"C{k}", ls="--", lw=1)
    ax_r.set_xticks(np.arange(10), [f"{10 * d}-{10 * d + 10}" for d in range(10)], fontsize=7)
    ax_r.set(
        xlabel="score percentile in the reference set (%)",
        ylabel="label rate",
        title="label rate per decile (dashed: overall)",
    )
    ax_r.legend()
    return fig


__all__ = [
    "ALL",
    "DEFAULT_TOPS",
    "PERCENTILE_METHOD",
    "SplitScores",
    "bucket_name",
    "bucket_summary",
    "bucket_table",
    "membership",
    "percentile_of",
    "plot_buckets",
    "thresholds",
]
