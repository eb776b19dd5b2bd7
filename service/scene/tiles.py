"""A cloud in tiles: its points, its tile plan, each tile's encoding (made when first needed,
least recently used out past a byte budget) and each tile's decoded values (kept, so a re-mesh
decodes nothing it has decoded before)."""
from __future__ import annotations

import dataclasses
import io
import json
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from surfr.core.features import bounds
from surfr.core.sampling import hashed_sample
from surfr.errors import InputError
from surfr.model.lattice import CachedEvaluator, ValueLattice
from surfr.options import TileOptions
from surfr.prepare.checks import MIN_POINTS
from surfr.scene.plan import TileIndex, TilePlan, cell_keys, cells_keys
from surfr.timing import StageTimer

if TYPE_CHECKING:
    from surfr.model.engine import Engine


TILED_FORMAT = "surfr-tiled-encoding-2"
LOCAL_CHUNK = 1 << 20
"""Points moved into the plan's frame at a time (bounded float64 temporaries on a survey)."""


def local_frame(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """float32 [P, 3]: input-frame ``points`` relative to ``origin`` (a tile plan's low
    corner): half the memory of float64, to about a ten-millionth of the cloud's extent."""
    local = np.empty((len(points), 3), dtype=np.float32)
    for begin in range(0, len(points), LOCAL_CHUNK):
        local[begin:begin + LOCAL_CHUNK] = points[begin:begin + LOCAL_CHUNK] - origin
    return local


class TileValues(dict):
    """Each tile's decoded values (tile index → ValueLattice), stored as one blob."""

    @property
    def nbytes(self) -> int:
        return sum(lattice.nbytes for lattice in self.values())

    def to_bytes(self) -> bytes:
        tiles = sorted(self)
        buffer = io.BytesIO()
        np.savez(buffer, tiles=np.array(tiles, dtype=np.int64).reshape(-1, 3),
                 **{f"tile_{i}": np.frombuffer(self[tile].to_bytes(), dtype=np.uint8)
                    for i, tile in enumerate(tiles)})
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> TileValues:
        """What ``to_bytes`` wrote; InputError for anything else."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                return cls({tuple(int(i) for i in tile):
                            ValueLattice.from_bytes(archive[f"tile_{i}"].tobytes())
                            for i, tile in enumerate(archive["tiles"])})
        except InputError:
            raise
        except Exception as error:
            raise InputError(f"not SurfR tile values ({type(error).__name__})") from error


def encoding_from_bytes(data: bytes):
    """An Encoding or a TiledEncoding from the bytes either wrote (its header says which)."""
    from surfr.model.encoding import Encoding  # the encoding module imports the lattice only

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            tiled = json.loads(archive["header"].tobytes().decode()).get("format") == TILED_FORMAT
    except Exception as error:
        raise InputError(f"not a SurfR encoding ({type(error).__name__})") from error
    return TiledEncoding.from_bytes(data) if tiled else Encoding.from_bytes(data)


@dataclass(eq=False)
class TiledEncoding:
    """A cloud reconstructed in tiles: its points (strays left out) as float32 ``local_points``
    relative to ``plan.origin`` (``local_frame``), their ``plan``, and per tile its encoding
    (cached) and decoded values."""

    plan: TilePlan
    local_points: np.ndarray
    model_version: str
    options: TileOptions
    outliers: int = 0
    kept: np.ndarray | None = None
    """Boolean [input points]: which input points ``local_points`` holds (None: all), so the input's
    colours can be matched to them."""
    timings: dict[str, float] = field(default_factory=dict)
    values: TileValues = field(default_factory=lambda: TileValues())
    _encoded: OrderedDict = field(default_factory=OrderedDict, repr=False)
    _span_counts: dict = field(default_factory=dict, repr=False)
    _cores: CoreIndex | None = field(default=None, repr=False)
    _evicted: bool = field(default=False, repr=False)

    def core_index(self) -> CoreIndex:
        """The points grouped by tile core, made on first use."""
        if self._cores is None:
            self._cores = CoreIndex(self.local_points, self.plan)
        return self._cores

    def rows_around(self, tile: TileIndex, reach: int | None = None) -> np.ndarray:
        """Sorted indices of the points in the cores within ``reach`` cores of ``tile``'s
        (None: those its span reaches)."""
        return self.core_index().around(tile, reach)

    def span_rows(self, tile: TileIndex) -> np.ndarray:
        """Sorted indices of the points in the tile's span: those of the cores around it
        (``CoreIndex.span``), so a tile never scans the whole cloud."""
        return self.core_index().span(tile, self.plan, self.local_points)

    def input_points(self, rows: np.ndarray | None = None) -> np.ndarray:
        """float64 input-frame points (of ``rows``; None: all)."""
        local = self.local_points if rows is None else self.local_points[rows]
        return local.astype(np.float64) + self.plan.origin

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The points' input-frame low and high corners."""
        lo, hi = bounds(self.local_points)
        return (lo.astype(np.float64) + self.plan.origin,
                hi.astype(np.float64) + self.plan.origin)

    def tile_cloud(self, tile: TileIndex) -> np.ndarray:
        """The tile's model-frame float32 points: those in its span, an order-independent
        sample of ``max_tile_points`` where there are more."""
        span = self.input_points(self.span_rows(tile))
        keep = min(self.options.max_tile_points, self.plan.kept_count(len(span)))
        if len(span) > keep:
            span = span[hashed_sample(span, keep)]
        return self.plan.normalisation(tile).to_model(span)

    def tile_encoding(self, engine: Engine, tile: TileIndex, timer: StageTimer):
        """The tile's encoding and its kNN index, encoded now unless held."""
        held = self._encoded.get(tile)
        if held is not None:
            self._encoded.move_to_end(tile)
            return held
        with timer.stage("encode"):
            encoding = engine.encode_model_points(self.tile_cloud(tile),
                                                  self.plan.normalisation(tile),
                                                  network=engine.tile_network)
        held = (encoding, engine.lazy_knn(encoding, timer))
        self._encoded[tile] = held
        while (len(self._encoded) > 1 and sum(e.nbytes for e, _ in self._encoded.values())
               > self.options.max_encoded_bytes):
            self._encoded.popitem(last=False)
            self._evicted = True
        return held

    def release_encoding(self, tile: TileIndex) -> None:
        """Let go of one tile's encoding (a tile refined on a job's board is not meshed here
        again)."""
        self._encoded.pop(tile, None)

    def release_encodings(self) -> None:
        """Let go of the tiles' encodings once some had to be let go already (a re-mesh then
        encodes again anyway): the memory goes to the mesh's assembly. A scene whose tiles all
        fit keeps them, so its re-mesh runs no encoder."""
        if self._evicted:
            self._encoded.clear()

    def has_points(self, tile: TileIndex) -> bool:
        """Whether the tile's span holds enough points to encode."""
        if tile not in self._span_counts:
            self._span_counts[tile] = len(self.span_rows(tile))
        return self.plan.kept_count(self._span_counts[tile]) >= MIN_POINTS

    @property
    def nbytes(self) -> int:
        return (self.local_points.nbytes + self.values.nbytes
                + sum(e.nbytes for e, _ in self._encoded.values()))

    def to_bytes(self) -> bytes:
        """An uncompressed ``.npz`` (no pickles): the local points, the plan and the options; the
        tiles are encoded again where they are meshed, and the values are stored on their own
        (``TileValues.to_bytes``)."""
        plan = self.plan
        header = {"format": TILED_FORMAT, "model_version": self.model_version,
                  "outliers": int(self.outliers), "core_side": plan.core_side,
                  "margin_share": plan.margin_share, "spacing": plan.spacing,
                  "tile_spacing": plan.tile_spacing,
                  "slivers": [list(tile) for tile in plan.slivers],
                  "options": dataclasses.asdict(self.options)}
        buffer = io.BytesIO()
        kept = {} if self.kept is None else {"kept": np.packbits(self.kept),
                                             "kept_count": np.array([len(self.kept)])}
        np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
                 local_points=self.local_points, origin=plan.origin,
                 tiles=np.array(plan.tiles, dtype=np.int64).reshape(-1, 3), **kept)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> TiledEncoding:
        """What ``to_bytes`` wrote; InputError for anything else or anything corrupt."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                header = json.loads(archive["header"].tobytes().decode())
                if header.get("format") != TILED_FORMAT:
                    raise InputError(f"tiled encoding format {header.get('format')!r} is not "
                                     f"{TILED_FORMAT}: encode the cloud again")
                points, origin = archive["local_points"], archive["origin"]
                tiles = archive["tiles"]
                kept = None
                if "kept" in archive.files:
                    kept = np.unpackbits(archive["kept"], count=int(archive["kept_count"][0])
                                         ).astype(bool)
                plan = TilePlan(origin=origin, core_side=float(header["core_side"]),
                                margin_share=float(header["margin_share"]),
                                tiles=tuple(tuple(int(i) for i in tile) for tile in tiles),
                                spacing=float(header["spacing"]),
                                tile_spacing=(None if header.get("tile_spacing") is None
                                              else float(header["tile_spacing"])),
                                slivers=tuple(tuple(int(i) for i in tile)
                                              for tile in header.get("slivers", [])))
                options = TileOptions(**header["options"])
        except InputError:
            raise
        except Exception as error:  # zip, npy, JSON and key errors all mean the same
            raise InputError(f"not a SurfR tiled encoding ({type(error).__name__}: "
                             f"{error})") from error
        if (points.dtype != np.float32 or points.ndim != 2 or points.shape[1] != 3
                or not np.isfinite(points).all() or origin.shape != (3,)
                or (kept is not None and int(kept.sum()) != len(points))
                or not np.isfinite(origin).all() or not plan.core_side > 0 or not plan.tiles):
            raise InputError("corrupt SurfR tiled encoding: arrays or plan do not match")
        return cls(plan=plan, local_points=points, model_version=str(header["model_version"]),
                   options=options, outliers=int(header["outliers"]), kept=kept)


class CoreIndex:
    """The cloud's point indices grouped by the tile core holding each point (a stable sort of
    their core keys), so the points around a tile are gathered from its neighbours' groups;
    ``local_points`` are relative to the plan's origin."""

    def __init__(self, local_points: np.ndarray, plan: TilePlan):
        keys = cell_keys(local_points, np.zeros(3), plan.core_side)
        self.order = narrow_rows(np.argsort(keys, kind="stable"))
        sorted_keys = keys[self.order]
        del keys
        self.keys, self.starts = np.unique(sorted_keys, return_index=True)
        self.ends = np.append(self.starts[1:], len(sorted_keys))
        margin = plan.margin_share * plan.span_side
        self.reach = int(np.ceil(margin / plan.core_side - 1e-9))

    def groups(self, tile: TileIndex, reach: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The cores within ``reach`` of ``tile`` that hold points: each one's offset from the
        tile (int64 [3]) and its points' indices."""
        steps = np.arange(-reach, reach + 1)
        offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
        keys = cells_keys(offsets + np.asarray(tile, np.int64))
        found = np.searchsorted(self.keys, keys)
        there = (found < len(self.keys)) & (self.keys[np.minimum(found, len(self.keys) - 1)]
                                            == keys)
        return [(offset, self.order[self.starts[group]:self.ends[group]])
                for offset, group in zip(offsets[there], found[there])]

    def around(self, tile: TileIndex, reach: int | None = None) -> np.ndarray:
        """Sorted indices of the points in ``tile``'s core and in the cores within ``reach``
        of it (None: ``self.reach``, as far as a span reaches beyond its core)."""
        pieces = [rows for _, rows in self.groups(tile, self.reach if reach is None else reach)]
        return sorted_rows(pieces)

    def span(self, tile: TileIndex, plan: TilePlan, local_points: np.ndarray) -> np.ndarray:
        """Sorted indices of the points in ``tile``'s span (``TilePlan.span_points``): a core's
        points lie inside the span along every axis it shares with the tile's core, so only the
        axes along which a neighbouring core lies off it are tested."""
        lo = np.asarray(tile) * plan.core_side - plan.margin_share * plan.span_side  # local
        hi = lo + plan.span_side
        pieces = []
        for offset, rows in self.groups(tile, self.reach):
            for axis in np.flatnonzero(offset):
                coordinate = local_points[rows, axis]
                rows = rows[(coordinate >= lo[axis]) & (coordinate < hi[axis])]
            pieces.append(rows)
        return sorted_rows(pieces)


def sorted_rows(pieces: list[np.ndarray]) -> np.ndarray:
    """int64 indices of ``pieces`` joined and sorted (none: empty)."""
    if not pieces:
        return np.zeros(0, dtype=np.int64)
    return np.sort(np.concatenate(pieces)).astype(np.int64)


def narrow_rows(rows: np.ndarray) -> np.ndarray:
    """Row indices as int32 where they fit (half the memory of a survey's int64 indices)."""
    return rows.astype(np.int32) if len(rows) < 2 ** 31 else rows


class TileFields:
    """Each tile's field (a ``CachedEvaluator`` on its values) for one mesh, made on first use;
    ``commit`` stores what they decoded, so the next tile reads the same values."""

    def __init__(self, engine: Engine, tiled: TiledEncoding, timer: StageTimer):
        self.engine, self.tiled, self.timer = engine, tiled, timer
        self.fields: dict[TileIndex, CachedEvaluator] = {}

    def __getitem__(self, tile: TileIndex) -> CachedEvaluator:
        if tile not in self.fields:
            lattice = self.tiled.values.setdefault(tile, ValueLattice())

            def decode(queries: np.ndarray, tile=tile) -> np.ndarray:
                encoding, knn = self.tiled.tile_encoding(self.engine, tile, self.timer)
                return self.engine.model_sdf(encoding, queries, self.timer, knn)
            self.fields[tile] = CachedEvaluator(lattice, self.engine.values_id, decode)
        return self.fields[tile]

    def commit(self) -> None:
        for tile_field in self.fields.values():
            tile_field.commit()

    @property
    def voxels(self) -> int:
        return sum(f.voxels for f in self.fields.values())

    @property
    def decoded(self) -> int:
        return sum(f.decoded for f in self.fields.values())


def tiled_sdf(engine: Engine, tiled: TiledEncoding, queries: np.ndarray) -> np.ndarray:
    """Signed distances (float64 [Q], input units) of a tiled cloud: each query decoded by the
    tile whose core holds it (its zero level, as tiles are meshed) where that tile has points
    to encode; any other gets its distance to the nearest planned tile, a positive lower
    bound."""
    plan, timer = tiled.plan, StageTimer()
    owners = np.floor((queries - plan.origin) / plan.core_side).astype(np.int64)
    sdf = np.empty(len(queries), dtype=np.float64)
    decoded = np.zeros(len(queries), dtype=bool)
    for owner in np.unique(owners, axis=0):
        rows = np.flatnonzero(np.all(owners == owner, axis=1))
        tile = tuple(int(i) for i in owner)
        if tile not in plan.tiles and not tiled.has_points(tile):
            continue
        encoding, knn = tiled.tile_encoding(engine, tile, timer)
        norm = plan.normalisation(tile)
        values = engine.model_sdf(encoding, norm.to_model(queries[rows]), timer, knn)
        sdf[rows] = values.astype(np.float64) / norm.scale
        decoded[rows] = True
    if not decoded.all():
        lo = plan.origin + np.array(plan.tiles) * plan.core_side
        rest = queries[~decoded]
        gap = np.full(len(rest), np.inf)
        for begin in range(0, len(lo), 256):  # boxes in chunks: bounded temporaries
            box = lo[begin:begin + 256]
            outside = np.maximum(np.maximum(box[None] - rest[:, None], 0.0),
                                 rest[:, None] - box[None] - plan.core_side)
            gap = np.minimum(gap, np.linalg.norm(np.maximum(outside, 0.0), axis=2).min(axis=1))
        sdf[~decoded] = gap
    return sdf
