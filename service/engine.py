"""The CPU engine: the two ONNX graphs, encodings, signed distances and meshes.

A cloud is encoded once (``Engine.encode``) into an :class:`Encoding`, which holds everything a
signed-distance query or a mesh at any resolution needs; the service caches it. Graphs come from
``model_artifacts`` (package data) unless a folder is given, and are refused when their sha256
differs from the model card's. The runtime never imports torch.
"""
from __future__ import annotations

import hashlib
import importlib.resources
import io
import json
import logging
import time
from dataclasses import dataclass, field
from importlib.resources.abc import Traversable
from pathlib import Path

import numpy as np
import onnxruntime as ort
import trimesh

from service import meshing
from service.errors import InputError, NoSurfaceError
from service.features import InCellKNN, Normalisation

log = logging.getLogger("surfr.engine")

MIN_POINTS = 16
DECODE_BATCH = 4096
"""Queries per decoder run (DESIGN §5: 4k–8k). A run's overhead is microseconds against ~12 GFLOP
of work, so the size matters only for cache use: 4096 was 3–8 % faster than 8192 without thread
spinning, 16384 and 2048 ~9 % slower (bench/NOTES.md, speed log 2). kNN is queried per batch, not
for all queries at once, which measured within 4 % and keeps memory bounded for large ``sdf``
requests."""

COLLINEAR_RATIO = 1e-6
"""A cloud whose second principal standard deviation is below this share of the first is a line."""

ENCODING_FORMAT = 2
"""Version of the ``Encoding.to_bytes`` layout; ``from_bytes`` refuses any other."""


class ModelIntegrityError(RuntimeError):
    """The model artifacts are missing, unreadable, or differ from what the model card records."""


@dataclass(eq=False)
class Encoding:
    """What the encoder made of one cloud: all a re-mesh or SDF query needs (what the cache holds).

    ``points`` are the cloud in the model frame (float32 [P, 3]); ``point_features[i]`` [P, 64]
    and ``cell_features[i]`` [s³, 128] belong to the i-th scale of the model card. ``timings``
    (seconds per stage of ``Engine.encode``) is informative and not serialised.
    """

    points: np.ndarray
    normalisation: Normalisation
    point_features: list[np.ndarray]
    cell_features: list[np.ndarray]
    model_version: str
    timings: dict[str, float] = field(default_factory=dict, compare=False)

    def to_bytes(self) -> bytes:
        """An uncompressed ``.npz`` archive (numpy's own format, no pickles) with a JSON header.

        Lossless and compact: cell features are stored as the occupied rows and their indices
        (empty cells are exactly zero, and at scale 16 most of the 4096 cells are empty), so an
        encoding costs its point features plus little more; a replica reading it from Redis
        meshes exactly what the replica that encoded it would.
        """
        header = {"format": ENCODING_FORMAT, "model_version": self.model_version,
                  "scale": self.normalisation.scale, "scales": len(self.point_features),
                  "cells": [len(cell) for cell in self.cell_features]}
        arrays = {"header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
                  "centre": np.asarray(self.normalisation.centre, dtype=np.float64),
                  "points": self.points}
        for i, (point, cell) in enumerate(zip(self.point_features, self.cell_features)):
            occupied = np.flatnonzero(cell.any(axis=1)).astype(np.int32)
            arrays[f"point_features_{i}"] = point
            arrays[f"occupied_cells_{i}"] = occupied
            arrays[f"cell_features_{i}"] = cell[occupied]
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
                scales = int(header["scales"])
                cell_features = []
                for i, num_cells in enumerate(header["cells"]):
                    rows = archive[f"cell_features_{i}"]
                    cell = np.zeros((int(num_cells), rows.shape[1]), dtype=rows.dtype)
                    cell[archive[f"occupied_cells_{i}"]] = rows
                    cell_features.append(cell)
                encoding = cls(
                    points=archive["points"],
                    normalisation=Normalisation(centre=archive["centre"],
                                                scale=float(header["scale"])),
                    point_features=[archive[f"point_features_{i}"] for i in range(scales)],
                    cell_features=cell_features,
                    model_version=str(header["model_version"]))
        except InputError:
            raise
        except Exception as error:  # zip, npy, JSON and key errors all mean the same to a caller
            raise InputError(f"not a SurfR encoding ({type(error).__name__}: {error})") from error
        encoding._check()
        return encoding

    def _check(self) -> None:
        """InputError unless the arrays have the shapes and dtypes an encoding has."""
        num_points = len(self.points)
        ok = (self.points.dtype == np.float32 and self.points.shape == (num_points, 3)
              and self.normalisation.centre.shape == (3,)
              and np.isfinite(self.normalisation.scale) and self.normalisation.scale > 0
              and len(self.point_features) == len(self.cell_features))
        for point, cell in zip(self.point_features, self.cell_features):
            ok = ok and point.dtype == np.float32 and point.ndim == 2 and len(point) == num_points
            ok = ok and cell.dtype == np.float32 and cell.ndim == 2
        if not ok:
            raise InputError("corrupt SurfR encoding: array shapes or types do not match")

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays (what a cache bounded in bytes should count)."""
        return int(self.points.nbytes + self.normalisation.centre.nbytes
                   + sum(a.nbytes for a in self.point_features)
                   + sum(a.nbytes for a in self.cell_features))


@dataclass(eq=False)
class MeshResult:
    """A mesh in the input frame: float64 vertices [V, 3], int64 faces [F, 3] with outward
    normals (counter-clockwise seen from outside), and the seconds each meshing stage took."""

    vertices: np.ndarray
    faces: np.ndarray
    timings: dict[str, float]
    num_queries: int = 0
    """Decoder queries evaluated (voxels near the points)."""

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces, process=False)


def default_artifacts() -> Traversable:
    """The graphs shipped as package data (``model_artifacts``)."""
    return importlib.resources.files("model_artifacts")


DECODER_GRAPHS = {"fp32": "decoder", "int8": "decoder_int8"}
"""The model card's graph for each decoder precision (int8: ``python -m export.quantize``)."""


def load_artifacts(artifacts: Path | Traversable | None = None,
                   names: tuple[str, ...] = ("encoder", "decoder")) -> tuple[dict, dict[str, bytes]]:
    """The model card and the bytes of the graphs it names ``names``, after checking each sha256
    against the card.

    Raises ModelIntegrityError when the card lacks a graph, a file is missing or a hash differs.
    """
    root = default_artifacts() if artifacts is None else artifacts
    card_file = root / "model.json"
    if not card_file.is_file():
        raise ModelIntegrityError(
            f"no model card at {card_file}: export the model first "
            "(python -m export --checkpoint runs/shipped/checkpoint.pt --out model_artifacts)")
    try:
        card = json.loads(card_file.read_text())
        listed = card["graphs"]
        missing = [name for name in names if name not in listed]
        graphs_on_card = {name: listed[name] for name in names if name in listed}
    except (ValueError, KeyError, TypeError) as error:
        raise ModelIntegrityError(f"unreadable model card {card_file}: {error}") from error
    if missing:
        raise ModelIntegrityError(
            f"the model card {card_file} lists no {', '.join(missing)} graph: export it first "
            "(python -m export.quantize makes the int8 decoder)")
    graphs = {}
    for name, entry in graphs_on_card.items():
        graph_file = root / entry["file"]
        if not graph_file.is_file():
            raise ModelIntegrityError(f"the {name} graph {graph_file} is missing")
        data = graph_file.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise ModelIntegrityError(
                f"the {name} graph {graph_file} has sha256 {digest}, but the model card records "
                f"{entry['sha256']}: the file is corrupt or was replaced; reinstall or re-export "
                "the model artifacts")
        graphs[name] = data
    return card, graphs


def as_xyz(values: object, what: str) -> np.ndarray:
    """``values`` as float64 [N, 3], or InputError naming ``what`` ("points", "queries")."""
    try:
        values = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(f"the {what} are not numbers: {error}") from error
    if values.ndim != 2 or values.shape[1] != 3:
        raise InputError(f"the {what} must be an array of shape [N, 3], got {values.shape}")
    return values


def check_points(points: object) -> np.ndarray:
    """The cloud as float64 [P, 3], or InputError saying what is wrong with it."""
    points = as_xyz(points, "points")
    if len(points) < MIN_POINTS:
        raise InputError(f"the cloud has {len(points)} points; at least {MIN_POINTS} are needed")
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise InputError(f"{int(bad.sum())} of {len(points)} points have NaN or infinite "
                         "coordinates: remove them")
    with np.errstate(over="ignore"):
        largest = float(np.ptp(points, axis=0).max())
    if not largest > 0.0:
        raise InputError("the cloud has zero extent: all points are equal")
    if not np.isfinite(largest):
        raise InputError("the cloud's extent overflows float64: rescale its coordinates")
    unit = (points - points.mean(axis=0)) / largest
    spread = np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(unit, rowvar=False)), 0.0))
    if spread[1] <= COLLINEAR_RATIO * spread[2]:
        raise InputError("the points are collinear: a line has no surface to reconstruct")
    return points


def parse_region(region: object) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) input-frame corners of a region given as (xmin, ymin, zmin, xmax, ymax, zmax)."""
    try:
        values = np.asarray(region, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as error:
        raise InputError(f"the region must be six numbers, got {region!r}") from error
    if values.shape != (6,) or not np.isfinite(values).all():
        raise InputError(f"the region must be six finite numbers xmin,ymin,zmin,xmax,ymax,zmax, "
                         f"got {region!r}")
    lo, hi = values[:3], values[3:]
    if np.any(hi <= lo):
        raise InputError(f"the region's maxima must exceed its minima, got {region!r}")
    return lo, hi


class Engine:
    """Both graphs loaded once on the CPU, with ``threads`` intra-op threads (None: all cores).

    ``decoder_precision`` "int8" runs the int8 decoder graph (int8 weights, activations quantised
    per run; bench/NOTES.md has its speed and its SDF error against fp32) instead of the float32
    one; the encoder is float32 either way.
    """

    def __init__(self, artifacts: Path | None = None, threads: int | None = None,
                 decoder_precision: str = "fp32"):
        if decoder_precision not in DECODER_GRAPHS:
            raise ValueError(f"decoder_precision must be one of {sorted(DECODER_GRAPHS)}, "
                             f"got {decoder_precision!r}")
        self.decoder_precision = decoder_precision
        decoder_graph = DECODER_GRAPHS[decoder_precision]
        self.model_card, graphs = load_artifacts(artifacts, ("encoder", decoder_graph))
        self.model_version: str = str(self.model_card.get("version", "unknown"))
        architecture = self.model_card.get("architecture", {})
        self.scales: tuple[int, ...] = tuple(architecture.get("scales", (1, 4, 16)))
        self.k: int = int(self.model_card.get("k", architecture.get("k", 8)))
        self.threads = threads
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or 0
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3  # the encoder's harmless shape-inference warning
        # Idle pool threads sleep instead of spinning: with the cores shared (training, other
        # requests) spinning threads take time from working ones; measured 10–18 % faster decoding
        # on the loaded 2-core machine (bench/NOTES.md, speed log 2).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self._encoder = ort.InferenceSession(graphs["encoder"], options,
                                                 providers=["CPUExecutionProvider"])
            self._decoder = ort.InferenceSession(graphs[decoder_graph], options,
                                                 providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own untyped failures
            raise ModelIntegrityError(f"onnxruntime cannot load the graphs: {error}") from error
        self._encoder_outputs = [o.name for o in self._encoder.get_outputs()]
        expected = {f"{kind}_features_{s}" for s in self.scales for kind in ("point", "cell")}
        decoder_inputs = {i.name for i in self._decoder.get_inputs()}
        needed = expected | {"queries", "points"} | {
            f"knn_{kind}_{s}" for s in self.scales for kind in ("index", "weight")}
        if set(self._encoder_outputs) != expected or decoder_inputs != needed:
            raise ModelIntegrityError("the graphs' inputs and outputs do not match the model "
                                      f"card's scales {self.scales}")

    def encode(self, points: np.ndarray) -> Encoding:
        """Validate an input-frame cloud [P, 3] and run the encoder once (InputError if bad)."""
        start = time.perf_counter()
        points = check_points(points)
        normalisation = Normalisation.fit(points)
        model_points = normalisation.to_model(points)
        outputs = dict(zip(self._encoder_outputs,
                           self._encoder.run(self._encoder_outputs, {"points": model_points})))
        encoding = Encoding(
            points=model_points, normalisation=normalisation,
            point_features=[outputs[f"point_features_{s}"] for s in self.scales],
            cell_features=[outputs[f"cell_features_{s}"] for s in self.scales],
            model_version=self.model_version)
        encoding.timings["encode"] = time.perf_counter() - start
        log.debug("encoded %d points in %.3f s", len(points), encoding.timings["encode"])
        return encoding

    def sdf(self, encoding: Encoding, queries: np.ndarray) -> np.ndarray:
        """Signed distances (float64 [Q], input units, negative inside) at input-frame queries."""
        self._check_encoding(encoding)
        queries = as_xyz(queries, "queries")
        if not np.isfinite(queries).all():
            raise InputError("the queries contain NaN or infinite coordinates")
        timings: dict[str, float] = {}
        model_sdf = self._model_sdf(encoding, encoding.normalisation.to_model(queries), timings,
                                    self._knn(encoding, timings))
        return model_sdf.astype(np.float64) / encoding.normalisation.scale

    def mesh(self, encoding: Encoding, resolution: int = 128,
             region: tuple[float, ...] | None = None) -> MeshResult:
        """A mesh of the encoded cloud, or of ``region`` (input-frame box xmin,ymin,zmin,xmax,
        ymax,zmax) alone, with ``resolution`` voxels along the largest side of the box meshed.

        The whole cloud gives a closed mesh; a region's mesh is open where the surface leaves the
        region. InputError for a resolution outside 32..512 or a region outside the cloud.
        """
        self._check_encoding(encoding)
        resolution = meshing.check_resolution(resolution)
        timings: dict[str, float] = {}
        start = time.perf_counter()
        if region is None:
            grid = meshing.cloud_grid(encoding.points, resolution)
        else:
            lo, hi = parse_region(region)
            corners = encoding.normalisation.to_model(np.stack([lo, hi])).astype(np.float64)
            grid = meshing.region_grid(encoding.points, corners[0], corners[1], resolution)
        timings["grid"] = time.perf_counter() - start
        knn = self._knn(encoding, timings)
        model_vertices, faces, num_queries = meshing.mesh_near_points(
            grid, encoding.points,
            lambda queries: self._model_sdf(encoding, queries, timings, knn),
            border_outside=region is None, timings=timings)
        if len(faces) == 0:
            raise NoSurfaceError(
                "no surface found: the mesh has no faces. The points must sample a closed "
                "surface (not a plane, a line or a few scattered points); for a region, choose a "
                "box that the cloud's surface crosses")
        start = time.perf_counter()
        vertices = encoding.normalisation.to_input(model_vertices)
        timings["marching_cubes"] += time.perf_counter() - start
        timings["total"] = sum(timings.values())
        log.debug("meshed at %d: %d queries, %d faces, %s", resolution, num_queries, len(faces),
                  {k: round(v, 3) for k, v in timings.items()})
        return MeshResult(vertices=vertices, faces=faces, timings=timings,
                          num_queries=num_queries)

    def _knn(self, encoding: Encoding, timings: dict[str, float]) -> InCellKNN:
        """The in-cell kNN index of the encoded points; adds its build time to "knn"."""
        start = time.perf_counter()
        knn = InCellKNN(encoding.points, k=self.k, scales=self.scales)
        timings["knn"] = timings.get("knn", 0.0) + time.perf_counter() - start
        return knn

    def _model_sdf(self, encoding: Encoding, queries: np.ndarray, timings: dict[str, float],
                   knn: InCellKNN) -> np.ndarray:
        """Decoder SDF (float32 [Q], model frame) at model-frame queries, in batches; adds the
        seconds spent on kNN and on the decoder to ``timings``."""
        feed = {"points": encoding.points}
        for s, point, cell in zip(self.scales, encoding.point_features, encoding.cell_features):
            feed[f"point_features_{s}"] = point
            feed[f"cell_features_{s}"] = cell
        sdf = np.empty(len(queries), dtype=np.float32)
        workers = self.threads or -1
        for begin in range(0, len(queries), DECODE_BATCH):
            batch = np.ascontiguousarray(queries[begin:begin + DECODE_BATCH], dtype=np.float32)
            start = time.perf_counter()
            for s, neighbours in zip(self.scales, knn.query(batch, workers=workers)):
                feed[f"knn_index_{s}"] = neighbours.index
                feed[f"knn_weight_{s}"] = neighbours.weight
            feed["queries"] = batch
            middle = time.perf_counter()
            sdf[begin:begin + len(batch)] = self._decoder.run(["sdf"], feed)[0]
            timings["knn"] = timings.get("knn", 0.0) + middle - start
            timings["decode"] = timings.get("decode", 0.0) + time.perf_counter() - middle
        timings.setdefault("decode", 0.0)
        return sdf

    def _check_encoding(self, encoding: Encoding) -> None:
        if encoding.model_version != self.model_version:
            raise InputError(f"this encoding was made by model {encoding.model_version}, the "
                             f"engine runs {self.model_version}: encode the cloud again")
        if len(encoding.point_features) != len(self.scales):
            raise InputError("the encoding does not match the model's scales: encode again")
