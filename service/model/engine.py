"""The CPU engine: the ONNX graphs, and the signed distances and meshes of an :class:`Encoding`.

A cloud is encoded once (``Engine.encode``) into an Encoding (``surfr.model.encoding``), which
holds everything a signed-distance query or a mesh at any resolution needs; the service caches
it, with the SDF values meshing has decoded so far (``surfr.model.lattice``). Graphs come from
``surfr.model_artifacts`` (package data) unless a folder is given. The runtime never imports
torch.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from surfr import cancellation, pipeline
from surfr.core import contract
from surfr.core.features import InCellKNN, Normalisation, cell_ids
from surfr.errors import InputError, NoSurfaceError
from surfr.mesh.region import Region
from surfr.mesh.surface_level import surface_level_of
from surfr.model.artifacts import (DEFAULT_PRECISION, PRECISION_GRAPHS, ModelIntegrityError,
                                   load_artifacts, model_contract)
from surfr.model.encoding import CellMaxima, Encoding, cell_order
from surfr.model.ensemble import check_ensemble, ensemble_field
from surfr.model.far_field import box_distance, in_model_cube
from surfr.model.lattice import CachedEvaluator, MeanEvaluator, ValueLattice
from surfr.model.sessions import (NetworkSessions, cloud_feed, load_networks,
                                  network_graph_names)
from surfr.options import (DEFAULT_CLEANUP, DEFAULT_MESH, DEFAULT_PREPARE, DEFAULT_TILES,
                           CleanupOptions, MeshOptions, PrepareOptions, TileOptions)
from surfr.prepare.checks import check_queries
from surfr.prepare.cloud import prepare_cloud
from surfr.scene.colours import PieceColours
from surfr.scene.mesh import RefineRound, TileProgress, mesh_tiled
from surfr.scene.pieces import ExtractRound
from surfr.scene.tiles import TiledEncoding, TileValues, local_frame, tiled_sdf
from surfr.result import Mesh
from surfr.timing import StageTimer

log = logging.getLogger("surfr.engine")

DECODE_BATCH = 1024
"""Queries per decoder run. Batches run side by side, one per core, each on one thread: half of
a decoder run is memory-bound gathers and elementwise ops that onnxruntime parallelises poorly,
so whole batches in parallel beat one batch on all cores. Each batch's kNN runs in its worker
too, which keeps memory bounded for large ``sdf`` requests. The int8 graphs quantise their
activations per run, so the batch size is part of the values' identity (``values_id``)."""

ENCODE_CHUNK = 8192
"""Points per encoder run. The encoder is per point (the per-cell max is taken here, chunk by
chunk), so its working memory is bounded by the chunks in flight (one per worker): about 6 kB of
intermediates per point, ~50 MB per run, whatever the cloud's size."""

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


def graphs_id(model_version: str, precision: str, prepare: PrepareOptions,
              tiles: TileOptions = DEFAULT_TILES) -> str:
    """Names the graphs, the preparation and the tile plan in the caches (encodings, decoded
    values, ETags): another model's, precision's, preparation's or tiling's differ."""
    return f"{model_version}/{precision}/{prepare.digest()}/{tiles.digest()}"


class Engine:
    """The three graphs loaded once on the CPU, and the preparation every encoding gets.

    ``threads`` (None: the cores this process may use) is the number of encoder chunks
    (``ENCODE_CHUNK``) and decoder batches (``DECODE_BATCH``) run side by side, each
    single-threaded, and the cell graph's intra-op threads. ``precision`` "int8" runs the int8
    encoder and decoder graphs (int8 weights, activations quantised per run) instead of the
    float32 ones; the cell graph is float32 either way. ``prepare`` is applied to every cloud
    this engine encodes, so it is part of the encodings' identity (``graphs_id``).

    >>> import numpy as np, surfr
    >>> engine = surfr.Engine(threads=1)
    >>> angle = np.random.default_rng(0).uniform(0, 2 * np.pi, (2, 3000))
    >>> sphere = np.stack([np.sin(angle[0]) * np.cos(angle[1]),
    ...                    np.sin(angle[0]) * np.sin(angle[1]), np.cos(angle[0])], axis=1)
    >>> encoding = engine.encode(sphere)
    >>> coarse = engine.mesh(encoding, resolution=32)
    >>> fine = engine.mesh(encoding, resolution=64, cleanup=surfr.CleanupOptions.none())
    >>> bool(abs(np.linalg.norm(fine.vertices, axis=1).mean() - 1.0) < 0.05)
    True
    >>> float(engine.sdf(encoding, [[0.0, 0.0, 0.0]])[0]) < 0  # the centre is inside
    True
    """

    def __init__(self, artifacts: str | os.PathLike | None = None, threads: int | None = None,
                 precision: str = DEFAULT_PRECISION, prepare: PrepareOptions = DEFAULT_PREPARE,
                 tiles: TileOptions = DEFAULT_TILES):
        if precision not in PRECISION_GRAPHS:
            raise ValueError(f"precision must be one of {sorted(PRECISION_GRAPHS)}, "
                             f"got {precision!r}")
        self.precision = precision
        self.prepare, self.tiles = prepare, tiles
        names = network_graph_names(*(PRECISION_GRAPHS[precision][role]
                                      for role in ("encoder", "decoder")))
        self.model_card, graphs = load_artifacts(artifacts, names["object"],
                                                 optional=names["tile"])
        self.model_version: str = str(self.model_card.get("version", "unknown"))
        model = model_contract(self.model_card)
        self.scales: tuple[int, ...] = model.scales
        self.k: int = model.k
        self.graphs_id = graphs_id(self.model_version, precision, prepare, tiles)
        self.workers = threads or len(os.sched_getaffinity(0))
        self._pool = (ThreadPoolExecutor(self.workers, "surfr-engine")
                      if self.workers > 1 else None)
        self._networks = load_networks(graphs, names, threads, self.scales)
        self.tile_network = "tile" if "tile" in self._networks else "object"
        """The network tiles run: the tile context's graphs where the model has them."""
        self._encoder_outputs = contract.encoder_outputs(self.scales)

    @property
    def values_id(self) -> str:
        """Names the decoded values in a cloud's value lattice and its meshes' ETags: the graphs,
        the preparation, the field read from their outputs and the decoder's batch size."""
        return f"{self.graphs_id}, {contract.FIELD_ID}, batch {DECODE_BATCH}"

    def encode(self, points: object) -> Encoding | TiledEncoding:
        """Prepare an input-frame cloud [P, 3] (``surfr.prepare.cloud``: InputError if bad;
        strays left out, dense noisy clouds denoised, as ``self.prepare`` says) and encode it:
        in one cube as an object (an Encoding), or, for a cloud the tile plan cuts
        (``self.tiles``), as a TiledEncoding whose tiles are encoded when first meshed."""
        timer = StageTimer()
        with timer.stage("encode"):
            prepared = prepare_cloud(points, self.prepare, self.tiles, self.workers)
        if prepared.plan is not None:
            return TiledEncoding(plan=prepared.plan,
                                 local_points=local_frame(prepared.points, prepared.plan.origin),
                                 model_version=self.model_version, outliers=prepared.outliers,
                                 kept=prepared.kept,
                                 options=self.tiles, timings=timer.as_dict())
        encoding = self.encode_model_points(prepared.model_points, prepared.normalisation,
                                            prepared.outliers)
        encoding.timings["encode"] += timer.as_dict()["encode"]
        return encoding

    def encode_model_points(self, model_points: np.ndarray, normalisation: Normalisation,
                            left_out: int = 0, network: str = "object") -> Encoding:
        """Encode model-frame float32 points [P, 3] fitted by ``normalisation`` with the graphs
        of ``network`` (``surfr.model.artifacts.NETWORKS``; the encoding decodes with them).

        The encoder graph runs on ``ENCODE_CHUNK`` points at a time; each chunk's per-point cell
        features are folded into the per-cell maxima (``CellMaxima``), and the cells graph then
        projects the occupied cells once. The encoding keeps the points in the order of their
        cells at the finest scale, not the input's: a chunk then covers few cells and a query's
        neighbours lie close together in memory.
        """
        timer = StageTimer()
        sessions = self.sessions(network)
        with timer.stage("encode"):
            finest = max(self.scales)
            model_points = model_points[cell_order(cell_ids(model_points, finest), finest)]
            widths = {o.name: o.shape[1] for o in sessions.encoder.get_outputs()}
            point_features = [np.empty((len(model_points), widths[contract.point_features(s)]),
                                       dtype=np.float32) for s in self.scales]
            maxima = [CellMaxima(s, widths[contract.cell_point_features(s)])
                      for s in self.scales]

            def encode_chunk(begin: int) -> list[tuple[np.ndarray, np.ndarray]]:
                chunk = np.ascontiguousarray(model_points[begin:begin + ENCODE_CHUNK])
                # The graph writes the point features straight into the encoding's arrays.
                binding = sessions.encoder.io_binding()
                binding.bind_cpu_input(contract.POINTS, chunk)
                for i, s in enumerate(self.scales):
                    rows = point_features[i][begin:begin + len(chunk)]
                    binding.bind_output(contract.point_features(s), "cpu", 0, np.float32,
                                        list(rows.shape), rows.ctypes.data)
                    binding.bind_output(contract.cell_point_features(s), "cpu")
                sessions.encoder.run_with_iobinding(binding)
                outputs = dict(zip(self._encoder_outputs, binding.get_outputs()))
                return [CellMaxima.chunk_maxima(
                    cell_ids(chunk, s), outputs[contract.cell_point_features(s)].numpy(), s)
                    for s in self.scales]

            for chunk_maxima in self._map(encode_chunk,
                                          range(0, len(model_points), ENCODE_CHUNK)):
                for scale_maxima, (cells, chunk_max) in zip(maxima, chunk_maxima):
                    scale_maxima.fold(cells, chunk_max)
            compact = [m.compact() for m in maxima]
            projections = sessions.cells.run(
                contract.cells_outputs(self.scales),
                {contract.cell_features(s): cells[1:] for s, (_, cells) in zip(self.scales,
                                                                               compact)})
            encoding = Encoding(
                points=model_points, normalisation=normalisation, point_features=point_features,
                cell_rows=[rows for rows, _ in compact],
                cell_features=[cells for _, cells in compact],
                cell_projections=[np.concatenate([np.zeros((1, p.shape[1]), np.float32), p])
                                  for p in projections],
                model_version=self.model_version, outliers=left_out, network=network)
        encoding.timings.update(timer.as_dict())
        log.debug("encoded %d points in %.3f s", len(model_points), encoding.timings["encode"])
        return encoding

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

    def sdf(self, encoding: Encoding, queries: object, ensemble: int = 1,
            meshing: MeshOptions = DEFAULT_MESH) -> np.ndarray:
        """Signed distances (float64 [Q], input units, negative inside) at input-frame queries.

        Inside the model cube (``surfr.model.far_field``) they are the served field
        (``contract.served_sdf``; with ``ensemble`` > 1 the mean of that many members, as
        ``mesh`` takes it) less the cloud's surface level (``meshing``), the field whose zero
        set the meshes are; outside it, the distance to the cloud's bounding box: a positive
        lower bound, since there the network's answers are not distances. InputError for bad
        queries or ensemble."""
        self._check_encoding(encoding)
        check_ensemble(ensemble)
        queries = check_queries(queries)
        if isinstance(encoding, TiledEncoding):
            if ensemble > 1:
                raise InputError("ensembles are not available for clouds meshed in tiles")
            return tiled_sdf(self, encoding, queries)
        normalisation = encoding.normalisation
        inside = in_model_cube(normalisation, queries)
        sdf = np.empty(len(queries), dtype=np.float64)
        if inside.any():
            field = self.field(encoding, ensemble, encoding.values, StageTimer())
            level = surface_level_of(encoding.points, field, meshing)
            field.commit()
            model_sdf = field.decode(normalisation.to_model(queries[inside])) - np.float32(level)
            sdf[inside] = model_sdf.astype(np.float64) / normalisation.scale
        if not inside.all():
            points = encoding.points
            lo, hi = normalisation.to_input(np.stack([points.min(axis=0), points.max(axis=0)]))
            sdf[~inside] = box_distance(lo, hi, queries[~inside])
        return sdf

    def mesh(self, encoding: Encoding, resolution: int = 128,
             region: Region | Sequence[float] | None = None, ensemble: int = 1,
             meshing: MeshOptions = DEFAULT_MESH, cleanup: CleanupOptions = DEFAULT_CLEANUP,
             use_cache: bool = True, progress: TileProgress | None = None,
             refine_round: RefineRound | None = None, colours: np.ndarray | None = None,
             extract_round: ExtractRound | None = None) -> Mesh:
        """A mesh of the encoded cloud, or of ``region`` alone (a Region, or its six numbers
        xmin,ymin,zmin,xmax,ymax,zmax in the input frame), with ``resolution`` voxels along the
        largest side of the box meshed (``surfr.pipeline.mesh_encoding`` has the steps).

        The whole cloud gives a closed mesh; a region's mesh is open where the surface leaves
        the region. SDF values already in ``encoding.values`` are not decoded again, and new
        ones are added there (``use_cache`` False: neither). ``ensemble`` > 1 averages the SDF of
        the cloud and of ``ensemble - 1`` rotated copies of it. InputError for a resolution
        outside 32..512, an ensemble outside 1..MAX_ENSEMBLE or a region outside the cloud;
        NoSurfaceError when the mesh has no faces. ``progress(done, total)`` is called after
        each tile of a tiled cloud is refined (the total grows as neighbours join);
        ``refine_round`` refines each round of its tiles and ``extract_round`` extracts their
        pieces (a job's: on every worker); ``colours`` (float 0..1, one row per input point)
        colour a tiled cloud's mesh piece by piece, unless ``extract_round`` does (an object's:
        ``pipeline.colour_mesh``).
        """
        self._check_encoding(encoding)
        if isinstance(encoding, TiledEncoding):
            check_ensemble(ensemble)
            if ensemble > 1:
                raise InputError("ensembles are not available for clouds meshed in tiles")
            if region is not None and not isinstance(region, Region):
                region = Region.parse(region)
            if not use_cache:  # decode afresh, and leave the tiles' values as they were
                encoding = dataclasses.replace(encoding, values=TileValues())
            colour = (None if colours is None or extract_round is not None  # it colours them
                      else PieceColours(encoding, colours, self.workers))
            return mesh_tiled(self, encoding, resolution, region, meshing, cleanup, progress,
                              refine_round, colour, extract_round)
        return pipeline.mesh_encoding(self, encoding, resolution, region, ensemble, meshing,
                                      cleanup, use_cache)

    def field(self, encoding: Encoding, ensemble: int, lattice: ValueLattice | None,
              timer: StageTimer) -> CachedEvaluator | MeanEvaluator:
        """The field meshes and SDF queries read: the single model's (``ensemble`` 1) or the
        mean of an ensemble's members (``surfr.model.ensemble``), values cached in ``lattice``."""
        if ensemble > 1:
            return ensemble_field(self, encoding, ensemble, lattice, timer)
        knn = self.lazy_knn(encoding, timer)
        return CachedEvaluator(lattice, self.values_id,
                               lambda queries: self.model_sdf(encoding, queries, timer, knn))

    def lazy_knn(self, encoding: Encoding, timer: StageTimer) -> _LazyKNN:
        """``encoding``'s in-cell kNN index, built on first use."""
        return _LazyKNN(self, encoding, timer)

    def model_sdf(self, encoding: Encoding, queries: np.ndarray, timer: StageTimer,
                  knn: _LazyKNN) -> np.ndarray:
        """The served field (``contract.served_sdf`` of the decoder's outputs; float32 [Q],
        model frame) at model-frame queries, in batches run side by side (``workers``); adds
        the wall seconds of kNN and decoding to ``timer``, split between the two stages in
        proportion to the time the workers spent on each."""
        feed = cloud_feed(encoding, self.scales)
        decoder = self.sessions(encoding.network).decoder
        index = knn.get()
        sdf = np.empty(len(queries), dtype=np.float32)
        check = cancellation.current_check()  # raises between batches to stop the work

        def decode_batch(begin: int) -> tuple[float, float]:
            check(min(DECODE_BATCH, len(queries) - begin))
            start = time.perf_counter()
            batch = np.ascontiguousarray(queries[begin:begin + DECODE_BATCH], dtype=np.float32)
            batch_feed = dict(feed)
            batch_feed[contract.QUERIES] = batch
            for s, neighbours in zip(self.scales, index.query(batch)):
                batch_feed[contract.knn_index(s)] = neighbours.index
                batch_feed[contract.knn_weight(s)] = neighbours.weight
            searched = time.perf_counter()
            sdf_output, sign_logit = decoder.run([contract.SDF, contract.SIGN_LOGIT], batch_feed)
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

    def sessions(self, network: str) -> NetworkSessions:
        """The sessions of ``network``; the object network's for tiles of a model without a
        tile context."""
        return self._networks["object" if network == "tile" and network not in self._networks
                              else network]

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
        if not isinstance(encoding, TiledEncoding) and len(encoding.point_features) != len(
                self.scales):
            raise InputError("the encoding does not match the model's scales: encode again")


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
