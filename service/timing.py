"""Stage timings: one small timer object that the engine and meshing both add to."""
from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class StageTimer:
    """Seconds per named stage, summed over every time a stage runs (wall-clock,
    ``time.perf_counter``)."""

    def __init__(self) -> None:
        self._seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block and add it to ``name``."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, time.perf_counter() - start)

    def add(self, name: str, seconds: float) -> None:
        self._seconds[name] = self._seconds.get(name, 0.0) + seconds

    def get(self, name: str) -> float:
        return self._seconds.get(name, 0.0)

    def as_dict(self) -> dict[str, float]:
        """A copy: stage name → seconds, in the order stages first ran."""
        return dict(self._seconds)
