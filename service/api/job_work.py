"""What a job does, wherever it runs: its cloud from the spool, encoded (or found in the
encoding cache), meshed exactly as ``POST /v1/reconstruct`` meshes it, the file written back to
the spool; progress reported as it goes.

The same :func:`run_job` runs in the API process's background thread (no Redis,
``surfr.api.job_queue.LocalJobs``) and in a ``surfr worker`` process (:func:`rq_job`, called by
RQ in :class:`SurfrWorker`), so a job's bytes are the synchronous endpoint's bytes.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from redis import Redis, RedisError
from rq import Queue, SimpleWorker, Worker, get_current_job
from rq.timeouts import JobTimeoutException

from surfr.api.errors import ApiError, engine_error_body
from surfr.api.heartbeat import LIVE_BEATS, heartbeats
from surfr.api.mesh_endpoints import cleanup_options, mesh_etag, parse_region
from surfr.api.schemas import ErrorBody, JobProgress
from surfr.api.settings import Settings
from surfr.api.spool import Spool
from surfr.api.tile_work import (TileBoard, TileExtractor, TileHelp, TileRefiner,
                                 help_with_tiles, shared_extraction, shared_rounds)
from surfr.cache import CacheUnavailable, EncodingCache
from surfr.cancellation import WorkCancelled, WorkControl, checked
from surfr.errors import InputError
from surfr.io.formats import write_mesh
from surfr.memory import release_memory
from surfr.model.engine import Engine
from surfr.options import MeshOptions
from surfr.pipeline import mesh_and_colour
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

    def parameters(self) -> dict:
        return {"resolution": self.resolution, "format": self.fmt, "region": self.region,
                "ensemble": self.ensemble, "raw": self.raw, "surface": self.surface}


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
        if sharing is not None and spec.points > engine.tiles.tile_above_points:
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
    return {"format": spec.fmt, "bytes": len(data), "vertices": len(mesh.vertices),
            "faces": len(mesh.faces), "decoder_queries": mesh.decoder_queries,
            "tiles": mesh.tiles, "pieces_by_worker": pieces_by, "seconds": seconds,
            "etag": mesh_etag(engine, spec.cloud_id, spec.resolution, spec.fmt, region,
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


# --- The worker side: ``surfr worker`` -------------------------------------------------------

@dataclass
class WorkerState:
    """What a worker process loads once and keeps between jobs."""

    settings: Settings
    engine: Engine
    cache: EncodingCache | None
    spool: Spool
    redis: Redis | None = None
    name: str = ""
    worker: Worker | None = None
    running: WorkControl | None = None


_WORKER: WorkerState | None = None

PROGRESS_SAVE_S = 0.5
"""A worker writes a job's progress to Redis at most this often (stage changes always)."""


def rq_job(spec: JobSpec) -> dict:
    """The function RQ runs for each job, in a :class:`SurfrWorker` process."""
    state = _WORKER
    if state is None:
        raise RuntimeError("SurfR jobs run in `surfr worker` processes")
    job = get_current_job()
    saved = {"at": 0.0, "stage": ""}
    last = [JobProgress()]

    def report(progress: JobProgress) -> None:
        last[0] = progress
        now = time.monotonic()
        if progress.stage == saved["stage"] and now - saved["at"] < PROGRESS_SAVE_S:
            return
        saved.update(at=now, stage=progress.stage)
        job.meta["progress"] = progress.model_dump()
        job.save_meta()

    state.running = WorkControl()
    sharing = None if state.redis is None else TileSharing(
        state.redis, state.name, state.settings.tile_lease_s, state.settings.job_timeout_s)
    try:
        with heartbeats(state.worker, job, state.settings.worker_heartbeat_s):
            result = run_controlled(spec, state.engine, state.cache, state.spool, report,
                                    state.running, state.settings.trim_memory, sharing)
    except WorkCancelled:
        log.info("job %s cancelled", spec.job_id)
        raise  # RQ marks it stopped (send_stop_job_command asked for it)
    except BaseException as error:
        job.retries_left = 0  # retries are for a worker that died, not for the job's own fault
        job.meta["error"] = failure_body(error, state.settings.job_timeout_s).model_dump(
            exclude_none=True)
        job.save_meta()
        raise
    finally:
        state.running = None
    job.meta["progress"] = finished_progress(last[0]).model_dump()
    job.save_meta()
    return result


def rq_tile_help(help_spec: TileHelp) -> int:
    """The function RQ runs for a helper: refine tiles of another worker's job (its cloud from
    the encoding cache, else from the spool) until that job's board closes."""
    state = _WORKER
    if state is None or state.redis is None:
        raise RuntimeError("SurfR jobs run in `surfr worker` processes")
    tiled = None
    if state.cache is not None:
        try:
            tiled = state.cache.get(help_spec.cloud_id)
        except CacheUnavailable:
            tiled = None
    if not isinstance(tiled, TiledEncoding):
        try:
            points = state.spool.cloud(help_spec.job_id)
        except (FileNotFoundError, InputError):
            return 0  # the job has ended
        tiled = state.engine.encode(points)
    if not isinstance(tiled, TiledEncoding):
        return 0
    state.running = WorkControl()
    try:
        with checked(state.running):
            return help_with_tiles(help_spec, state.engine, tiled, state.redis, state.name,
                                   state.spool.colours(help_spec.job_id))
    except WorkCancelled:
        return 0
    finally:
        state.running = None


def run_worker(settings: Settings, burst: bool = False) -> None:
    """Load the engine once, then take jobs from the queue on SURFR_REDIS_URL until stopped
    (``burst``: until the queue is empty)."""
    global _WORKER
    from surfr.api.app import build_cache  # the app module builds an app: only when needed

    if settings.redis_url is None:
        raise InputError("`surfr worker` needs SURFR_REDIS_URL (redis://host:6379/0); without "
                         "Redis, `surfr serve` runs jobs in its own process")
    engine = Engine(settings.artifacts, threads=settings.threads, precision=settings.precision)
    if settings.warm_up:
        log.info("engine warmed up in %.2f s", engine.warm_up())
    cache = build_cache(settings, engine.graphs_id, engine.scales)
    _WORKER = WorkerState(settings, engine, cache, Spool.from_settings(settings))
    connection = Redis.from_url(settings.redis_url)
    try:
        connection.ping()
    except RedisError as error:
        raise InputError(f"cannot reach Redis at SURFR_REDIS_URL={settings.redis_url}: "
                         f"{error}") from None
    # an idle worker looks for abandoned jobs (RqJobs' retries) every few heartbeats
    beat = settings.worker_heartbeat_s
    worker = SurfrWorker([QUEUE_NAME], connection=connection,
                         worker_ttl=max(16, math.ceil(6 * beat)),
                         maintenance_interval=max(2, math.ceil(LIVE_BEATS * beat)))
    _WORKER.redis, _WORKER.name, _WORKER.worker = connection, worker.name, worker
    log.info("SurfR worker %s: model %s, queue %r on %s, spool %s", worker.name,
             engine.model_version, QUEUE_NAME, settings.redis_url, _WORKER.spool.folder)
    worker.work(burst=burst, with_scheduler=False)


class SurfrWorker(SimpleWorker):
    """RQ's SimpleWorker (each job in the worker's own process, where the engine stays loaded;
    no fork per job). RQ "kills the horse" to stop a job (``send_stop_job_command``); here that
    cancels the running job's work control, which stops it at its next decoder batch."""

    def kill_horse(self, sig=None) -> None:  # noqa: ARG002 - RQ's signature
        state = _WORKER
        if state is not None and state.running is not None:
            state.running.cancel()
