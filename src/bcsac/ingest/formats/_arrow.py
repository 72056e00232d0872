"""Arrow -> numpy conversions shared by the readers: whole columns at once, strings as codes.

String columns never become numpy arrays of Python strings per row: they are dictionary-encoded
(or read as dictionaries from Parquet) and come back as int32 codes into a small array of
distinct names (see :func:`string_codes`).
"""

from __future__ import annotations

from typing import Any, TypeAlias

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

Column: TypeAlias = pa.Array | pa.ChunkedArray

STRING_DICTIONARY = pa.dictionary(pa.int32(), pa.string())
"""The type every string column is converted to before :func:`string_codes`."""


def floats(column: Column) -> np.ndarray:
    """A float column as one numpy array (float32 stays float32), null as NaN."""
    if column.null_count:
        column = pc.fill_null(column, np.nan)
    return np.asarray(column.to_numpy(zero_copy_only=False))


def ints(column: Column) -> np.ndarray:
    """An integer column (without nulls) as one int64 numpy array."""
    return np.asarray(column.to_numpy(), np.int64)


def bools(column: Column) -> np.ndarray:
    """A bool column as a numpy bool array, null as False."""
    if column.null_count:
        column = pc.fill_null(column, False)
    return np.asarray(column.to_numpy(zero_copy_only=False), bool)


def as_string_dictionary(column: Column) -> pa.ChunkedArray:
    """Any castable column as ``dictionary<int32, string>`` (a no-op for such a column)."""
    if pa.types.is_dictionary(column.type):
        out = column if column.type == STRING_DICTIONARY else pc.cast(column, STRING_DICTIONARY)
    else:
        strings = column if column.type == pa.string() else pc.cast(column, pa.string())
        out = strings.dictionary_encode()
    return out if isinstance(out, pa.ChunkedArray) else pa.chunked_array([out])


def string_codes(column: Column, null_name: str = "") -> tuple[np.ndarray, np.ndarray]:
    """A string column -> (int32 code of each row, names) with ``names[codes]`` the column and
    nulls read as ``null_name``. ``names`` is the column's small dictionary: unsorted, and it may
    repeat a name (``null_name``); :func:`_common.distinct_codes` sorts and merges if needed."""
    chunks = as_string_dictionary(column).unify_dictionaries().chunks
    if not chunks:
        return np.zeros(0, np.int32), np.zeros(0, np.str_)
    dictionary = chunks[0].dictionary.to_numpy(zero_copy_only=False).astype(np.str_)
    n = len(dictionary)
    if any(c.null_count for c in chunks):
        chunks = [pc.fill_null(c.indices, n) for c in chunks]
        dictionary = np.append(dictionary, null_name)
    else:
        chunks = [c.indices for c in chunks]
    codes = [np.asarray(c.to_numpy(zero_copy_only=False), np.int32) for c in chunks]
    return codes[0] if len(codes) == 1 else np.concatenate(codes), dictionary


def list_array(values: list[Any], value_type: pa.DataType) -> pa.ListArray:
    """One Python list per message as an Arrow list array; a field that is not a list rejects."""
    array = pa.array(values, pa.list_(value_type))
    if array.null_count:
        raise ValueError("a list field is null")
    return array


def string_list_array(values: list[Any]) -> pa.ListArray:
    """Like :func:`list_array` for strings; non-string entries are taken as ``str(entry)``."""
    try:
        return list_array(values, pa.string())
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return list_array([list(map(str, v)) for v in values], pa.string())
