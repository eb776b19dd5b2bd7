"""What the encoder made of one cloud (:class:`Encoding`), its bytes, and the per-cell max.

Pure numpy (no onnxruntime): the cache stores and reads encodings without loading a model.
"""
from __future__ import annotations

import io
import json
from dataclasses import dataclass, field

import numpy as np

from surfr.errors import InputError
from surfr.core.features import Normalisation
from surfr.model.lattice import ValueLattice

ENCODING_FORMAT = 4
"""Version of the ``Encoding.to_bytes`` layout; ``from_bytes`` refuses any other (format 3:
compact cell rows and the cell projections of the exact decoder algebra; 4: the count of
outliers left out)."""


def cell_order(ids: np.ndarray, s: int) -> np.ndarray:
    """The stable sort order of cell ids ``ids`` [M] at scale ``s``, sorted as uint16 when the
    s³ cells fit (numpy sorts integers of ≤ 16 bits by radix: ~9× faster than int64 at 200k)."""
    if s ** 3 <= np.iinfo(np.uint16).max + 1:
        ids = ids.astype(np.uint16)
    return np.argsort(ids, kind="stable")


class CellMaxima:
    """The channel-wise max of per-point features over each cell of one scale, accumulated
    chunk by chunk: a sort and one max per cell's run of sorted rows, so the cost is the sort
    plus one pass over the features (onnxruntime's ScatterElements max cost ~8× its arithmetic).

    Features are ReLU outputs (≥ 0), so starting from zeros is exact, and their maxima can be
    taken on their int32 bit patterns.
    """

    def __init__(self, s: int, channels: int):
        self.s = s
        self.maxima = np.zeros((s ** 3, channels), dtype=np.float32)
        self.occupied = np.zeros(s ** 3, dtype=bool)

    def add(self, ids: np.ndarray, features: np.ndarray) -> None:
        """Fold ``features`` [M, C] of points in cells ``ids`` [M] into the maxima."""
        self.fold(*self.chunk_maxima(ids, features, self.s))

    @staticmethod
    def chunk_maxima(ids: np.ndarray, features: np.ndarray,
                     s: int) -> tuple[np.ndarray, np.ndarray]:
        """The cells ``ids`` [M] (at scale ``s``) holds, sorted, and the max of ``features``
        [M, C] over each, as int32 bit patterns: the part of ``add`` that chunks can run side by
        side."""
        order = cell_order(ids, s)
        sorted_ids = ids[order]
        starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
        # Non-negative float32 values order as their int32 bit patterns, and numpy's integer
        # max is vectorised where its float max (NaN-aware) is not: 3-5x faster, same bits.
        features = np.ascontiguousarray(features, dtype=np.float32).view(np.int32)[order]
        # One max per cell's run of rows: np.maximum.reduceat along axis 0 measured 4-20x
        # slower than these contiguous reductions.
        ends = np.r_[starts[1:], len(sorted_ids)]
        chunk_max = np.empty((len(starts), features.shape[1]), dtype=np.int32)
        for row, (start, end) in enumerate(zip(starts.tolist(), ends.tolist())):
            np.max(features[start:end], axis=0, out=chunk_max[row])
        return sorted_ids[starts], chunk_max

    def fold(self, cells: np.ndarray, chunk_max: np.ndarray) -> None:
        """Fold one ``chunk_maxima`` result into the maxima."""
        held = self.maxima.view(np.int32)
        held[cells] = np.maximum(held[cells], chunk_max)
        self.occupied[cells] = True

    def compact(self) -> tuple[np.ndarray, np.ndarray]:
        """(rows [s³] int64: each cell's row, 0 for an empty cell; features [1 + C, channels]:
        row 0 zeros, then the occupied cells in id order)."""
        occupied = np.flatnonzero(self.occupied)
        rows = np.zeros(self.s ** 3, dtype=np.int64)
        rows[occupied] = np.arange(1, len(occupied) + 1)
        features = np.concatenate([np.zeros((1, self.maxima.shape[1]), np.float32),
                                   self.maxima[occupied]])
        return rows, features


@dataclass(eq=False)
class Encoding:
    """What the encoder made of one cloud: all a re-mesh or SDF query needs (what the cache holds).

    ``points`` are the cloud in the model frame (float32 [P, 3]). Per scale of the model card:
    ``point_features[i]`` [P, 64]; ``cell_rows[i]`` [s³] int64, each cell's row in the compact
    per-cell arrays (0: an empty cell, whose row is zeros); ``cell_features[i]`` [1 + C, 128] and
    ``cell_projections[i]`` [1 + C, 594] (the cell share of the decoder's token projections).
    ``outliers`` counts the uploaded points left out as strays (``surfr.prepare.outliers``): the
    cloud as uploaded had ``len(points) + outliers`` points.
    ``values`` are the SDF values decoded so far on the meshing lattice (``surfr.model.lattice``),
    stored beside the encoding by the caches. ``timings`` is informative, not serialised.
    """

    points: np.ndarray
    normalisation: Normalisation
    point_features: list[np.ndarray]
    cell_rows: list[np.ndarray]
    cell_features: list[np.ndarray]
    cell_projections: list[np.ndarray]
    model_version: str
    outliers: int = 0
    network: str = "object"  # the graphs it was encoded with (surfr.model.artifacts.NETWORKS)
    values: ValueLattice = field(default_factory=ValueLattice, compare=False)
    timings: dict[str, float] = field(default_factory=dict, compare=False)

    def arrays(self) -> list[np.ndarray]:
        """Every array of the encoding proper (not the value lattice)."""
        return [self.points, self.normalisation.centre, *self.point_features, *self.cell_rows,
                *self.cell_features, *self.cell_projections]

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays and the decoded values (what a byte-bounded cache counts)."""
        return int(sum(a.nbytes for a in self.arrays())) + self.values.nbytes

    def to_bytes(self) -> bytes:
        """An uncompressed ``.npz`` archive (numpy's own format, no pickles) with a JSON header.

        Lossless and compact (the per-cell arrays hold occupied cells only), so a replica
        reading it from Redis meshes exactly what the replica that encoded it would. The value
        lattice is stored on its own (``ValueLattice.to_bytes``): it grows with every mesh.
        """
        header = {"format": ENCODING_FORMAT, "model_version": self.model_version,
                  "outliers": int(self.outliers),
                  "scale": self.normalisation.scale, "scales": len(self.point_features)}
        if self.network != "object":  # an object's bytes stay as they were
            header["network"] = self.network
        arrays = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
                  "centre": np.asarray(self.normalisation.centre, dtype=np.float64),
                  "points": self.points}
        for i in range(len(self.point_features)):
            arrays[f"point_features_{i}"] = self.point_features[i]
            arrays[f"cell_rows_{i}"] = self.cell_rows[i]
            arrays[f"cell_features_{i}"] = self.cell_features[i]
            arrays[f"cell_projections_{i}"] = self.cell_projections[i]
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Encoding:
        """The encoding ``to_bytes`` wrote; InputError for anything else."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                header = json.loads(archive["header"].tobytes().decode())
                if header.get("format") != ENCODING_FORMAT:
                    raise InputError(f"encoding format {header.get('format')!r} is not "
                                     f"{ENCODING_FORMAT}: encode the cloud again")
                scales = range(int(header["scales"]))
                encoding = cls(
                    points=archive["points"],
                    normalisation=Normalisation(centre=archive["centre"],
                                                scale=float(header["scale"])),
                    point_features=[archive[f"point_features_{i}"] for i in scales],
                    cell_rows=[archive[f"cell_rows_{i}"] for i in scales],
                    cell_features=[archive[f"cell_features_{i}"] for i in scales],
                    cell_projections=[archive[f"cell_projections_{i}"] for i in scales],
                    model_version=str(header["model_version"]),
                    outliers=int(header["outliers"]),
                    network=str(header.get("network", "object")))
        except InputError:
            raise
        except Exception as error:  # zip, npy, JSON and key errors all mean the same to a caller
            raise InputError(f"not a SurfR encoding ({type(error).__name__}: {error})") from error
        encoding.check()
        return encoding

    def check(self) -> None:
        """InputError unless the arrays have the shapes and dtypes an encoding has."""
        num_points = len(self.points)
        per_scale = (self.point_features, self.cell_rows, self.cell_features,
                     self.cell_projections)
        ok = (self.points.dtype == np.float32 and self.points.shape == (num_points, 3)
              and self.normalisation.centre.shape == (3,)
              and np.isfinite(self.normalisation.scale) and self.normalisation.scale > 0
              and len({len(arrays) for arrays in per_scale}) == 1)
        for point, rows, cell, projection in zip(*per_scale):
            ok = ok and point.dtype == np.float32 and point.ndim == 2 and len(point) == num_points
            ok = ok and rows.dtype == np.int64 and rows.ndim == 1
            ok = ok and cell.dtype == np.float32 and cell.ndim == 2
            ok = ok and projection.dtype == np.float32 and projection.ndim == 2
            ok = ok and len(cell) == len(projection) >= 1
            ok = ok and bool(rows.size) and 0 <= rows.min() and rows.max() < len(cell)
        if not ok:
            raise InputError("corrupt SurfR encoding: array shapes or types do not match")
