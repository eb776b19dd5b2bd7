"""Points in a JSON body ``{"points": [[x, y, z], ...]}``, parsed as a stream (ijson).

Validating the whole document first (pydantic) builds a Python object per number before the
count is known: 8M points of a 64 MB body cost ~3 GB and ~10 s of held GIL before the limit
refused them. Here the body is read as a stream of events (ijson's C backend, reading
:data:`READ_BYTES` at a time from a view of the body, no copy), each row is checked as it comes
(three finite numbers), rows go into float64 blocks of :data:`BLOCK_ROWS`, and the count limit
stops the parse at the first row past it.
"""
from __future__ import annotations

import re

import ijson
import numpy as np

from surfr.errors import InputError

READ_BYTES = 64 * 1024
BLOCK_ROWS = 65536
_NON_FINITE = re.compile(rb"\b(NaN|-?Infinity)\b")


class MalformedJson(InputError):
    """The body is not JSON at all (a 400, where a JSON of the wrong shape is a 422)."""


class TooManyRows(InputError):
    """The document holds more points than the caller's limit."""


class _View:
    """A file-like reader over a bytes-like object, without copying it whole."""

    def __init__(self, data: bytes | bytearray):
        self._view, self._at = memoryview(data), 0

    def read(self, size: int = -1) -> bytes:
        size = READ_BYTES if size is None or size < 0 else min(size, READ_BYTES)
        chunk = bytes(self._view[self._at:self._at + size])
        self._at += len(chunk)
        return chunk


def read_points_json(data: bytes | bytearray, max_rows: int, key: str = "points") -> np.ndarray:
    """float64 [R, 3] of ``{key: [[x, y, z], ...]}`` (no other member); MalformedJson, InputError
    for another shape or non-finite numbers, TooManyRows past ``max_rows`` rows."""
    blocks: list[np.ndarray] = []
    block: list[float] = []
    rows = width = 0
    seen = False
    item, number = f"{key}.item", f"{key}.item.item"
    try:
        for prefix, event, value in ijson.parse(_View(data), use_float=True):
            if prefix == number:
                if event != "number" or isinstance(value, bool):
                    raise InputError(f"{key}[{rows}]: each point is three numbers")
                block.append(value)
                width += 1
            elif prefix == item:
                if event == "start_array":
                    width = 0
                    continue
                if event != "end_array" or width != 3:
                    raise InputError(f"{key}[{rows}]: each point is three numbers [x, y, z]")
                rows += 1
                if rows > max_rows:
                    raise TooManyRows(f"more than {max_rows} points")
                if len(block) >= 3 * BLOCK_ROWS:
                    blocks.append(np.array(block, dtype=np.float64).reshape(-1, 3))
                    block = []
            elif prefix == key:
                if event not in ("start_array", "end_array"):
                    raise InputError(f"{key}: must be an array of points [[x, y, z], ...]")
                seen = True
            elif prefix == "":
                if event == "map_key" and value != key:
                    raise InputError(f"{value}: unknown member; the body is "
                                     f"{{\"{key}\": [[x, y, z], ...]}}")
                if event not in ("start_map", "map_key", "end_map"):
                    raise InputError(f"the body must be a JSON object {{\"{key}\": [...]}}")
            else:
                raise InputError(f"{key}: must be an array of points [[x, y, z], ...]")
    except ijson.JSONError as error:
        if _NON_FINITE.search(data):
            raise InputError(f"the {key} contain NaN or infinite coordinates: remove them") \
                from None
        if "overflow" in str(error):
            raise InputError(f"the {key} contain numbers beyond float64 (infinite): "
                             "remove them") from None
        raise MalformedJson(f"the body is not valid JSON: {str(error).splitlines()[0]}") \
            from None
    if not seen:
        raise InputError(f"{key}: field required")
    if block:
        blocks.append(np.array(block, dtype=np.float64).reshape(-1, 3))
    return np.concatenate(blocks) if blocks else np.empty((0, 3), dtype=np.float64)
