"""TFRecord framing: CRC-32C against a bitwise reference, round trips, truncation and corruption
(reported with the record index after the good records), header-only offsets and detection."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
import pytest

from bcsac.ingest.formats.tfrecord import (
    HEADER_BYTES,
    TFRecordError,
    iter_records,
    looks_like_tfrecord,
    masked_crc32c,
    record_offsets,
    write_tfrecord,
)


def _crc32c_bitwise(data: bytes) -> int:
    """CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), one bit at a time."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def _mask(crc: int) -> int:
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _records(n: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [rng.bytes(int(rng.integers(0, 3000))) for _ in range(n)]


def test_the_checksum_is_the_masked_crc32c() -> None:
    assert _crc32c_bitwise(b"123456789") == 0xE3069283  # the CRC-32C check value
    for data in [b"", b"123456789", *_records(5, seed=1)]:
        assert masked_crc32c(data) == _mask(_crc32c_bitwise(data))


def test_records_round_trip_and_offsets_point_at_them(tmp_path: Path) -> None:
    records = _records(7)
    path = tmp_path / "scenarios.tfrecord-00000-of-00001"
    assert write_tfrecord(path, records) == 7
    with open(path, "rb") as f:
        assert list(iter_records(f)) == records
    offsets = record_offsets(path)
    assert offsets[0] == 0 and len(offsets) == 7
    with open(path, "rb") as f:  # a worker reads records 3 and 4 only
        f.seek(offsets[3])
        assert list(iter_records(f, start=3, stop=5)) == records[3:5]
    assert looks_like_tfrecord(path.read_bytes()[:HEADER_BYTES])
    assert not looks_like_tfrecord(b"PAR1" + bytes(8)) and not looks_like_tfrecord(b"\x89MCAP0\r\n")


def test_a_corrupt_record_names_its_index_after_the_good_ones(tmp_path: Path) -> None:
    records = _records(4, seed=2)
    path = tmp_path / "a"
    write_tfrecord(path, records)
    data = bytearray(path.read_bytes())
    offsets = record_offsets(path)
    data[offsets[2] + HEADER_BYTES] ^= 0xFF  # one bit of record 2's data
    good: list[bytes] = []
    with pytest.raises(TFRecordError, match="data's CRC") as err:
        good.extend(iter_records(io.BytesIO(bytes(data))))
    assert err.value.index == 2 and good == records[:2]


def test_a_file_that_ends_mid_record_keeps_the_records_before(tmp_path: Path) -> None:
    records = _records(3, seed=3)
    path = tmp_path / "b"
    write_tfrecord(path, records)
    cut = path.read_bytes()[: record_offsets(path)[2] + HEADER_BYTES + 1]
    good: list[bytes] = []
    with pytest.raises(TFRecordError, match="ends inside") as err:
        good.extend(iter_records(io.BytesIO(cut)))
    assert err.value.index == 2 and good == records[:2]
    (tmp_path / "c").write_bytes(cut)
    with pytest.raises(TFRecordError, match="ends inside"):
        record_offsets(tmp_path / "c")


def test_a_bad_length_header_is_not_tfrecord(tmp_path: Path) -> None:
    length = struct.pack("<Q", 10)
    bad = length + struct.pack("<I", masked_crc32c(length) ^ 1) + bytes(14)
    assert not looks_like_tfrecord(bad)
    with pytest.raises(TFRecordError, match="length's CRC") as err:
        list(iter_records(io.BytesIO(bad)))
    assert err.value.index == 0
