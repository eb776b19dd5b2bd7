"""Text point clouds (XYZ, PTS, ASCII PLY bodies) parsed in bounded steps, straight from the bytes.

A text body is read in windows of at most :data:`TEXT_CHUNK_BYTES` that end on a newline, each
parsed by one ``np.loadtxt`` call into a small array: numpy holds the GIL during one call, so
the windows' size bounds how long another thread (a server's event loop) waits, whatever the
lines look like — a 60 MB body that is one line is refused after one window (no line may be
longer than a window), and one of 60M newlines costs 470 short calls instead of two 480 MB
offset arrays. Nothing proportional to the number of lines is allocated besides the points
themselves, and the point limit is applied window by window, so a body holding more points is
refused as soon as its rows pass the limit.
"""
from __future__ import annotations

import io
import re

import numpy as np

from surfr.errors import InputError

TEXT_CHUNK_BYTES = 128 * 1024
"""Bytes of text per ``np.loadtxt`` call, and the longest line accepted (a point's line is tens
of bytes; a PLY vertex line with many properties a few hundred). Measured on this (loaded)
machine: another thread waits at most ~5 ms per window of 30-byte lines."""

SCAN_BYTES = 4 * 2 ** 20
"""Bytes per C-level scan (``bytes.count``, a regex search) between two GIL releases."""

_NON_SPACE = re.compile(rb"\S")


class MoreRowsThanAllowed(InputError):
    """A text body holds more point lines than the caller's limit (``max_rows``)."""


def parse_rows(data: bytes | bytearray, start: int, columns: list[int], what: str,
               max_rows: int | None = None, lines: int | None = None
               ) -> tuple[np.ndarray, int]:
    """(float64 rows [R, len(columns)] of ``columns``, offset just past the last line read) of
    the text lines of ``data`` from ``start``: all of them, or exactly the first ``lines`` lines
    (blank and comment lines count as lines there, and are skipped; the caller compares R with
    ``lines``). Commas count as spaces, ``#`` starts a comment. InputError for a line that is
    not numbers or longer than TEXT_CHUNK_BYTES; MoreRowsThanAllowed past ``max_rows`` rows."""
    parts: list[np.ndarray] = []
    rows, seen_lines, position, end = 0, 0, start, len(data)
    while position < end and (lines is None or seen_lines < lines):
        stop = min(position + TEXT_CHUNK_BYTES, end)
        if stop < end:
            newline = data.rfind(b"\n", position, stop)
            if newline < 0:
                raise InputError(f"a {what} line is longer than {TEXT_CHUNK_BYTES} bytes: "
                                 "not a point cloud's text (one point per line)")
            stop = newline + 1
        in_window = data.count(b"\n", position, stop) + (stop == end and data[stop - 1:stop]
                                                         != b"\n")
        if lines is not None and seen_lines + in_window >= lines:
            stop = _after_line(data, position, stop, lines - seen_lines)
            in_window = lines - seen_lines
        seen_lines += in_window
        window = data[position:stop].replace(b",", b" ")
        position = stop
        if not window.strip():
            continue
        try:
            parsed = np.loadtxt(io.BytesIO(window), dtype=np.float64, usecols=columns, ndmin=2,
                                comments="#")
        except (ValueError, UnicodeDecodeError) as error:
            raise InputError(f"{what} lines must hold numbers, x y z first: "
                             f"{str(error)[:200]}") from None
        rows += len(parsed)
        if max_rows is not None and rows > max_rows:
            raise MoreRowsThanAllowed(f"more {what} lines than the limit of {max_rows}")
        parts.append(parsed)
    points = (np.concatenate(parts) if parts
              else np.empty((0, len(columns)), dtype=np.float64))
    return points, position


def _after_line(data: bytes | bytearray, start: int, stop: int, count: int) -> int:
    """Offset just past the ``count``-th line from ``start`` (within ``data[start:stop]``)."""
    ends = np.flatnonzero(np.frombuffer(memoryview(data)[start:stop], dtype=np.uint8) == 10)
    return start + int(ends[count - 1]) + 1 if count <= len(ends) else stop


def first_data_line(data: bytes | bytearray, start: int = 0, max_lines: int = 10_000
                    ) -> tuple[int, bytes] | None:
    """(offset, stripped bytes) of the first line from ``start`` that is neither blank nor a
    comment, among the first ``max_lines`` lines (each at most TEXT_CHUNK_BYTES long)."""
    position = start
    for _ in range(max_lines):
        if position >= len(data):
            return None
        newline = data.find(b"\n", position, position + TEXT_CHUNK_BYTES + 1)
        if newline < 0 and len(data) - position > TEXT_CHUNK_BYTES:
            raise InputError(f"a line is longer than {TEXT_CHUNK_BYTES} bytes: not a point "
                             "cloud's text (one point per line)")
        end = len(data) if newline < 0 else newline
        line = bytes(data[position:end]).strip()
        if line and not line.startswith(b"#"):
            return position, line
        if newline < 0:
            return None
        position = newline + 1
    return None


def has_text_after(data: bytes | bytearray, start: int) -> bool:
    """Whether anything but whitespace follows ``start`` (scanned in SCAN_BYTES steps)."""
    for position in range(start, len(data), SCAN_BYTES):
        if _NON_SPACE.search(data, position, min(position + SCAN_BYTES, len(data))):
            return True
    return False
