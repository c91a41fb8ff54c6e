"""Chunked float64 BLOB codec for run samples.

A chunk is the raw bytes of a C-contiguous little-endian float64 array (n, ncols)
(``tobytes()``), so values round-trip bit-exactly (NaN payloads and -0.0 included). A run's
samples are the row-wise concatenation of its chunks in ``chunk_index`` order, copied into one
preallocated array (about 50x faster than a row per sample, see notes-perf section 3).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from omniball.server.storage.errors import InvalidRecord, StorageError

SAMPLE_DTYPE = np.dtype("<f8")
Block = npt.NDArray[np.float64]


# One row as queued by the writer's fast path: Python/numpy floats, not yet stacked.
Row = tuple[float, ...]
_FAST_TYPES = frozenset({float, np.float64})


def as_sample_row(value: object, ncols: int) -> Row | None:
    """Fast path for one row (list/tuple of floats or 1-D float array of ncols): a tuple copy.

    Returns None when ``value`` is anything else or its time value is not finite; the caller
    then uses ``as_sample_block``, which gives the precise error. About 4x cheaper than a numpy
    copy for a 20-column row, which matters when a producer appends one row per control tick.
    """
    if isinstance(value, np.ndarray):
        if value.ndim != 1 or value.dtype.kind != "f":
            return None
        value = value.tolist()
    if type(value) is not list and type(value) is not tuple:
        return None
    if len(value) != ncols or not set(map(type, value)) <= _FAST_TYPES:
        return None
    if not math.isfinite(value[0]):
        return None
    return tuple(value)


def rows_to_block(rows: Sequence[Row]) -> Block:
    """Stack fast-path rows into a C-contiguous float64 block (n, ncols)."""
    return np.array(rows, dtype=SAMPLE_DTYPE)


def as_sample_block(field: str, value: object, ncols: int) -> Block:
    """Validate one row (ncols,) or a block (n, ncols) of real numbers; return a private copy.

    The first column is the time axis and must be finite (it indexes the chunks). Other columns
    may hold any float64, NaN included: producers mark missing values (no pose yet, no
    telemetry) with NaN, and a storage error must not stop a run over a diagnostic value.
    The copy is C-contiguous ``<f8`` of shape (n, ncols), so the caller may reuse its buffer.
    """
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, Sequence) and not isinstance(value, str | bytes):
        try:
            arr = np.asarray(value)
        except ValueError as exc:
            raise InvalidRecord(field, value, f"must be a rectangular array ({exc})") from None
    else:
        raise InvalidRecord(field, value, "must be a numpy array or a sequence of numbers")
    if arr.dtype.kind not in "fiu":
        raise InvalidRecord(field, value, f"must hold real numbers (dtype {arr.dtype})")
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != ncols:
        raise InvalidRecord(field, value, f"must have shape (n, {ncols}) or ({ncols},)")
    if arr.shape[0] == 0:
        raise InvalidRecord(field, value, "must hold at least one row")
    block = np.array(arr, dtype=SAMPLE_DTYPE, order="C", copy=True)
    if not np.isfinite(block[:, 0]).all():
        raise InvalidRecord(field, value, "the first (time) column must be finite")
    return block


def cut_chunks(parts: list[Block], chunk_rows: int, *, keep_partial: bool) -> list[Block]:
    """Concatenate ``parts`` (emptied in place) and cut chunks of ``chunk_rows`` rows.

    With ``keep_partial`` the trailing partial chunk stays in ``parts`` for later; otherwise it
    is returned as a shorter last chunk.
    """
    if not parts:
        return []
    rows = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=0)
    parts.clear()
    total = int(rows.shape[0])
    full = total - total % chunk_rows
    chunks = [rows[i : i + chunk_rows] for i in range(0, full, chunk_rows)]
    if full < total:
        if keep_partial:
            parts.append(rows[full:])
        else:
            chunks.append(rows[full:])
    return chunks


def encode_chunk(block: Block) -> tuple[float, int, bytes]:
    """(t0, n, data) of one chunk: t0 is the first row's value of the first column."""
    data = np.ascontiguousarray(block, SAMPLE_DTYPE).tobytes()
    return float(block[0, 0]), int(block.shape[0]), data


def assemble_chunks(chunks: Iterable[Sequence[Any]], total_rows: int, ncols: int) -> Block:
    """Copy ``(n, data)`` chunk rows, in order, into one read-only (total_rows, ncols) array.

    The chunks are consumed one at a time (each BLOB is freed before the next is fetched) into a
    preallocated array; this avoids the page faults of joining a second full-size buffer and
    halves the load time. StorageError if a BLOB length disagrees with its ``n`` or the total.
    """
    out = np.empty((total_rows, ncols), dtype=SAMPLE_DTYPE)
    flat = out.reshape(-1)
    offset = 0
    for i, (n, blob) in enumerate(chunks):
        size = int(n) * ncols
        if len(blob) != size * SAMPLE_DTYPE.itemsize or offset + size > flat.size:
            raise StorageError(f"sample chunk {i}: {len(blob)} bytes, expected {n} rows x {ncols} float64")
        flat[offset : offset + size] = np.frombuffer(blob, dtype=SAMPLE_DTYPE)
        offset += size
    if offset != flat.size:
        raise StorageError(f"sample chunks hold {offset} values, expected {flat.size}")
    out.flags.writeable = False
    return out
