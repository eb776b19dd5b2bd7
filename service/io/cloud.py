"""What a cloud file reads to, shared by every reader: the points and their colours, and the
error for a file over the caller's point limit."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfr.errors import InputError

COLOUR_NAMES: tuple[tuple[str, str, str], ...] = (("red", "green", "blue"), ("r", "g", "b"))
"""Names of colour properties (PLY) and columns (a text header line), in order of preference."""


@dataclass(frozen=True)
class Cloud:
    """A cloud as read from a file: points float64 [P, 3] in the file's own frame, and colours
    float32 [P, 3] in 0..1 when the file has them (None otherwise)."""

    points: np.ndarray
    colors: np.ndarray | None = None


class TooManyPoints(InputError):
    """The cloud holds (or its header declares) more points than the caller's limit."""

    def __init__(self, count: int | None, limit: int, declared: bool = False):
        amount = f"more than {limit}" if count is None else str(count)
        super().__init__(f"the file {'declares' if declared else 'holds'} {amount} points; "
                         f"the limit is {limit}")
        self.count, self.limit = count, limit


def check_count(count: int, max_points: int | None, declared: bool) -> None:
    """TooManyPoints when ``count`` (declared by a header, or held) is over ``max_points``."""
    if max_points is not None and count > max_points:
        raise TooManyPoints(count, max_points, declared)
