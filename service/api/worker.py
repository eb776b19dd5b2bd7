"""The ``surfr worker`` process: the engine loaded once, jobs taken from the RQ queue on Redis
and run by :func:`surfr.api.job_work.run_controlled`, progress written to each job's RQ meta;
helper jobs refine other workers' tiles. A job whose record Redis lost while it ran is dropped
with its files, never written back as a fragment."""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

from redis import Redis, RedisError
from rq import Queue, SimpleWorker, Worker, get_current_job
from rq.job import Job

from surfr.api.heartbeat import LIVE_BEATS, heartbeats
from surfr.api.job_work import (QUEUE_NAME, JobSpec, TileSharing, failure_body,
                                finished_progress, run_controlled)
from surfr.api.schemas import JobProgress
from surfr.api.settings import Settings
from surfr.api.spool import Spool
from surfr.api.tile_work import TileHelp, help_with_tiles
from surfr.cache import CacheUnavailable, EncodingCache
from surfr.cancellation import WorkCancelled, WorkControl, checked
from surfr.errors import InputError
from surfr.model.engine import Engine
from surfr.scene.tiles import TiledEncoding

log = logging.getLogger("surfr.jobs")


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


class JobLost(RuntimeError):
    """The job's record left Redis while the job ran: Redis restarted empty (nothing persisted)
    or the job was deleted. Nobody can ask for its result, so the work stops and leaves none."""


def job_recorded(job: Job, wait_s: float = 0.0) -> bool:
    """Whether Redis still holds ``job``'s record, asking again for up to ``wait_s`` while
    Redis does not answer (then True: RQ's own handling meets the dead connection, logs it)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return bool(job.connection.exists(job.key))
        except RedisError:
            if time.monotonic() >= deadline:
                return True
            time.sleep(0.25)


def save_progress(job: Job, progress: JobProgress) -> None:
    """Write ``progress`` to the job's RQ meta: skipped while Redis does not answer (the work
    goes on through a short outage); JobLost once Redis answers without the job (a save would
    write a fragment of a job into it)."""
    if not job_recorded(job):
        raise JobLost(f"job {job.id} is no longer in Redis")
    try:
        job.meta["progress"] = progress.model_dump()
        job.save_meta()
    except RedisError as error:
        log.warning("job %s: progress not saved: %s", job.id, error)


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
        save_progress(job, progress)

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
        if not job_recorded(job, state.settings.redis_outage_s):
            raise  # JobLost, or Redis back empty: SurfrWorker drops it
        job.meta["error"] = failure_body(error, state.settings.job_timeout_s).model_dump(
            exclude_none=True)
        job.save_meta()
        raise
    finally:
        state.running = None
    save_progress(job, finished_progress(last[0]))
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

    lost_job_id: str | None = None
    """The job that ended after Redis forgot it: RQ's settling of it is skipped."""

    def handle_execution_ended(self, job: Job, queue: Queue, heartbeat_ttl: int) -> None:
        # RQ's settling starts with a heartbeat that would write a fragment of the job
        self.lost_job_id = None if self._recorded(job) else job.id
        if self.lost_job_id is None:
            super().handle_execution_ended(job, queue, heartbeat_ttl)

    def handle_job_success(self, job: Job, queue: Queue, *args, **kwargs) -> None:
        if job.id != self.lost_job_id:
            super().handle_job_success(job, queue, *args, **kwargs)

    def handle_job_failure(self, job: Job, queue: Queue, *args, **kwargs) -> None:
        if job.id != self.lost_job_id:  # else RQ writes a failed job into a Redis that forgot it
            super().handle_job_failure(job, queue, *args, **kwargs)

    def _recorded(self, job: Job) -> bool:
        """Whether the job is still in Redis to be settled; if not, its files go too."""
        state = _WORKER
        if job_recorded(job, 0.0 if state is None else state.settings.redis_outage_s):
            return True
        log.warning("job %s left Redis while it ran (Redis restarted empty?); dropped", job.id)
        if state is not None:
            state.spool.remove(job.id)
        return False

    def kill_horse(self, sig=None) -> None:  # noqa: ARG002 - RQ's signature
        state = _WORKER
        if state is not None and state.running is not None:
            state.running.cancel()
