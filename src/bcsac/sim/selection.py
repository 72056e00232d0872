"""Which segments to simulate: explicit ids, the members of a difficulty bucket, or a whole split,
checked against the dataset before any scene is built."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq

from bcsac.datasets.api import read_table
from bcsac.datasets.io import read_manifest
from bcsac.errors import DataError, RequestError

SPLITS = ("train", "test")
BUCKETS_TABLE = "buckets"
"""The table ``bcsac bucket`` writes: one row per (segment_id, bucket) membership."""


def split_segment_ids(ds: Path | str, split: str) -> list[str]:
    """Sorted segment ids of ``split`` (ValueError for a split name the dataset does not use)."""
    if split not in SPLITS:
        raise RequestError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    table = read_table(ds, "segments", split, columns=["segment_id"])
    return sorted(table["segment_id"].to_pylist())


def check_segments(ds: Path | str, split: str, segment_ids: Sequence[str]) -> list[str]:
    """``segment_ids`` as a list; ValueError naming every id that is not in ``split``."""
    known = set(split_segment_ids(ds, split))
    missing = [s for s in segment_ids if s not in known]
    if missing:
        shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise RequestError(f"{len(missing)} segment id(s) not in split {split!r} of {ds}: {shown}")
    return list(segment_ids)


def bucket_members(ds: Path | str, split: str, bucket: str) -> list[str]:
    """Sorted ids of the ``split`` segments in difficulty bucket ``bucket`` (e.g. ``top10``).

    Reads the manifest's ``buckets`` table (columns ``segment_id``, ``bucket``): its part files of
    ``split``, and those without a split. ValueError when the dataset has no such table (run
    ``bcsac bucket`` first) or no segment of the split is in ``bucket``.
    """
    entry = read_manifest(Path(ds)).get("tables", {}).get(BUCKETS_TABLE)
    if entry is None:
        raise DataError(
            f"{ds} has no difficulty buckets (no {BUCKETS_TABLE!r} table in its manifest); "
            f"run `bcsac bucket {ds}` first"
        )
    files = [f["path"] for f in entry["files"] if f.get("split", split) == split]
    rows = [pq.read_table(Path(ds) / p, columns=["segment_id", "bucket"]) for p in files]
    names = sorted({b for t in rows for b in t["bucket"].to_pylist()})
    members = {
        s for t in rows for s in t.filter(pc.equal(t["bucket"], bucket))["segment_id"].to_pylist()
    }
    members &= set(split_segment_ids(ds, split))
    if not members:
        have = ", ".join(names) or "none"
        raise RequestError(f"no {split} segment of {ds} is in bucket {bucket!r} (buckets: {have})")
    return sorted(members)


def select_segments(
    ds: Path | str,
    split: str,
    segment_ids: Sequence[str] | None = None,
    bucket: str | None = None,
) -> list[str]:
    """The segments to simulate, in order: ``segment_ids`` as given, the members of ``bucket``, or
    (with neither) every segment of ``split``. Every id is checked against the split."""
    if segment_ids is not None and bucket is not None:
        raise RequestError("give segment ids or a bucket, not both")
    if bucket is not None:
        return bucket_members(ds, split, bucket)
    if segment_ids is not None:
        return check_segments(ds, split, segment_ids)
    return split_segment_ids(ds, split)


def find_split(ds: Path | str, segment_id: str, splits: Sequence[str] = SPLITS) -> str:
    """The first of ``splits`` that holds ``segment_id``; ValueError if none does."""
    for split in splits:
        if segment_id in split_segment_ids(ds, split):
            return split
    raise RequestError(f"segment {segment_id!r} is in no split of {ds} ({', '.join(splits)})")
