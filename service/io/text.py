"""Text point clouds (XYZ, PTS, ASCII PLY bodies) parsed in bounded steps, straight from the bytes;
XYZ and PTS clouds with their header line and colour columns (``read_text_cloud``).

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
import logging
import re

import numpy as np

from surfr.colour import unit_colours
from surfr.errors import InputError
from surfr.io.cloud import COLOUR_NAMES, Cloud, TooManyPoints

log = logging.getLogger("surfr.io")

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


# --- XYZ / PTS clouds ------------------------------------------------------------------------

def read_text_cloud(data: bytes | bytearray, fmt: str, max_points: int | None,
                    colours: bool) -> Cloud:
    """The points (and, when ``colours``, the colours: ``surfr.io.formats`` says which columns)
    of an XYZ or PTS text body. InputError for lines that are not a cloud's; TooManyPoints past
    ``max_points``."""
    first = first_data_line(data)
    if first is None:
        raise InputError(f"the .{fmt} file holds no points")
    start, line = first
    words = line.split(b"#")[0].replace(b",", b" ").split()
    names = None
    if len(words) == 1 or not all(_is_number(word) for word in words):
        # a PTS count line (or one word), or a header line naming the columns
        names = [word.decode("ascii", "replace").lstrip("/").lower() for word in words]
        newline = data.find(b"\n", start)
        start = len(data) if newline < 0 else newline + 1
    columns, colour_columns, declared = _text_columns(data, start, fmt, names)
    if not colours:
        colour_columns = []
    try:
        rows, _ = parse_rows(data, start, columns + colour_columns, f".{fmt}", max_points)
    except MoreRowsThanAllowed:
        raise TooManyPoints(None, max_points) from None
    if len(rows) == 0:
        raise InputError(f"the .{fmt} file holds no points")
    points = np.ascontiguousarray(rows[:, :3])
    if not colour_columns:
        return Cloud(points)
    values = rows[:, 3:]
    if declared:
        return Cloud(points, unit_colours(values))
    scale = _colour_scale(values)
    if scale is None:
        log.info("columns %s of the .%s file are not colours (normals?): left out",
                 "-".join(str(c + 1) for c in colour_columns[::2]), fmt)
        return Cloud(points)
    return Cloud(points, unit_colours(values, scale))


def _is_number(word: bytes) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def _text_columns(data: bytes, start: int, fmt: str, names: list[str] | None
                  ) -> tuple[list[int], list[int], bool]:
    """(x y z columns, colour columns, whether a header line named the colours) of a text body
    whose lines start at ``start``; ``names`` are a header line's words (a PTS count: one)."""
    if names is not None and len(names) > 1:
        if not {"x", "y", "z"} <= set(names):
            raise InputError(f"the first line of the .{fmt} file is neither numbers nor a "
                             f"header naming x, y and z columns: {' '.join(names)[:60]!r}")
        for channels in COLOUR_NAMES:
            if set(channels) <= set(names):
                return ([names.index(axis) for axis in "xyz"],
                        [names.index(channel) for channel in channels], True)
        return [names.index(axis) for axis in "xyz"], [], False
    first = first_data_line(data, start)
    count = 0 if first is None else len(first[1].split(b"#")[0].replace(b",", b" ").split())
    if fmt == "pts" and count >= 7:
        return [0, 1, 2], [4, 5, 6], False  # x y z intensity r g b
    return [0, 1, 2], ([3, 4, 5] if count >= 6 else []), False


def _colour_scale(values: np.ndarray) -> int | None:
    """1 or 255 when undeclared columns hold colours (fractions in 0..1, or integers in
    0..255, and not every row a unit vector); None when they hold something else."""
    if len(values) == 0 or not np.all(np.isfinite(values)):
        return None
    if values.min() < 0 or values.max() > 255:
        return None
    if np.all(np.abs(np.linalg.norm(values, axis=1) - 1.0) < 1e-3):
        return None  # normals
    if values.max() <= 1:
        return 1
    return 255 if np.all(values == np.round(values)) else None
