"""Long reconstructions as jobs: submitted, watched, fetched and cancelled through one interface,
run by RQ workers (``surfr worker``) on SURFR_REDIS_URL, or without Redis in a background thread
of the API process.

:class:`RqJobs` keeps nothing itself: a job's state is RQ's (queued, started, finished, failed,
stopped, canceled), its progress and error are the job's RQ ``meta`` written by the worker, its
mesh is in the spool. :class:`LocalJobs` holds the same in memory and runs one job at a time.
Both run :func:`surfr.api.job_work.run_job`, so the bytes are the same.
"""
from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from typing import Protocol

from redis import Redis, RedisError
from rq import Queue, Retry
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job

from surfr.api.errors import QueueUnavailable
from surfr.api.job_work import (QUEUE_NAME, JobSpec, failure_body, finished_progress,
                                 run_controlled)
from surfr.api.schemas import ErrorBody, JobInfo, JobProgress, JobState
from surfr.api.settings import Settings
from surfr.api.spool import JOB_ID, Spool
from surfr.api.worker import rq_job
from surfr.cache import EncodingCache
from surfr.cancellation import WorkCancelled, WorkControl
from surfr.model.engine import Engine

log = logging.getLogger("surfr.jobs")

ENDED_STATES = ("finished", "failed", "cancelled")


def job_info(spec: JobSpec, state: JobState, progress: JobProgress, started_at: float | None,
             ended_at: float | None, error: ErrorBody | None, result: dict | None) -> JobInfo:
    return JobInfo(id=spec.job_id, state=state, progress=progress, cloud_id=spec.cloud_id,
                   points=spec.points, parameters=spec.parameters(), created_at=spec.created_at,
                   started_at=started_at, ended_at=ended_at, error=error, result=result)


class JobQueue(Protocol):
    """What the /v1/jobs routes need of a queue (blocking calls: run them off the loop)."""

    spool: Spool

    def submit(self, spec: JobSpec) -> JobInfo:
        """Queue a job whose cloud is already in the spool."""

    def info(self, job_id: str) -> tuple[JobInfo, str | None] | None:
        """The job and its owner, or None: unknown or expired."""

    def cancel(self, job_id: str) -> None:
        """Cancel a queued job; ask a running one to stop (at its next decoder batch)."""

    def forget(self, job_id: str) -> None:
        """Remove an ended job and its mesh now."""

    def waiting(self) -> int:
        """Jobs queued now, waiting for a worker."""

    def close(self) -> None: ...


@dataclass
class _LocalJob:
    spec: JobSpec
    control: WorkControl = field(default_factory=WorkControl)
    state: JobState = "queued"
    progress: JobProgress = field(default_factory=JobProgress)
    started_at: float | None = None
    ended_at: float | None = None
    error: ErrorBody | None = None
    result: dict | None = None


class LocalJobs:
    """Jobs run one at a time in a background thread of this process (no Redis): ``surfr
    serve`` alone answers /v1/jobs. Jobs are lost when the process stops."""

    def __init__(self, settings: Settings, engine: Engine, cache: EncodingCache,
                 spool: Spool):
        self.settings, self.engine, self.cache, self.spool = settings, engine, cache, spool
        self._jobs: dict[str, _LocalJob] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(1, "surfr-job")

    def submit(self, spec: JobSpec) -> JobInfo:
        job = _LocalJob(spec)
        with self._lock:
            self._expire()
            self._jobs[spec.job_id] = job
        self._pool.submit(self._run, job)
        return self._info(job)

    def _run(self, job: _LocalJob) -> None:
        with self._lock:
            if job.control.cancelled:  # cancelled while queued
                return
            job.state, job.started_at = "running", time.time()

        def report(progress: JobProgress) -> None:
            job.progress = progress

        try:
            job.result = run_controlled(job.spec, self.engine, self.cache, self.spool, report,
                                        job.control, self.settings.trim_memory)
            job.state, job.progress = "finished", finished_progress(job.progress)
        except WorkCancelled:
            job.state = "cancelled"
        except Exception as error:  # every failure becomes the job's error body
            job.state, job.error = "failed", failure_body(error, self.settings.job_timeout_s)
        job.ended_at = time.time()

    def _info(self, job: _LocalJob) -> JobInfo:
        return job_info(job.spec, job.state, job.progress, job.started_at, job.ended_at,
                        job.error, job.result)

    def _expire(self) -> None:
        limit = time.time() - self.settings.job_result_ttl_s
        for job_id in [i for i, job in self._jobs.items()
                       if job.ended_at is not None and job.ended_at < limit]:
            del self._jobs[job_id]

    def info(self, job_id: str) -> tuple[JobInfo, str | None] | None:
        with self._lock:
            self._expire()
            job = self._jobs.get(job_id)
        return None if job is None else (self._info(job), job.spec.owner)

    def cancel(self, job_id: str) -> None:
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or job.state in ENDED_STATES:
                return
            job.control.cancel()  # a running job stops at its next decoder batch
            queued = job.state == "queued"
            if queued:
                job.state, job.ended_at = "cancelled", time.time()
        if queued:
            self.spool.end(job_id)

    def forget(self, job_id: str) -> None:
        with self._lock:
            self._jobs.pop(job_id, None)
        self.spool.remove(job_id)

    def waiting(self) -> int:
        return sum(job.state == "queued" for job in list(self._jobs.values()))

    def close(self) -> None:
        for job in list(self._jobs.values()):
            job.control.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)


_RQ_STATES: dict[str, JobState] = {
    "created": "queued", "queued": "queued", "deferred": "queued", "scheduled": "queued",
    "rate_limited": "queued", "ready_to_enqueue": "queued", "started": "running",
    "finished": "finished", "failed": "failed", "stopped": "cancelled", "canceled": "cancelled"}


def _timestamp(moment: datetime | None) -> float | None:
    return None if moment is None else moment.timestamp()


class RqJobs:
    """Jobs on RQ's queue ``surfr`` in SURFR_REDIS_URL, run by ``surfr worker`` processes."""

    def __init__(self, settings: Settings, spool: Spool):
        self.settings, self.spool = settings, spool
        self._redis = Redis.from_url(settings.redis_url, socket_timeout=settings.redis_timeout_s,
                                     socket_connect_timeout=settings.redis_timeout_s)
        self._queue = Queue(QUEUE_NAME, connection=self._redis)

    def _call(self, work, *args):
        try:
            return work(*args)
        except RedisError as error:
            log.warning("job queue unreachable: %s", error)
            raise QueueUnavailable(self.settings.retry_after_s) from None

    def _fetch(self, job_id: str) -> Job | None:
        if not JOB_ID.match(job_id):
            return None
        try:
            return self._call(Job.fetch, job_id, self._redis)
        except NoSuchJobError:
            return None

    def submit(self, spec: JobSpec) -> JobInfo:
        settings = self.settings
        self._call(lambda: self._queue.enqueue(
            rq_job, spec, job_id=spec.job_id, job_timeout=settings.job_timeout_s,
            result_ttl=settings.job_result_ttl_s, failure_ttl=settings.job_result_ttl_s,
            ttl=settings.job_queued_ttl_s, meta={"progress": JobProgress().model_dump()},
            retry=Retry(max=settings.job_retries) if settings.job_retries else None,
            description=f"mesh {spec.cloud_id[:16]} at {spec.resolution}"))
        return job_info(spec, "queued", JobProgress(), None, None, None, None)

    def info(self, job_id: str) -> tuple[JobInfo, str | None] | None:
        job = self._fetch(job_id)
        if job is None:
            return None
        spec: JobSpec = job.args[0]
        state = _RQ_STATES.get(self._call(job.get_status), "queued")
        meta = job.meta
        error = None
        if state == "failed":
            error = ErrorBody(**meta["error"]) if "error" in meta else ErrorBody(
                status=500, error="worker_lost", message="the worker running this job stopped "
                "before it ended (killed, or out of memory); submit the job again")
        result = self._call(job.return_value) if state == "finished" else None
        progress = JobProgress(**meta.get("progress", {}))
        return (job_info(spec, state, progress, _timestamp(job.started_at),
                         _timestamp(job.ended_at), error, result), spec.owner)

    def cancel(self, job_id: str) -> None:
        job = self._fetch(job_id)
        if job is None:
            return
        status = self._call(job.get_status)
        if _RQ_STATES.get(status) == "queued":
            try:
                self._call(job.cancel)
            except InvalidJobOperation:  # cancelled meanwhile
                pass
            self.spool.end(job_id)
        elif status == "started":
            try:
                self._call(send_stop_job_command, self._redis, job_id)
            except InvalidJobOperation:  # it ended meanwhile
                pass

    def forget(self, job_id: str) -> None:
        job = self._fetch(job_id)
        if job is not None:
            self._call(job.delete)
        self.spool.remove(job_id)

    def waiting(self) -> int:
        return self._call(lambda: self._queue.count)

    def close(self) -> None:
        self._redis.close()


def build_job_queue(settings: Settings, engine: Engine, cache: EncodingCache) -> JobQueue:
    """RQ on SURFR_REDIS_URL when it is set, else jobs in this process."""
    spool = Spool.from_settings(settings)
    spool.sweep()
    if settings.redis_url is None:
        return LocalJobs(settings, engine, cache, spool)
    return RqJobs(settings, spool)
