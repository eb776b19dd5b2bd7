"""The CPU engine: the ONNX graphs, signed distances and meshes of an :class:`Encoding`.

A cloud is encoded once (``Engine.encode``) into an Encoding (``surfr.encoding``), which holds
everything a signed-distance query or a mesh at any resolution needs; the service caches it,
with the SDF values meshing has decoded so far (``surfr.lattice``). Graphs come from
``model_artifacts`` (package data) unless a folder is given (``surfr.artifacts``). The runtime
never imports torch.
"""
from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort
import trimesh
from scipy.spatial.transform import Rotation

from surfr import contract, denoise, meshing, outliers
from surfr.artifacts import (DEFAULT_PRECISION, PRECISION_GRAPHS, ModelIntegrityError,
                               check_graph_interface, load_artifacts, model_contract)
from surfr.encoding import CellMaxima, Encoding, cell_order
from surfr.errors import InputError, NoSurfaceError
from surfr.features import InCellKNN, Normalisation, bounds, cell_ids
from surfr.lattice import CachedEvaluator, MeanEvaluator, ValueLattice
from surfr.postprocess import PostProcess
from surfr.region import Region
from surfr.timing import StageTimer

__all__ = ["Encoding", "Engine", "MeshResult", "ModelIntegrityError", "load_artifacts",
           "check_points", "as_xyz"]

log = logging.getLogger("surfr.engine")

MIN_POINTS = 16
DECODE_BATCH = 1024
"""Queries per decoder run. Batches run side by side, one per core (``Engine``), each on one
thread: half of a decoder run is memory-bound gathers, concatenations and elementwise ops that
onnxruntime parallelises poorly, so whole batches in parallel beat one batch on all cores
(bench/NOTES.md, session 4). Each batch's kNN runs in its worker too, which keeps memory bounded
for large ``sdf`` requests."""

ENCODE_CHUNK = 8192
"""Points per encoder run. The encoder is per point (the per-cell max is taken here, chunk by
chunk), so its working memory is bounded by the chunks in flight (one per worker): about 6 kB of
intermediates per point, ~50 MB per run, whatever the cloud's size (bench/NOTES.md, issue 8)."""

MAX_ENSEMBLE = 8
ENSEMBLE_SEED = 20261214
ENSEMBLE_ROTATIONS = Rotation.random(MAX_ENSEMBLE - 1, random_state=ENSEMBLE_SEED).as_matrix()
"""The rotations of a test-time ensemble's members after the cloud itself, fixed (seeded) so a
mesh stays a pure function of its parameters; an ensemble of N takes the first N − 1, so
ensembles share members (and their cached values)."""

DEFAULT_POSTPROCESS = PostProcess()
"""Tiny components dropped and Taubin smoothing on, chosen by measurement (bench/NOTES.md)."""

WARM_UP_POINTS = 4096
WARM_UP_RESOLUTION = 32
WARM_UP_TOLERANCE = 0.05
"""The start-up self-check (``Engine.warm_up``): a sphere of this many points meshed at this
resolution runs every graph once, so a served process's first request does not pay
onnxruntime's first-run costs, and a model whose mesh of that unit sphere has a vertex off by more
than the tolerance (the shipped models: 0.007) fails at start-up."""
WARM_UP_LEVEL_TOLERANCE = 0.01
"""The warm-up sphere's surface level may be at most this (input units, 1 % of its radius): a
healthy model's is under 0.0001 on that clean sphere, and meshing the level hides a wrong one."""

COLLINEAR_RATIO = 1e-6
"""A cloud whose second principal standard deviation is below this share of the first is a line;
one whose third is below this share of the first is a plane (no closed surface: no_surface)."""


@dataclass(eq=False)
class MeshResult:
    """A mesh in the input frame: float64 vertices [V, 3], int64 faces [F, 3] with outward
    normals (counter-clockwise seen from outside), and the seconds each meshing stage took."""

    vertices: np.ndarray
    faces: np.ndarray
    timings: dict[str, float]
    num_queries: int = 0
    """Voxels (and points, for the surface level) whose decoded SDF meshing used (decoded now
    or found in the value cache; not the finest level's interpolated voxels above 128,
    ``meshing.INTERPOLATED_FROM``)."""
    decoder_queries: int = 0
    """Of those, the ones the decoder ran on (the rest came from the value cache)."""
    surface_level: float = 0.0
    """The level of the decoder's SDF meshed (input units; ``meshing.surface_level``)."""

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces, process=False)


def as_xyz(values: object, what: str) -> np.ndarray:
    """``values`` as float64 [N, 3], or InputError naming ``what`` ("points", "queries")."""
    try:
        values = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(f"the {what} are not numbers: {error}") from error
    if values.ndim != 2 or values.shape[1] != 3:
        raise InputError(f"the {what} must be an array of shape [N, 3], got {values.shape}")
    return values


def principal_spread(points: np.ndarray) -> np.ndarray:
    """Standard deviations of the cloud along its principal axes, smallest first, in units of
    its largest bounding-box side."""
    points = np.asarray(points, dtype=np.float64)
    lo, hi = bounds(points)
    centre = np.array([points[:, axis].mean() for axis in range(3)])  # as ``bounds``: by column
    unit = (points - centre) / float((hi - lo).max())
    return np.sqrt(np.maximum(np.linalg.eigvalsh(np.cov(unit, rowvar=False)), 0.0))


def check_points(points: object) -> np.ndarray:
    """The cloud as float64 [P, 3], or InputError saying what is wrong with it."""
    points = as_xyz(points, "points")
    if len(points) < MIN_POINTS:
        raise InputError(f"the cloud has {len(points)} points; at least {MIN_POINTS} are needed")
    if not np.isfinite(points).all():
        bad = ~np.isfinite(points).all(axis=1)
        raise InputError(f"{int(bad.sum())} of {len(points)} points have NaN or infinite "
                         "coordinates: remove them")
    with np.errstate(over="ignore"):
        lo, hi = bounds(points)
        largest = float((hi - lo).max())
    if not largest > 0.0:
        raise InputError("the cloud has zero extent: all points are equal")
    if not np.isfinite(largest):
        raise InputError("the cloud's extent overflows float64: rescale its coordinates")
    spread = principal_spread(points)
    if spread[1] <= COLLINEAR_RATIO * spread[2]:
        raise InputError("the points are collinear: a line has no surface to reconstruct")
    return points


def check_ensemble(ensemble: object) -> None:
    """InputError unless ``ensemble`` is an integer member count from 1 to MAX_ENSEMBLE."""
    if isinstance(ensemble, bool) or not isinstance(ensemble, (int, np.integer)) or not (
            1 <= ensemble <= MAX_ENSEMBLE):
        raise InputError(f"ensemble must be an integer from 1 to {MAX_ENSEMBLE}, "
                         f"got {ensemble!r}")


def graphs_id(model_version: str, precision: str) -> str:
    """Names the graphs and the input rules (``surfr.outliers``, ``surfr.denoise``) in the
    caches (encodings, decoded values, ETags): another model's, precision's or rule's differ."""
    return f"{model_version}/{precision}/{outliers.rule_id()}/{denoise.rule_id()}"


class Engine:
    """The three graphs loaded once on the CPU. ``threads`` (None: the cores this process may
    use) is the number of encoder chunks (``ENCODE_CHUNK``) and decoder batches
    (``DECODE_BATCH``) run side by side, each single-threaded, and the cell graph's intra-op
    threads.

    ``precision`` "int8" runs the int8 encoder and decoder graphs (int8 weights, activations
    quantised per run; bench/NOTES.md has their speed and SDF error against fp32) instead of the
    float32 ones; the cell graph is float32 either way.
    """

    def __init__(self, artifacts: str | os.PathLike | None = None, threads: int | None = None,
                 precision: str = DEFAULT_PRECISION):
        if precision not in PRECISION_GRAPHS:
            raise ValueError(f"precision must be one of {sorted(PRECISION_GRAPHS)}, "
                             f"got {precision!r}")
        self.precision = precision
        encoder_graph, decoder_graph = (PRECISION_GRAPHS[precision][role]
                                        for role in ("encoder", "decoder"))
        self.model_card, graphs = load_artifacts(artifacts,
                                                 (encoder_graph, "cells", decoder_graph))
        self.model_version: str = str(self.model_card.get("version", "unknown"))
        model = model_contract(self.model_card)
        self.scales: tuple[int, ...] = model.scales
        self.k: int = model.k
        self.graphs_id = graphs_id(self.model_version, precision)
        self.workers = threads or len(os.sched_getaffinity(0))
        self._pool = (ThreadPoolExecutor(self.workers, "surfr-engine")
                      if self.workers > 1 else None)
        per_worker = session_options(1)  # the encoder and decoder: parallel across chunks
        options = session_options(threads or 0)
        sessions = {}
        try:
            for role, graph, role_options in (("encoder", encoder_graph, per_worker),
                                              ("cells", "cells", options),
                                              ("decoder", decoder_graph, per_worker)):
                sessions[role] = ort.InferenceSession(graphs[graph], role_options,
                                                      providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own untyped failures
            raise ModelIntegrityError(f"onnxruntime cannot load the graphs: {error}") from error
        for role, session in sessions.items():
            check_graph_interface(role, [i.name for i in session.get_inputs()],
                                  [o.name for o in session.get_outputs()], self.scales)
        self._encoder, self._cells, self._decoder = (sessions["encoder"], sessions["cells"],
                                                     sessions["decoder"])
        self._encoder_outputs = contract.encoder_outputs(self.scales)

    def encode(self, points: np.ndarray) -> Encoding:
        """Validate an input-frame cloud [P, 3] and encode it (InputError if bad).

        Stray points far from the cloud's main body are left out first (``surfr.outliers``;
        the model frame is fitted to the rest, and ``Encoding.outliers`` counts them). A dense,
        noisy cloud's points are then moved onto their local planes (``surfr.denoise``); the
        encoding keeps the moved points. The encoder graph runs on
        ``ENCODE_CHUNK`` points at a time; each chunk's per-point cell features are folded into
        the per-cell maxima (``CellMaxima``), and the cells graph then projects the occupied
        cells once. The encoding keeps the points in the order of
        their cells at the finest scale, not the input's: a chunk then covers few cells (one max
        per cell's run of rows) and a query's neighbours lie close together in memory.
        """
        timer = StageTimer()
        with timer.stage("encode"):
            points = check_points(points)
            stray = outliers.find_outliers(points, self.workers)
            left_out = int(stray.sum())
            if left_out:
                points = points[~stray]
                log.info("left out %d of %d points as outliers (farther than %g spacings from "
                         "the cloud's main body)", left_out, len(stray), outliers.KEEP_SPACINGS)
                if len(points) < MIN_POINTS:
                    raise InputError(f"only {len(points)} of {len(stray)} points lie together "
                                     f"(the rest are scattered far apart); at least "
                                     f"{MIN_POINTS} are needed")
            normalisation = Normalisation.fit(points)
            model_points = denoise.project_dense_cloud(normalisation.to_model(points),
                                                       self.workers)
            finest = max(self.scales)
            model_points = model_points[cell_order(cell_ids(model_points, finest), finest)]
            widths = {o.name: o.shape[1] for o in self._encoder.get_outputs()}
            point_features = [np.empty((len(model_points), widths[contract.point_features(s)]),
                                       dtype=np.float32) for s in self.scales]
            maxima = [CellMaxima(s, widths[contract.cell_point_features(s)])
                      for s in self.scales]

            def encode_chunk(begin: int) -> list[tuple[np.ndarray, np.ndarray]]:
                chunk = np.ascontiguousarray(model_points[begin:begin + ENCODE_CHUNK])
                # The graph writes the point features straight into the encoding's arrays.
                binding = self._encoder.io_binding()
                binding.bind_cpu_input(contract.POINTS, chunk)
                for i, s in enumerate(self.scales):
                    rows = point_features[i][begin:begin + len(chunk)]
                    binding.bind_output(contract.point_features(s), "cpu", 0, np.float32,
                                        list(rows.shape), rows.ctypes.data)
                    binding.bind_output(contract.cell_point_features(s), "cpu")
                self._encoder.run_with_iobinding(binding)
                outputs = dict(zip(self._encoder_outputs, binding.get_outputs()))
                return [CellMaxima.chunk_maxima(
                    cell_ids(chunk, s), outputs[contract.cell_point_features(s)].numpy(), s)
                    for s in self.scales]

            for chunk_maxima in self._map(encode_chunk,
                                          range(0, len(model_points), ENCODE_CHUNK)):
                for scale_maxima, (cells, chunk_max) in zip(maxima, chunk_maxima):
                    scale_maxima.fold(cells, chunk_max)
            compact = [m.compact() for m in maxima]
            projections = self._cells.run(
                contract.cells_outputs(self.scales),
                {contract.cell_features(s): cells[1:] for s, (_, cells) in zip(self.scales,
                                                                               compact)})
            encoding = Encoding(
                points=model_points, normalisation=normalisation, point_features=point_features,
                cell_rows=[rows for rows, _ in compact],
                cell_features=[cells for _, cells in compact],
                cell_projections=[np.concatenate([np.zeros((1, p.shape[1]), np.float32), p])
                                  for p in projections],
                model_version=self.model_version, outliers=left_out)
        encoding.timings.update(timer.as_dict())
        log.debug("encoded %d points in %.3f s", len(points), encoding.timings["encode"])
        return encoding

    @property
    def values_id(self) -> str:
        """Names the decoded values in a cloud's value lattice and its meshes' ETags: the graphs
        and the field read from their outputs (``contract.served_sdf``)."""
        return f"{self.graphs_id}, {contract.FIELD_ID}"

    def member_values_id(self, member: int) -> str:
        """``values_id`` of an ensemble member's SDF: the single model's for member 0 (the
        cloud as it came), that of ``ENSEMBLE_ROTATIONS[member - 1]``'s copy for the others."""
        if member == 0:
            return self.values_id
        return f"{self.values_id}, ensemble rotation {member} of seed {ENSEMBLE_SEED}"

    def warm_up(self) -> float:
        """Encode and mesh a unit sphere (``WARM_UP_POINTS``, ``WARM_UP_RESOLUTION``) once and
        return the seconds it took. ModelIntegrityError if the graphs give no surface, a
        surface level off the points (which meshing would hide) or a mesh far from the sphere:
        the process should not serve such a model."""
        start = time.perf_counter()
        golden = np.pi * (3.0 - np.sqrt(5.0))
        z = np.linspace(1.0 - 1.0 / WARM_UP_POINTS, 1.0 / WARM_UP_POINTS - 1.0, WARM_UP_POINTS)
        ring, angle = np.sqrt(1.0 - z * z), golden * np.arange(WARM_UP_POINTS)
        sphere = np.stack([ring * np.cos(angle), ring * np.sin(angle), z], axis=1)
        try:
            result = self.mesh(self.encode(sphere), WARM_UP_RESOLUTION)
        except NoSurfaceError as error:
            raise ModelIntegrityError(f"the model finds no surface on a sphere: {error}") from error
        if abs(result.surface_level) >= WARM_UP_LEVEL_TOLERANCE:
            raise ModelIntegrityError(
                f"the model's SDF at the points of a unit sphere has the median "
                f"{result.surface_level:+.3f}: its surface lies at radius "
                f"{1.0 - result.surface_level:.3f}, not through the points; the graphs do not "
                f"fit this engine")
        radius = np.linalg.norm(result.vertices, axis=1)
        if not np.all(np.abs(radius - 1.0) < WARM_UP_TOLERANCE):
            raise ModelIntegrityError(
                f"the model meshes a unit sphere with vertices at radius {radius.min():.3f}"
                f"..{radius.max():.3f}: the graphs do not fit this engine")
        return time.perf_counter() - start

    def sdf(self, encoding: Encoding, queries: np.ndarray, ensemble: int = 1) -> np.ndarray:
        """Signed distances (float64 [Q], input units, negative inside) at input-frame queries:
        the served field (``contract.served_sdf``; with ``ensemble`` > 1 the mean of that many
        members, as ``mesh`` takes it) less the cloud's surface level, the field whose zero set
        the meshes are (``meshing.surface_level``). InputError for bad queries or ensemble."""
        self._check_encoding(encoding)
        check_ensemble(ensemble)
        queries = as_xyz(queries, "queries")
        if not np.isfinite(queries).all():
            raise InputError("the queries contain NaN or infinite coordinates")
        evaluator = self._evaluator(encoding, ensemble, encoding.values, StageTimer())
        level = self._surface_level(encoding, evaluator)
        evaluator.commit()
        model_sdf = evaluator.decode(encoding.normalisation.to_model(queries)) - np.float32(level)
        return model_sdf.astype(np.float64) / encoding.normalisation.scale

    def mesh(self, encoding: Encoding, resolution: int = 128,
             region: Region | Sequence[float] | None = None,
             use_cache: bool = True, ensemble: int = 1,
             postprocess: PostProcess = DEFAULT_POSTPROCESS) -> MeshResult:
        """A mesh of the encoded cloud, or of ``region`` alone (a Region, or its six numbers
        xmin,ymin,zmin,xmax,ymax,zmax in the input frame), with ``resolution`` voxels along
        the largest side of the box meshed (a region's snaps to the cloud's lattice:
        ``meshing.region_lattice_resolution``).

        The whole cloud gives a closed mesh; a region's mesh is open where the surface leaves the
        region. SDF values already in ``encoding.values`` are not decoded again, and new ones
        are added there (``use_cache`` False: neither). ``ensemble`` > 1 averages the SDF of the
        cloud and of ``ensemble - 1`` rotated copies of it (``ensemble_evaluator``: each
        member decodes the voxels it lacks, and keeps its values in ``encoding.values`` under
        its own name). ``postprocess`` cleans the marching-cubes mesh.
        InputError for a resolution outside 32..512, an ensemble outside 1..MAX_ENSEMBLE or a
        region outside the cloud; NoSurfaceError when the mesh has no faces.
        """
        self._check_encoding(encoding)
        resolution = meshing.check_resolution(resolution)
        spread = principal_spread(encoding.points)
        if spread[0] <= COLLINEAR_RATIO * spread[2]:
            raise NoSurfaceError("no surface found: the points are coplanar, and a plane "
                                 "bounds no solid; scan the object from more sides")
        check_ensemble(ensemble)
        if region is not None and not isinstance(region, Region):
            region = Region.parse(region)
        timer = StageTimer()
        with timer.stage("grid"):
            if region is None:
                levels = meshing.cloud_levels(encoding.points, resolution)
            else:
                corners = encoding.normalisation.to_model(region.corners()).astype(np.float64)
                levels = meshing.region_levels(encoding.points, corners[0], corners[1],
                                               resolution)
        evaluator = self._evaluator(encoding, ensemble, encoding.values if use_cache else None,
                                    timer)
        level = self._surface_level(encoding, evaluator)
        # a whole cloud's levels are few (one per resolution family and level); a region's would
        # pile up one set per box asked
        built = (meshing.BuiltLevels(encoding.values, (evaluator.field_id, level))
                 if use_cache and region is None else None)
        model_vertices, faces, _ = meshing.mesh_near_points(
            levels, encoding.points, evaluator, border_outside=region is None, timer=timer,
            level=level, built=built)
        evaluator.commit()
        if len(faces) == 0:
            raise NoSurfaceError(
                "no surface found: the mesh has no faces. The points must sample a closed "
                "surface (not a plane, a line or a few scattered points); for a region, choose a "
                "box that the cloud's surface crosses")
        with timer.stage("postprocess"):
            model_vertices, faces = postprocess.apply(model_vertices, faces,
                                                      meshing.lattice_resolution(levels[0]))
        with timer.stage("marching_cubes"):
            vertices = encoding.normalisation.to_input(model_vertices)
        timings = timer.as_dict()
        timings["total"] = sum(timings.values())
        log.debug("meshed at %d: %d voxels, %d decoded, %d faces, %s", resolution,
                  evaluator.voxels, evaluator.decoded, len(faces),
                  {k: round(v, 3) for k, v in timings.items()})
        return MeshResult(vertices=vertices, faces=faces, timings=timings,
                          num_queries=evaluator.voxels, decoder_queries=evaluator.decoded,
                          surface_level=level / encoding.normalisation.scale)

    def _evaluator(self, encoding: Encoding, ensemble: int, lattice: ValueLattice | None,
                   timer: StageTimer) -> CachedEvaluator | MeanEvaluator:
        """The field meshes and SDF queries read: the single model's (``ensemble`` 1) or the
        mean of an ensemble's members (``ensemble_evaluator``), values cached in ``lattice``."""
        if ensemble > 1:
            return self.ensemble_evaluator(encoding, ensemble, lattice, timer)
        knn = _LazyKNN(self, encoding, timer)
        return CachedEvaluator(lattice, self.values_id,
                               lambda queries: self._model_sdf(encoding, queries, timer, knn))

    def ensemble_evaluator(self, encoding: Encoding, members: int,
                           lattice: ValueLattice | None, timer: StageTimer) -> MeanEvaluator:
        """The mean SDF (in ``encoding``'s model units) of the cloud and of ``members - 1``
        copies of it turned by ``ENSEMBLE_ROTATIONS`` about its centroid, each encoded on its
        own: the network is not rotation-equivariant, so its errors partly average out. A copy
        is encoded only when its member has a voxel to decode, so an ensemble answered from
        ``lattice`` encodes nothing."""
        cloud = encoding.normalisation.to_input(encoding.points)
        centre = cloud.mean(axis=0)
        evaluators = [self._evaluator(encoding, 1, lattice, timer)]  # member 0: the cloud itself
        factors = [1.0]
        for member, rotation in enumerate(ENSEMBLE_ROTATIONS[:members - 1], start=1):
            rotated = (cloud - centre) @ rotation.T
            normalisation = Normalisation.fit(rotated)
            evaluators.append(CachedEvaluator(lattice, self.member_values_id(member),
                                              self._member_decode(encoding, rotated, rotation,
                                                                  centre, timer)))
            factors.append(encoding.normalisation.scale / normalisation.scale)
        return MeanEvaluator(evaluators, factors)

    def _member_decode(self, encoding: Encoding, rotated: np.ndarray, rotation: np.ndarray,
                       centre: np.ndarray, timer: StageTimer):
        """A function of ``encoding``'s model-frame queries [Q, 3] → the SDF of the rotated
        copy ``rotated`` of its cloud (that copy's model units), which it encodes at its first
        call."""
        member: list[tuple[Encoding, _LazyKNN]] = []

        def decode(queries: np.ndarray) -> np.ndarray:
            if not member:
                copy = self.encode(rotated)
                timer.add("encode", copy.timings.get("encode", 0.0))
                member.append((copy, _LazyKNN(self, copy, timer)))
            copy, knn = member[0]
            moved = (encoding.normalisation.to_input(queries) - centre) @ rotation.T
            return self._model_sdf(copy, copy.normalisation.to_model(moved), timer, knn)
        return decode

    @staticmethod
    def _surface_level(encoding: Encoding, evaluator: CachedEvaluator) -> float:
        """The cloud's ``meshing.surface_level`` (model units) under ``evaluator``'s decoder:
        the same for a whole mesh, a region and the SDF queries of one cloud."""
        sample = meshing.surface_level_sample(encoding.points)
        return meshing.surface_level(evaluator.at_points(sample, encoding.points[sample]))

    def _model_sdf(self, encoding: Encoding, queries: np.ndarray, timer: StageTimer,
                   knn: _LazyKNN) -> np.ndarray:
        """The served field (``contract.served_sdf`` of the decoder's outputs; float32 [Q],
        model frame) at model-frame queries, in batches run side by side (``workers``); adds
        the wall seconds of kNN and decoding to ``timer``, split between the two stages in
        proportion to the time the workers spent on each."""
        feed = cloud_feed(encoding, self.scales)
        index = knn.get()
        sdf = np.empty(len(queries), dtype=np.float32)

        def decode_batch(begin: int) -> tuple[float, float]:
            start = time.perf_counter()
            batch = np.ascontiguousarray(queries[begin:begin + DECODE_BATCH], dtype=np.float32)
            batch_feed = dict(feed)
            batch_feed[contract.QUERIES] = batch
            for s, neighbours in zip(self.scales, index.query(batch)):
                batch_feed[contract.knn_index(s)] = neighbours.index
                batch_feed[contract.knn_weight(s)] = neighbours.weight
            searched = time.perf_counter()
            sdf_output, sign_logit = self._decoder.run([contract.SDF, contract.SIGN_LOGIT],
                                                       batch_feed)
            sdf[begin:begin + len(batch)] = contract.served_sdf(sdf_output, sign_logit)
            return searched - start, time.perf_counter() - searched

        start = time.perf_counter()
        spent = list(self._map(decode_batch, range(0, len(queries), DECODE_BATCH)))
        wall = time.perf_counter() - start
        knn_seconds, decode_seconds = (sum(part) for part in zip(*spent)) if spent else (0, 0)
        knn_share = knn_seconds / max(knn_seconds + decode_seconds, 1e-12)
        timer.add("knn", wall * knn_share)
        timer.add("decode", wall * (1.0 - knn_share))
        return sdf

    def _map(self, work, items: range):
        """``work`` over ``items`` in order, side by side on the worker threads when there are
        several of both (an iterator of the results)."""
        if self._pool is None or len(items) < 2:
            return map(work, items)
        return self._pool.map(work, items)

    def _check_encoding(self, encoding: Encoding) -> None:
        if encoding.model_version != self.model_version:
            raise InputError(f"this encoding was made by model {encoding.model_version}, the "
                             f"engine runs {self.model_version}: encode the cloud again")
        if len(encoding.point_features) != len(self.scales):
            raise InputError("the encoding does not match the model's scales: encode again")


def session_options(intra_op_threads: int) -> ort.SessionOptions:
    """onnxruntime options of the engine's sessions, with ``intra_op_threads`` (0: all cores)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # the encoder's harmless shape-inference warning
    # Idle pool threads sleep instead of spinning: with the cores shared (training, other
    # requests) spinning threads take time from working ones; measured 10–18 % faster decoding
    # on the loaded 2-core machine (bench/NOTES.md, speed log 2).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def cloud_feed(encoding: Encoding, scales: tuple[int, ...]) -> dict[str, np.ndarray]:
    """The decoder graph's inputs that depend on the cloud alone (every batch shares them)."""
    feed = {contract.POINTS: encoding.points}
    for i, s in enumerate(scales):
        feed[contract.point_features(s)] = encoding.point_features[i]
        feed[contract.cell_rows(s)] = encoding.cell_rows[i]
        feed[contract.cell_features(s)] = encoding.cell_features[i]
        feed[contract.cell_projections(s)] = encoding.cell_projections[i]
    return feed


class _LazyKNN:
    """The encoded points' in-cell kNN index, built on first use (a mesh answered wholly from
    the value cache never needs it); its build time goes to the "knn" stage."""

    def __init__(self, engine: Engine, encoding: Encoding, timer: StageTimer):
        self._engine, self._encoding, self._timer = engine, encoding, timer
        self._index: InCellKNN | None = None

    def get(self) -> InCellKNN:
        if self._index is None:
            with self._timer.stage("knn"):
                self._index = InCellKNN(self._encoding.points, k=self._engine.k,
                                        scales=self._engine.scales)
        return self._index
