"""A running job's heartbeat: RQ's SimpleWorker runs a job in its own thread and so tells Redis
nothing while it runs; this thread renews the job's entry in RQ's started-job registry every
``SURFR_WORKER_HEARTBEAT_S``, so a job whose worker died (killed, out of memory, its machine
gone) is seen abandoned within ``LIVE_BEATS`` beats and run again by another worker (RQ's
``Retry``; ``SURFR_JOB_RETRIES``)."""
from __future__ import annotations

import logging
import math
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from redis import RedisError
from rq import Worker
from rq.job import Job

log = logging.getLogger("surfr.jobs")

LIVE_BEATS = 4
"""Beats missed before a running job counts as abandoned."""


def live_s(every_s: float) -> int:
    """Seconds a job's registry entry lives past its last beat."""
    return max(2, math.ceil(LIVE_BEATS * every_s))


@contextmanager
def heartbeats(worker: Worker, job: Job, every_s: float) -> Iterator[None]:
    """Beat for ``job`` on ``worker``'s current execution (now, then every ``every_s``) until
    the block ends."""
    stop = threading.Event()

    def beat() -> None:
        while True:
            execution = worker.execution
            if execution is None:
                return
            try:
                with worker.connection.pipeline() as pipe:
                    execution.heartbeat(job.started_job_registry, live_s(every_s), pipe)
                    pipe.execute()
            except RedisError as error:  # Redis away: the job itself will hear of it
                log.warning("job %s heartbeat failed: %s", job.id, error)
            if stop.wait(every_s):
                return

    thread = threading.Thread(target=beat, name=f"heartbeat {job.id}", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
