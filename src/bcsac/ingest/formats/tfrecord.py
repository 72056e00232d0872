"""TFRecord framing, without TensorFlow: the container of Waymo Open Motion Dataset scenarios.

A TFRecord file is a sequence of records, each::

    uint64 length            little-endian
    uint32 masked_crc32c(length bytes)
    byte   data[length]
    uint32 masked_crc32c(data)

with ``masked_crc32c(b) = ((c >> 15) | (c << 17)) + 0xA282EAD8 (mod 2^32)``, ``c`` the CRC-32C
(Castagnoli) of ``b``. A file is recognised by its content, whatever its name: its first 12
bytes are a length and that length's masked CRC (:func:`looks_like_tfrecord`).

:func:`iter_records` streams the records of a file in bounded memory (one record at a time)
and checks both CRCs; a record whose CRC does not match, or a file that ends mid-record, raises
:class:`TFRecordError` with the record's index after the good records before it were yielded.
:func:`record_offsets` reads only the 12-byte headers (seeking over the data), so a big shard
can be split into record ranges for several workers. :func:`write_tfrecord` writes the same
framing (for fixtures and converters).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

import google_crc32c

HEADER_BYTES = 12
"""uint64 length + uint32 masked CRC of the length."""
FOOTER_BYTES = 4
"""uint32 masked CRC of the data."""
_MASK_DELTA = 0xA282EAD8
_U32 = 0xFFFFFFFF
MAX_RECORD_BYTES = 1 << 31
"""A length above this (2 GiB) is taken for garbage, not a record (WOMD scenarios are MBs)."""


class TFRecordError(Exception):
    """A record that cannot be read: ``index`` is its position in the file (from 0)."""

    def __init__(self, index: int, reason: str) -> None:
        super().__init__(f"record {index}: {reason}")
        self.index = index
        self.reason = reason


def masked_crc32c(data: bytes) -> int:
    """The TFRecord checksum of ``data``: its CRC-32C, rotated right by 15 bits, plus a delta."""
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & _U32


def _header(data: bytes) -> bytes:
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length))


def write_tfrecord(path: Path | str, records: Iterable[bytes]) -> int:
    """Write ``records`` to ``path`` in TFRecord framing; returns how many were written."""
    n = 0
    with open(path, "wb") as f:
        for data in records:
            f.write(_header(data))
            f.write(data)
            f.write(struct.pack("<I", masked_crc32c(data)))
            n += 1
    return n


def _read_length(head: bytes, index: int) -> int | None:
    """The data length of the record whose header is ``head`` (None at a clean end of file)."""
    if not head:
        return None
    if len(head) < HEADER_BYTES:
        raise TFRecordError(index, f"the file ends inside the record's header ({len(head)} bytes)")
    (length,) = struct.unpack("<Q", head[:8])
    (crc,) = struct.unpack("<I", head[8:])
    if crc != masked_crc32c(head[:8]) or length > MAX_RECORD_BYTES:
        raise TFRecordError(index, "the length's CRC does not match (not TFRecord framing?)")
    return int(length)


def looks_like_tfrecord(head: bytes) -> bool:
    """Whether a file's first bytes (at least 12) open a TFRecord record."""
    try:
        return len(head) >= HEADER_BYTES and _read_length(head[:HEADER_BYTES], 0) is not None
    except TFRecordError:
        return False


def iter_records(f: BinaryIO, start: int = 0, stop: int | None = None) -> Iterator[bytes]:
    """The data of records ``start .. stop - 1`` (default: to the end) of the open file ``f``,
    read from its current position (the start of record 0, or of record ``start`` when ``f``
    was seeked there with :func:`record_offsets`). Each record's two CRCs are checked."""
    index = start
    while stop is None or index < stop:
        length = _read_length(f.read(HEADER_BYTES), index)
        if length is None:
            return
        data = f.read(length)
        footer = f.read(FOOTER_BYTES)
        if len(data) < length or len(footer) < FOOTER_BYTES:
            raise TFRecordError(index, f"the file ends inside the record ({length} bytes expected)")
        if struct.unpack("<I", footer)[0] != masked_crc32c(data):
            raise TFRecordError(index, "the data's CRC does not match (a corrupt record)")
        yield data
        index += 1


def record_offsets(path: Path | str) -> list[int]:
    """The byte offset of every record of ``path`` (headers checked, data skipped unread)."""
    offsets: list[int] = []
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        position = f.seek(0)
        while position < size:
            f.seek(position)
            length = _read_length(f.read(HEADER_BYTES), len(offsets))
            if length is None:
                break
            end = position + HEADER_BYTES + length + FOOTER_BYTES
            if end > size:
                raise TFRecordError(len(offsets), "the file ends inside the record")
            offsets.append(position)
            position = end
    return offsets
