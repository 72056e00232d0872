"""Log-format readers and writers: every reader returns :class:`bcsac.schema.RawLog`.

Formats (details and examples in ``docs/formats.md``):

* ``bcsac-mcap``: bcsac's own MCAP layout, JSON messages on ``/bcsac/*`` channels;
* ``bcsac-parquet``: bcsac's own long Parquet layout, ``NAME.{tracks,map,lights}.parquet``;
* ``av2``: Argoverse 2 motion forecasting, ``scenario_<id>.parquet`` + its map archive JSON.

:mod:`.tfrecord` is the TFRecord framing the coming ``womd`` reader (Waymo Open Motion Dataset
scenarios) will read through; it is not a format of its own.

:func:`discover` finds and groups input files, :func:`read_unit` decodes one unit. Readers only
reject what is specific to a format; content checks (NaN, duplicates, missing ego, length) are the
ingest pipeline's.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from bcsac.ingest.errors import RejectedInput
from bcsac.ingest.formats import av2, bcsac_mcap, bcsac_parquet
from bcsac.ingest.formats._common import with_canonical_order
from bcsac.ingest.formats.bcsac_mcap import write_mcap
from bcsac.ingest.formats.bcsac_parquet import write_parquet
from bcsac.ingest.formats.discover import InputUnit, discover
from bcsac.schema import RawLog

__all__ = [
    "FORMATS",
    "InputUnit",
    "discover",
    "read_unit",
    "read_raw_floor",
    "write_mcap",
    "write_parquet",
    "with_canonical_order",
]

FORMATS = (bcsac_mcap.FORMAT, bcsac_parquet.FORMAT, av2.FORMAT)


def _read(unit: InputUnit) -> list[RawLog]:
    paths = [Path(p) for p in unit.paths]
    if unit.format == bcsac_mcap.FORMAT:
        return [bcsac_mcap.read_mcap(paths[0])]
    if unit.format == bcsac_parquet.FORMAT:
        return bcsac_parquet.read_parquet_files(paths)
    if unit.format == av2.FORMAT:
        return [av2.read_av2(paths)]
    raise RejectedInput(f"unknown input format {unit.format!r}; known: {', '.join(FORMATS)}")


def read_unit(unit: InputUnit) -> list[RawLog]:
    """Read and decode one unit; raise :class:`RejectedInput` for any problem with it.

    Logs come back in canonical order (see :func:`with_canonical_order`); one unit may hold
    several logs (``bcsac-parquet``).
    """
    try:
        return _read(unit)
    except OSError as e:
        raise RejectedInput(f"cannot read {e.filename or 'input'}: {e.strerror or e}") from e
    except pa.ArrowException as e:
        raise RejectedInput(f"unreadable Parquet file: {e}") from e


def read_raw_floor(unit: InputUnit) -> int:
    """The benchmark floor: only read and decode the unit's files with the stock libraries.

    ``bcsac-mcap``: stream every record with the mcap reader and ``json.loads`` every message;
    ``bcsac-parquet``: ``pyarrow.parquet.read_table`` every file; ``av2``: ``read_table`` the
    scenario and ``json.load`` the map. Returns the messages / rows (+ JSON documents) decoded.
    """
    paths = [Path(p) for p in unit.paths]
    if unit.format == bcsac_mcap.FORMAT:
        return bcsac_mcap.count_mcap_messages(paths[0])
    if unit.format == bcsac_parquet.FORMAT:
        return bcsac_parquet.count_parquet_rows(paths)
    if unit.format == av2.FORMAT:
        return av2.count_av2_rows(paths)
    raise ValueError(f"unknown input format {unit.format!r}")
