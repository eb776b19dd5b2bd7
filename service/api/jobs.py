"""Engine work off the event loop, a bounded number of jobs at a time.

Encoding and meshing are CPU-bound numpy/onnxruntime calls: each runs in a worker thread so the
event loop keeps answering (health checks, cache hits), and at most ``max_concurrent`` run at
once so the cores are not oversubscribed. A request that finds every slot busy waits up to
``queue_timeout_s`` and is then refused with :class:`Saturated` (503 + Retry-After).
"""
from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import TypeVar

from anyio import to_thread

from service.api.errors import Saturated
from service.api.metrics import Metrics

T = TypeVar("T")


class JobRunner:
    def __init__(self, max_concurrent: int, queue_timeout_s: float, retry_after_s: int,
                 metrics: Metrics):
        self.queue_timeout_s = queue_timeout_s
        self.retry_after_s = retry_after_s
        self.metrics = metrics
        self._slots = asyncio.Semaphore(max_concurrent)

    async def run(self, job: Callable[..., T], *args: object) -> T:
        """``job(*args)`` in a worker thread once a slot is free; Saturated if none frees in time.

        A cancelled request (client gone) still waits for its thread, so the slot is released
        only when the work has really stopped.
        """
        try:
            async with asyncio.timeout(self.queue_timeout_s):
                await self._slots.acquire()
        except TimeoutError:
            self.metrics.rejected_busy.inc()
            raise Saturated(self.retry_after_s) from None
        self.metrics.jobs_running.inc()
        try:
            return await to_thread.run_sync(job, *args)
        finally:
            self.metrics.jobs_running.dec()
            self._slots.release()
