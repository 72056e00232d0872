"""File-level IO of a dataset folder: part files, checksums, atomic publishing, the manifest."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from bcsac.errors import NotFoundError

MANIFEST = "manifest.json"
FORMAT_VERSION = 1
"""Version of the dataset folder layout (manifest + table folders)."""


def sha256_file(path: Path, chunk_bytes: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's bytes, read in bounded chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(chunk_bytes):
            h.update(chunk)
    return h.hexdigest()


def part_dir(root: Path, table: str, split: str) -> Path:
    """``root/<table>/split=<split>``."""
    return root / table / f"split={split}"


def write_part_file(table: pa.Table, path: Path) -> dict[str, Any]:
    """Write one zstd Parquet part file; returns its record (path, rows, bytes, sha256)."""
    pq.write_table(
        table,
        path,
        compression="zstd",
        compression_level=1,
        row_group_size=max(table.num_rows, 1),
        write_statistics=["segment_id"] if "segment_id" in table.column_names else False,
        use_dictionary=[f.name for f in table.schema if pa.types.is_string(f.type)],
    )
    return {
        "path": str(path),
        "rows": table.num_rows,
        "bytes": path.stat().st_size,
        "sha256": sha256_file(path),
    }


def write_parts(
    table: pa.Table, directory: Path, prefix: str, max_rows_per_file: int
) -> list[dict[str, Any]]:
    """Write ``table`` as zstd Parquet files ``<prefix>-NNN.parquet`` of ``max_rows_per_file`` rows.

    Returns one record per file (see :func:`write_part_file`). Writes nothing for an empty table.
    """
    directory.mkdir(parents=True, exist_ok=True)
    return [
        write_part_file(
            table.slice(start, max_rows_per_file), directory / f"{prefix}-{k:03d}.parquet"
        )
        for k, start in enumerate(range(0, table.num_rows, max_rows_per_file))
    ]


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` through a temporary file and an atomic rename."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    os.replace(tmp, path)


def read_manifest(ds: Path) -> dict[str, Any]:
    """Parse ``ds/manifest.json``; raises FileNotFoundError with a clear message if absent."""
    path = Path(ds) / MANIFEST
    if not path.is_file():
        raise NotFoundError(f"{ds} is not a bcsac dataset: {MANIFEST} not found")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def publish_dir(
    staging: Path, target: Path, before_cleanup: Callable[[], None] | None = None
) -> None:
    """Move a finished ``staging`` folder to ``target``, replacing any old one atomically enough.

    The old folder (if any) is renamed aside first, the new one renamed in, then
    ``before_cleanup()`` runs (a stage rewrites the manifest there), then the old is removed, so
    ``target`` is always either the complete old or the complete new folder.
    """
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(target, old)
    os.replace(staging, target)
    if before_cleanup is not None:
        before_cleanup()
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def schema_text(schema: pa.Schema) -> str:
    """Human-readable Arrow schema without the metadata block, for the manifest."""
    return str(schema.remove_metadata())


def schema_version(schema: pa.Schema) -> int:
    """The ``bcsac.schema_version`` in a table schema's metadata."""
    meta = schema.metadata or {}
    return int(meta.get(b"bcsac.schema_version", b"0"))
