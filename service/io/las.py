"""LAS and LAZ clouds, the survey formats, read with laspy (LAZ through its lazrs backend).

Points are read in chunks of :data:`LAS_CHUNK_POINTS` (``laspy.open(...).chunk_iterator``) into
one float64 array sized from the header, so a survey of millions of points is never held twice
(its records and its points); x, y, z come scaled and offset as LAS stores them, so UTM
coordinates keep their millimetres. Colours are read when the point format has them (formats
2, 3, 5, 7, 8, 10): 16-bit, or 8-bit stored in the 16-bit fields (``surfr.colour.unit_colours``);
fields that are all zero (never filled) count as no colours.

A header is checked against the file before anything is allocated: a LAS (uncompressed) file
must hold exactly the records its header declares, and a LAZ stream that ends before them is
truncated. laspy's and lazrs's own errors on a damaged file come back as InputError.
"""
from __future__ import annotations

import io
import logging
import os
from pathlib import Path

import numpy as np

from surfr.colour import unit_colours
from surfr.errors import InputError
from surfr.io.cloud import Cloud, check_count

log = logging.getLogger("surfr.io")

LAS_CHUNK_POINTS = 1_000_000
"""Points decoded per chunk (~34 MB of records in point format 3) while a file is read."""


def read_las(source: str | os.PathLike | bytes | bytearray, max_points: int | None = None,
             colours: bool = True) -> Cloud:
    """The points (float64 [P, 3]) and, when ``colours`` and the point format has them, the
    colours of a LAS or LAZ file (a path, streamed) or of its bytes. InputError for a file that
    is not LAS/LAZ, is truncated or whose header's point count is not what it holds;
    TooManyPoints past ``max_points``."""
    import laspy

    if isinstance(source, (bytes, bytearray, memoryview)):
        size, opened = len(source), io.BytesIO(source)
    else:
        size, opened = os.path.getsize(source), Path(source)
    try:
        with laspy.open(opened) as reader:
            return _read_points(reader, size, max_points, colours)
    except InputError:
        raise
    except MemoryError:
        raise InputError("the LAS/LAZ header declares more points than fit in memory: it is "
                         "corrupt, or the cloud must be split") from None
    except Exception as error:  # laspy, lazrs and numpy raise many types on damaged files
        log.debug("LAS/LAZ read failed", exc_info=True)
        raise InputError(f"not a readable LAS/LAZ file (damaged or truncated?): "
                         f"{str(error)[:200]}") from None


def _read_points(reader, size: int, max_points: int | None, colours: bool) -> Cloud:
    header = reader.header
    count = int(header.point_count)
    kind = "LAZ" if header.are_points_compressed else "LAS"
    check_count(count, max_points, declared=True)
    if not header.are_points_compressed:
        _check_record_bytes(header, size, count)
    has_rgb = colours and "red" in set(header.point_format.dimension_names)
    points = np.empty((count, 3), dtype=np.float64)
    stored = np.empty((count, 3), dtype=np.uint16) if has_rgb else None
    filled = 0
    try:
        for chunk in reader.chunk_iterator(LAS_CHUNK_POINTS):
            end = filled + len(chunk)
            if end > count:
                raise InputError(f"the {kind} file holds more points than the {count} its "
                                 "header declares")
            for axis, name in enumerate("xyz"):
                points[filled:end, axis] = getattr(chunk, name)
            if stored is not None:
                for channel, name in enumerate(("red", "green", "blue")):
                    stored[filled:end, channel] = getattr(chunk, name)
            filled = end
    except InputError:
        raise
    except Exception as error:  # lazrs: the compressed stream ends early or is damaged
        log.debug("%s points failed to decode", kind, exc_info=True)
        raise InputError(f"the {kind} file is truncated or damaged: its header declares {count} "
                         f"points and they could not all be decoded ({str(error)[:120]})"
                         ) from None
    if filled != count:
        raise InputError(f"the {kind} file is truncated: its header declares {count} points, "
                         f"{filled} were read")
    if stored is not None and not stored.any():
        stored = None  # a point format with RGB fields that nobody filled: no colours
    log.debug("read %d %s points%s", count, kind, " with colours" if stored is not None else "")
    return Cloud(points, None if stored is None else unit_colours(stored, 65535))


def _check_record_bytes(header, size: int, count: int) -> None:
    """InputError unless an uncompressed file's point records are the ``count`` its header
    declares: no fewer bytes, and not a whole record more."""
    record = int(header.point_format.size)
    end = size
    if int(getattr(header, "number_of_evlrs", 0) or 0) > 0:
        end = int(header.start_of_first_evlr)  # LAS 1.4 may keep records after the points
    present = end - int(header.offset_to_point_data)
    if present < count * record:
        raise InputError(f"the LAS file is truncated or its header lies: it declares {count} "
                         f"points ({count * record} bytes), the file holds {max(present, 0)} "
                         "bytes of points")
    if present - count * record >= record:
        raise InputError(f"the LAS file holds {present // record} points but its header "
                         f"declares {count}: fix the point count")
