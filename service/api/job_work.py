"""What a job does, wherever it runs: its cloud from the spool, encoded (or found in the
encoding cache), meshed exactly as ``POST /v1/reconstruct`` meshes it, the file written back to
the spool; progress reported as it goes.

The same :func:`run_job` runs in the API process's background thread (no Redis,
``surfr.api.job_queue.LocalJobs``) and in a ``surfr worker`` process (:func:`rq_job`, called by
RQ in ``surfr.api.worker``), so a job's bytes are the synchronous endpoint's bytes.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from redis import Redis
from rq import Queue, Worker
from rq.timeouts import JobTimeoutException

from surfr.api.errors import ApiError, engine_error_body
from surfr.api.mesh_endpoints import asked_size, cleanup_options, mesh_etag, parse_region
from surfr.api.schemas import ErrorBody, JobProgress
from surfr.api.spool import Spool
from surfr.api.tile_work import (TileBoard, TileExtractor, TileHelp, TileRefiner,
                                 shared_extraction, shared_rounds)
from surfr.cache import CacheUnavailable, EncodingCache
from surfr.cancellation import WorkControl, checked
from surfr.errors import InputError
from surfr.io.formats import write_mesh
from surfr.memory import release_memory
from surfr.model.engine import Engine
from surfr.options import MeshOptions
from surfr.pipeline import mesh_and_colour, resolution_for_voxel
from surfr.scene.colours import PieceColours
from surfr.scene.mesh import RefineRound
from surfr.scene.pieces import ExtractRound
from surfr.scene.plan import tile_resolution
from surfr.scene.tiles import TiledEncoding

log = logging.getLogger("surfr.jobs")

QUEUE_NAME = "surfr"
"""The RQ queue jobs are sent to and ``surfr worker`` takes them from."""

Report = Callable[[JobProgress], None]


@dataclass(frozen=True)
class JobSpec:
    """A job as submitted: its cloud (in the spool under ``job_id``) and the mesh parameters of
    ``POST /v1/reconstruct``; ``meshing`` already carries ``surface``."""

    job_id: str
    cloud_id: str
    points: int
    resolution: int
    fmt: str
    region: str | None
    ensemble: int
    raw: bool
    surface: str
    meshing: MeshOptions
    owner: str | None
    created_at: float
    voxel: float | None = None
    """Mesh at this voxel size instead of ``resolution``: resolved once the cloud is encoded
    (``surfr.resolution_for_voxel``; a scene's tile span is known only then)."""

    def parameters(self) -> dict:
        return {"resolution": self.resolution, "voxel": self.voxel, "format": self.fmt,
                "region": self.region, "ensemble": self.ensemble, "raw": self.raw,
                "surface": self.surface}


class TileClock:
    """Turns the engine's per-tile callbacks into progress with an ETA (the seconds per tile
    refined so far, times the tiles left)."""

    def __init__(self, report: Report):
        self.report = report
        self.start = time.monotonic()
        self.done: int | None = None
        self.total: int | None = None
        self.workers: dict[str, int] | None = None

    def __call__(self, done: int, total: int, workers: dict[str, int] | None = None) -> None:
        self.done, self.total, self.workers = done, total, workers or self.workers
        per_tile = (time.monotonic() - self.start) / max(done, 1)
        self.report(JobProgress(stage="meshing", tiles_done=done, tiles_total=total,
                                eta_s=round(per_tile * (total - done), 1),
                                workers=self.workers))


@dataclass(frozen=True)
class TileSharing:
    """How a job on a worker shares its scene's tiles: the queue's Redis and this worker's
    name (``surfr.api.tile_work``)."""

    redis: Redis
    worker: str
    lease_s: float
    ttl_s: int


def invite_helpers(sharing: TileSharing, spec: JobSpec, most: int) -> TileBoard:
    """Open the job's board and ask up to ``most`` other workers on the queue to help (helper
    jobs at the queue's front: each reads the cloud from the spool and encodes it itself)."""
    board = TileBoard(sharing.redis, spec.job_id, tile_resolution(spec.resolution),
                      sharing.ttl_s)
    queue = Queue(QUEUE_NAME, connection=sharing.redis)
    help_spec = TileHelp(job_id=spec.job_id, cloud_id=spec.cloud_id,
                         resolution=spec.resolution, meshing=spec.meshing,
                         lease_s=sharing.lease_s, ttl_s=sharing.ttl_s)
    board.open(3 * sharing.lease_s)
    from surfr.api.worker import rq_tile_help  # (the worker module runs this module's jobs)

    for _ in range(max(0, min(Worker.count(queue=queue) - 1, most))):
        queue.enqueue(rq_tile_help, help_spec, at_front=True, job_timeout=sharing.ttl_s,
                      result_ttl=600, failure_ttl=600,
                      description=f"tiles of job {spec.job_id}")
    return board


def share_tiles(sharing: TileSharing, spec: JobSpec, engine: Engine, tiled: TiledEncoding,
                clock: TileClock, board: TileBoard | None = None,
                colours: np.ndarray | None = None) -> SharedTiles:
    """The way this job's rounds of tiles are refined, and their pieces extracted (and
    coloured from ``colours``), with the other workers, invited now unless ``board`` says they
    were already."""
    if board is None:
        board = invite_helpers(sharing, spec, len(tiled.plan.tiles) - 1)
    refiner = TileRefiner(engine, tiled, spec.resolution, spec.meshing)
    colour = None if colours is None else PieceColours(tiled, colours, engine.workers)
    extractor = TileExtractor(board, tiled, spec.resolution, spec.meshing, colour)
    return SharedTiles(board, shared_rounds(board, refiner, sharing.worker, sharing.lease_s,
                                            clock),
                       shared_extraction(board, extractor, sharing.worker, sharing.lease_s),
                       refiner, extractor)


@dataclass(frozen=True)
class SharedTiles:
    """A job's tile work shared with the other workers: its board, how a round of levels is
    refined and how the pieces are extracted, and this worker's part of each."""

    board: TileBoard
    refine_round: RefineRound
    extract_round: ExtractRound
    refiner: TileRefiner
    extractor: TileExtractor

    def seconds(self) -> dict[str, float]:
        """The stage times of the tiles this worker refined, and of its pieces' colours."""
        colour = self.extractor.colour
        return {**self.refiner.timer.as_dict(), "colour": 0.0 if colour is None else colour.seconds}


def finished_progress(last: JobProgress) -> JobProgress:
    """A finished job's progress: done, with the tiles its last report counted."""
    return last.model_copy(update={"stage": "done",
                                   "eta_s": None if last.tiles_total is None else 0.0})


def run_job(spec: JobSpec, engine: Engine, cache: EncodingCache | None, spool: Spool,
            report: Report, sharing: TileSharing | None = None) -> dict:
    """Run one job and write its mesh to the spool; what GET /v1/jobs/{id} shows of the
    result. With ``sharing``, a scene's tiles are refined by every worker on the queue. Raises
    what the engine raises (InputError, NoSurfaceError, WorkCancelled)."""
    region = parse_region(spec.region)
    started = time.monotonic()
    points = spool.cloud(spec.job_id)  # the colours are read when the mesh is made
    read_s = time.monotonic() - started
    report(JobProgress(stage="encoding"))
    board, shared, clock = None, None, TileClock(report)
    cleanup = cleanup_options(spec.raw)
    colours = spool.colours(spec.job_id)
    try:
        if (sharing is not None and spec.points > engine.tiles.tile_above_points
                and spec.voxel is None):
            # surely tiled: the helpers encode the survey while this worker does
            board = invite_helpers(sharing, spec, len(points))
        encoding = None
        if cache is not None:
            try:
                encoding = cache.get(spec.cloud_id)
            except CacheUnavailable:
                encoding = None
        if encoding is None:
            encoding = engine.encode(points)
            if cache is not None:
                cache.put(spec.cloud_id, encoding)
        if spec.voxel is not None:
            spec = replace(spec, resolution=resolution_for_voxel(encoding, spec.voxel, region))
        tiled = isinstance(encoding, TiledEncoding)
        if tiled:
            points = None  # the encoding holds the points its tiles and colours need
        report(JobProgress(stage="meshing"))
        held_bytes = encoding.values.nbytes
        if sharing is not None and tiled:
            shared = share_tiles(sharing, spec, engine, encoding, clock, board, colours)
            board = shared.board
        # As POST /v1/reconstruct: a region is meshed without the value cache (one ETag, one
        # set of bytes). A tiled mesh is coloured piece by piece as it is made.
        mesh = mesh_and_colour(engine, encoding, points, colours, resolution=spec.resolution,
                               region=region, ensemble=spec.ensemble, meshing=spec.meshing, cleanup=cleanup,
                               use_cache=region is None, progress=clock,
                               refine_round=None if shared is None else shared.refine_round,
                               extract_round=None if shared is None else shared.extract_round)
        pieces_by = None if shared is None else board.pieces().tiles_by_worker()
    finally:
        if board is not None:
            board.forget()  # helpers stop; the levels go (a 1,000-tile scene holds ~50 MB)
            board.pieces().forget()
    if cache is not None and (mesh.decoder_queries or encoding.values.nbytes != held_bytes):
        cache.put_values(spec.cloud_id, encoding, bool(mesh.decoder_queries))
    shared_seconds = {} if shared is None else shared.seconds()  # the tiles and pieces here
    points = colours = encoding = shared = None  # (a survey's) memory: to the file
    report(JobProgress(stage="writing", tiles_done=clock.done, tiles_total=clock.total,
                       workers=clock.workers))
    with_colours = time.monotonic()
    data = write_mesh(mesh, spec.fmt)
    spool.put_result(spec.job_id, spec.fmt, data)
    seconds = {"read": read_s, **mesh.timings, "write": time.monotonic() - with_colours}
    seconds.pop("total", None)
    for stage, value in shared_seconds.items():
        seconds[stage] = seconds.get(stage, 0.0) + value
    if "colour" in shared_seconds:  # (coloured as they were extracted)
        seconds["marching_cubes"] -= shared_seconds["colour"]
    seconds = {stage: round(value, 3) for stage, value in seconds.items()}
    seconds["wall"] = round(time.monotonic() - started, 3)
    log.info("job %s: %s", spec.job_id, seconds)
    return {"format": spec.fmt, "resolution": spec.resolution, "bytes": len(data),
            "vertices": len(mesh.vertices),
            "faces": len(mesh.faces), "decoder_queries": mesh.decoder_queries,
            "tiles": mesh.tiles, "pieces_by_worker": pieces_by, "seconds": seconds,
            "etag": mesh_etag(engine, spec.cloud_id, asked_size(spec.resolution, spec.voxel),
                              spec.fmt, region,
                              spec.ensemble, spec.meshing, cleanup)}


def failure_body(error: BaseException, timeout_s: float | None = None) -> ErrorBody:
    """The error body of a failed job: what the synchronous endpoint answers for the same
    failure (422 for bad input or no surface), 413 past the job's time limit, else 500."""
    if isinstance(error, (InputError, ApiError)):
        return engine_error_body(error)
    if isinstance(error, JobTimeoutException):
        return ErrorBody(status=413, error="too_large",
                         message=f"the job ran longer than {timeout_s} s (SURFR_JOB_TIMEOUT_S): "
                                 "ask for a lower resolution, a smaller ensemble or a region")
    log.error("job failed", exc_info=error)
    return ErrorBody(status=500, error="internal", message="internal error; it has been logged")


def run_controlled(spec: JobSpec, engine: Engine, cache: EncodingCache | None, spool: Spool,
                   report: Report, control: WorkControl, trim_memory: bool = True,
                   sharing: TileSharing | None = None) -> dict:
    """:func:`run_job` under ``control`` (its ``cancel`` stops the work at the next decoder
    batch with WorkCancelled); the spool entry is marked ended whatever happens."""
    try:
        with checked(control):
            return run_job(spec, engine, cache, spool, report, sharing)
    finally:
        spool.end(spec.job_id)
        if trim_memory:
            release_memory()
