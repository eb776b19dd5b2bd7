"""The decoded-value cache of one cloud: SDF values the decoder returned, keyed by lattice point.

Every meshing grid (``surfr.mesh.grid``) lies on a lattice of the model frame: voxel ``i`` of a
grid for resolution N sits at ``i · MODEL_EXTENT / N`` exactly, and coarse-to-fine levels halve
N, so resolution 2N's lattice holds every point of N's (and N/2's …). A lattice point is named
by integer coordinates in units of ``MODEL_EXTENT / key_resolution``, where ``key_resolution``
is the finest member ``b · 2^e ≤ KEY_RESOLUTION`` of the resolution's family (``b`` its odd
part): every grid of that family and every coarser level has integer coordinates in that unit.

A :class:`ValueLattice` keeps, per decoder (model version and precision) and family, sorted keys
and their float32 values (family ``POINTS_FAMILY`` holds the SDF at the cloud's own points, keyed
by point index: what ``surfr.mesh.surface_level`` reads); :class:`CachedEvaluator` answers
a grid's voxels from it and asks the decoder only about the rest. The same voxel gets the same
value whichever request evaluated it, so a mesh from cached values is byte-identical to the one
computed afresh.
"""
from __future__ import annotations

import io
import json
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from surfr.errors import InputError

KEY_RESOLUTION = 4096
"""The finest lattice a key can name (voxel MODEL_EXTENT / 4096): regions snap to lattices up to
here, and 16 bits per axis hold every coordinate within the model cube and its padding."""

KEY_BITS = 16
KEY_OFFSET = 1 << (KEY_BITS - 1)
"""Each axis' coordinate is stored as ``coordinate + KEY_OFFSET`` in KEY_BITS bits of an int64."""

POINTS_FAMILY = 0
"""The family (no lattice has key resolution 0) whose keys are indices into the encoding's
points rather than lattice coordinates."""

LATTICE_FORMAT = 1
"""Version of ``ValueLattice.to_bytes``; ``from_bytes`` refuses any other."""

MAX_LEVEL_BYTES = 16 * 2 ** 20
"""Bytes of built levels one cloud keeps (``ValueLattice.remember_level``), least recently used
first out: every resolution family has levels of its own, and a client sliding through the
resolutions would otherwise keep ~1–3 MB for each."""


def key_resolution(resolution: int) -> int:
    """The finest member of ``resolution``'s family (odd part × a power of two) up to
    KEY_RESOLUTION: the lattice unit in which every grid of the family has integer coordinates."""
    if not 1 <= resolution <= KEY_RESOLUTION:
        raise ValueError(f"lattice resolution {resolution} is outside 1..{KEY_RESOLUTION}")
    finest = resolution
    while 2 * finest <= KEY_RESOLUTION:
        finest *= 2
    return finest


def pack_keys(coordinates: np.ndarray) -> np.ndarray:
    """int64 keys of integer lattice coordinates [M, 3] (each within ±KEY_OFFSET)."""
    shifted = np.asarray(coordinates, dtype=np.int64) + KEY_OFFSET
    if shifted.size and (shifted.min() < 0 or shifted.max() >= 1 << KEY_BITS):
        raise ValueError("lattice coordinates outside the key range")
    return (shifted[:, 0] << (2 * KEY_BITS)) | (shifted[:, 1] << KEY_BITS) | shifted[:, 2]


@dataclass
class _Values:
    """Sorted unique keys and the float32 value of each."""

    keys: np.ndarray
    values: np.ndarray


class ValueLattice:
    """Decoded SDF values (model frame) of one cloud, per decoder and lattice family.

    Thread-safe: concurrent meshes of the same cloud read and add at once. ``nbytes`` is what a
    byte-bounded cache counts.
    """

    def __init__(self) -> None:
        self._tables: dict[tuple[str, int], _Values] = {}
        self._levels: OrderedDict[tuple, tuple[object, int]] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return sum(len(table.keys) for table in self._tables.values())

    @property
    def nbytes(self) -> int:
        with self._lock:
            return (sum(t.keys.nbytes + t.values.nbytes for t in self._tables.values())
                    + sum(size for _, size in self._levels.values()))

    def recall_level(self, key: tuple) -> object | None:
        """A level ``remember_level`` kept under ``key``, or None."""
        with self._lock:
            held = self._levels.get(key)
            if held is not None:
                self._levels.move_to_end(key)
        return None if held is None else held[0]

    def remember_level(self, key: tuple, level: object, nbytes: int) -> None:
        """Keep a level built from this lattice's values (``surfr.mesh.level_store.BuiltLevels``: a
        pure function of them and of ``key``) for the next mesh of the cloud; ``nbytes`` counts
        in ``nbytes``, and the least recently used levels go beyond ``MAX_LEVEL_BYTES``. Kept in
        memory only: ``to_bytes`` leaves levels out, since any replica rebuilds one from the
        values without a decoder query."""
        with self._lock:
            self._levels[key] = (level, int(nbytes))
            self._levels.move_to_end(key)
            held = sum(size for _, size in self._levels.values())
            while held > MAX_LEVEL_BYTES and len(self._levels) > 1:
                _, (_, size) = self._levels.popitem(last=False)
                held -= size

    def lookup(self, decoder: str, family: int, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(found [M] bool, values [M] float32, meaningful where found) for int64 ``keys``."""
        with self._lock:
            table = self._tables.get((decoder, family))
        found = np.zeros(len(keys), dtype=bool)
        values = np.zeros(len(keys), dtype=np.float32)
        if table is None or not len(table.keys) or not len(keys):
            return found, values
        position = np.minimum(np.searchsorted(table.keys, keys), len(table.keys) - 1)
        found = table.keys[position] == keys
        values[found] = table.values[position[found]]
        return found, values

    def add(self, decoder: str, family: int, keys: np.ndarray, values: np.ndarray) -> None:
        """Store values of new keys; a key already held keeps its first value."""
        keys = np.asarray(keys, dtype=np.int64)
        values = np.asarray(values, dtype=np.float32)
        if not len(keys):
            return
        keys, first = np.unique(keys, return_index=True)
        values = values[first]
        with self._lock:
            table = self._tables.get((decoder, family))
            if table is None:
                self._tables[(decoder, family)] = _Values(keys, values)
                return
            position = np.searchsorted(table.keys, keys)
            held = table.keys[np.minimum(position, len(table.keys) - 1)] == keys
            keep = ~held
            self._tables[(decoder, family)] = _Values(
                np.insert(table.keys, position[keep], keys[keep]),
                np.insert(table.values, position[keep], values[keep]))

    def to_bytes(self) -> bytes:
        """An uncompressed ``.npz`` (no pickles) with a JSON header naming each table."""
        with self._lock:
            tables = list(self._tables.items())
        header = {"format": LATTICE_FORMAT,
                  "tables": [{"decoder": decoder, "family": family}
                             for (decoder, family), _ in tables]}
        arrays = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)}
        for i, (_, table) in enumerate(tables):
            arrays[f"keys_{i}"] = table.keys
            arrays[f"values_{i}"] = table.values
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> ValueLattice:
        """The lattice ``to_bytes`` wrote; InputError for anything else."""
        lattice = cls()
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                header = json.loads(archive["header"].tobytes().decode())
                if header.get("format") != LATTICE_FORMAT:
                    raise InputError(f"value lattice format {header.get('format')!r} is not "
                                     f"{LATTICE_FORMAT}")
                for i, entry in enumerate(header["tables"]):
                    keys, values = archive[f"keys_{i}"], archive[f"values_{i}"]
                    if (keys.dtype != np.int64 or values.dtype != np.float32
                            or keys.shape != values.shape or keys.ndim != 1
                            or np.any(np.diff(keys) <= 0)):
                        raise InputError("corrupt value lattice: keys and values do not match")
                    lattice._tables[(str(entry["decoder"]), int(entry["family"]))] = (
                        _Values(keys, values))
        except InputError:
            raise
        except Exception as error:  # zip, npy, JSON and key errors all mean the same here
            raise InputError(f"not a SurfR value lattice ({type(error).__name__}: {error})") \
                from error
        return lattice


class CachedEvaluator:
    """A meshing ``evaluate(grid, flat_index)`` that answers from a :class:`ValueLattice` and
    runs ``decode`` (model-frame float32 positions [M, 3] → SDF [M]) only on voxels it lacks.

    New values are kept aside and stored by ``commit`` once the mesh is done (one merge per mesh
    instead of one per decoder call). ``voxels`` counts the voxels asked, ``decoded`` those the
    decoder ran on.
    """

    def __init__(self, lattice: ValueLattice | None, decoder: str,
                 decode: Callable[[np.ndarray], np.ndarray]):
        self.lattice = lattice
        self.decoder = decoder
        self.decode = decode
        self.voxels = 0
        self.decoded = 0
        self._new: list[tuple[int, np.ndarray, np.ndarray]] = []

    @property
    def field_id(self) -> str:
        """Names the field this evaluator answers (what levels built on it are kept under)."""
        return self.decoder

    def __call__(self, grid, flat_index: np.ndarray) -> np.ndarray:
        flat_index = np.asarray(flat_index)
        if grid.family is None:
            self.voxels += len(flat_index)
            self.decoded += len(flat_index)
            return np.asarray(self.decode(grid.positions(flat_index)), dtype=np.float32)
        return self._answer(grid.family, grid.keys(flat_index),
                            lambda rows: grid.positions(flat_index[rows]))

    def at_points(self, index: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """The SDF at the cloud's points ``index`` (int64 [M], into the encoding's points),
        whose model-frame positions are ``positions`` [M, 3]: from the lattice's
        ``POINTS_FAMILY`` where held, decoded (and committed later) where not."""
        positions = np.asarray(positions)
        return self._answer(POINTS_FAMILY, np.asarray(index, dtype=np.int64),
                            lambda rows: positions[rows])

    def _answer(self, family: int, keys: np.ndarray,
                positions_of: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Values of ``keys`` in ``family``: the lattice's where held, the decoder's at
        ``positions_of(rows)`` (model-frame positions of those rows of ``keys``) for the rest,
        kept for ``commit``. Without a lattice every key is decoded."""
        self.voxels += len(keys)
        if self.lattice is None:
            self.decoded += len(keys)
            return np.asarray(self.decode(positions_of(np.arange(len(keys)))), dtype=np.float32)
        found, values = self.lattice.lookup(self.decoder, family, keys)
        missing = np.flatnonzero(~found)
        if len(missing):
            values[missing] = self.decode(positions_of(missing))
            self.decoded += len(missing)
            self._new.append((family, keys[missing], values[missing]))
        return values

    def commit(self) -> int:
        """Store the values decoded so far in the lattice; the number stored."""
        stored = 0
        if self.lattice is not None:
            for family in {family for family, _, _ in self._new}:
                parts = [(k, v) for f, k, v in self._new if f == family]
                self.lattice.add(self.decoder, family, np.concatenate([k for k, _ in parts]),
                                 np.concatenate([v for _, v in parts]))
                stored += sum(len(k) for k, _ in parts)
        self._new.clear()
        return stored


class MeanEvaluator:
    """The mean of several :class:`CachedEvaluator`'s answers (a test-time ensemble): member
    ``i``'s values are multiplied by ``factors[i]`` (its model units into the first member's)
    before averaging. Each member keeps its own values under its own decoder name, so an
    ensemble reuses whatever a smaller ensemble or the single model (the first member) decoded
    for the same voxels. ``voxels`` counts the voxels asked, ``decoded`` the decoder queries
    of all members."""

    def __init__(self, members: list[CachedEvaluator], factors: list[float]):
        self.members = members
        self.factors = factors

    @property
    def field_id(self) -> str:
        return "mean(" + ", ".join(member.field_id for member in self.members) + ")"

    @property
    def voxels(self) -> int:
        return self.members[0].voxels

    @property
    def decoded(self) -> int:
        return sum(member.decoded for member in self.members)

    def decode(self, positions: np.ndarray) -> np.ndarray:
        """The mean at model-frame ``positions`` [M, 3] off the lattice (not cached)."""
        return self._mean([np.asarray(member.decode(positions), dtype=np.float32)
                           for member in self.members])

    def _mean(self, answers: list[np.ndarray]) -> np.ndarray:
        total = np.zeros(len(answers[0]), dtype=np.float64)
        for answer, factor in zip(answers, self.factors):
            total += answer.astype(np.float64) * factor
        return (total / len(answers)).astype(np.float32)

    def __call__(self, grid, flat_index: np.ndarray) -> np.ndarray:
        return self._mean([member(grid, flat_index) for member in self.members])

    def at_points(self, index: np.ndarray, positions: np.ndarray) -> np.ndarray:
        return self._mean([member.at_points(index, positions) for member in self.members])

    def commit(self) -> int:
        return sum(member.commit() for member in self.members)
