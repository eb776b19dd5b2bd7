"""The ``Region`` type: a box to mesh alone, parsed once for the CLI, the API and the engine."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from surfr.errors import InputError


@dataclass(frozen=True)
class Region:
    """An axis-aligned box in the input frame (the upload's coordinates and units)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def parse(cls, value: str | Sequence[float]) -> Region:
        """A region from ``"xmin,ymin,zmin,xmax,ymax,zmax"`` or six numbers; InputError (with
        what to change) when it is not a finite box with maxima above its minima."""
        if isinstance(value, str):
            try:
                value = [float(part) for part in value.split(",")]
            except ValueError:
                raise InputError(f"region {value!r} is not six comma-separated numbers "
                                 "xmin,ymin,zmin,xmax,ymax,zmax") from None
        try:
            numbers = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as error:
            raise InputError(f"the region must be six numbers, got {value!r}") from error
        if numbers.shape != (6,) or not np.isfinite(numbers).all():
            raise InputError("the region must be six finite numbers xmin,ymin,zmin,xmax,ymax,"
                             f"zmax, got {value!r}")
        if np.any(numbers[3:] <= numbers[:3]):
            raise InputError(f"the region's maxima must exceed its minima, got {value!r}")
        return cls(lo=tuple(float(v) for v in numbers[:3]),
                   hi=tuple(float(v) for v in numbers[3:]))

    def corners(self) -> np.ndarray:
        """float64 [2, 3]: the minimum and the maximum corner."""
        return np.array([self.lo, self.hi], dtype=np.float64)

    def __str__(self) -> str:
        """The canonical text form (``repr`` of each float: parses back to the same region)."""
        return ",".join(repr(v) for v in (*self.lo, *self.hi))
