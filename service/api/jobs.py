"""Engine work off the event loop, a bounded number of jobs at a time.

Encoding and meshing are CPU-bound numpy/onnxruntime calls: each runs in a worker thread so the
event loop keeps answering (health checks, cache hits), and at most ``max_concurrent`` run at
once so the cores are not oversubscribed. A request that finds every slot busy waits up to
``queue_timeout_s`` and is then refused with :class:`Saturated` (503 + Retry-After); one whose
client goes away while it waits is dropped (499) before it takes a slot. After each job glibc is
asked to return freed heap pages to the system (:func:`surfr.memory.release_memory`,
SURFR_TRIM_MEMORY).
"""
from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

from anyio import to_thread
from fastapi import Request

from surfr.api.errors import ClientClosedRequest, Saturated
from surfr.api.metrics import Metrics
from surfr.memory import release_memory

T = TypeVar("T")

CLIENT_POLL_S = 0.25
"""How often a queued job checks whether its client is still there, in seconds."""


class JobRunner:
    def __init__(self, max_concurrent: int, queue_timeout_s: float, retry_after_s: int,
                 metrics: Metrics, trim_memory: bool = True):
        self.queue_timeout_s = queue_timeout_s
        self.trim_memory = trim_memory
        self.retry_after_s = retry_after_s
        self.metrics = metrics
        self._slots = asyncio.Semaphore(max_concurrent)

    def for_request(self, request: Request) -> RequestJobs:
        """This runner, dropping the request's queued jobs once its client has gone."""
        return RequestJobs(self, request.is_disconnected)

    async def run(self, job: Callable[..., T], *args: object,
                  client_gone: Callable[[], Awaitable[bool]] | None = None) -> T:
        """``job(*args)`` in a worker thread once a slot is free; Saturated if none frees in
        time, ClientClosedRequest if ``client_gone()`` turns true while it waits.

        A job already running is not interrupted (numpy and onnxruntime cannot be): the slot is
        released when the work has really stopped.
        """
        await self._acquire(client_gone)
        self.metrics.jobs_running.inc()
        try:
            return await to_thread.run_sync(job, *args)
        finally:
            self.metrics.jobs_running.dec()
            self._slots.release()
            if self.trim_memory:
                await to_thread.run_sync(release_memory)

    async def _acquire(self, client_gone: Callable[[], Awaitable[bool]] | None) -> None:
        if not self._slots.locked():
            await self._slots.acquire()  # a slot is free: taken at once
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.queue_timeout_s
        acquire = asyncio.ensure_future(self._slots.acquire())
        try:
            while not acquire.done():
                remaining = deadline - loop.time()
                if remaining <= 0:
                    self.metrics.rejected_busy.inc()
                    raise Saturated(self.retry_after_s)
                await asyncio.wait({acquire}, timeout=min(CLIENT_POLL_S, remaining))
                if not acquire.done() and client_gone is not None and await client_gone():
                    raise ClientClosedRequest("the client went away while its job was queued; "
                                              "the job was dropped")
        except BaseException:
            if not acquire.cancel() and not acquire.cancelled() and acquire.exception() is None:
                self._slots.release()  # acquired just as we gave up: hand the slot on
            raise


class RequestJobs:
    """A :class:`JobRunner` bound to one request (what the routes' ``jobs`` dependency is)."""

    def __init__(self, runner: JobRunner, client_gone: Callable[[], Awaitable[bool]]):
        self.runner = runner
        self.client_gone = client_gone

    async def run(self, job: Callable[..., T], *args: object) -> T:
        return await self.runner.run(job, *args, client_gone=self.client_gone)
