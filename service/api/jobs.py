"""Engine work off the event loop, a bounded number of jobs at a time.

Encoding and meshing are CPU-bound numpy/onnxruntime calls: each runs in a worker thread so the
event loop keeps answering (health checks, cache hits), and at most ``max_concurrent`` run at
once so the cores are not oversubscribed. A request that finds every slot busy waits up to
``queue_timeout_s`` and is then refused with :class:`Saturated` (503 + Retry-After); one whose
client goes away while it waits is dropped (499) before it takes a slot. After each job glibc is
asked to return freed heap pages to the system (:func:`surfr.memory.release_memory`,
SURFR_TRIM_MEMORY).

A job runs under a :class:`~surfr.cancellation.WorkControl` checked before each decoder batch:
once its client has gone (polled every ``CLIENT_POLL_S`` while it runs) it stops and its slot
is freed (499), and once it has asked for more than SURFR_MAX_DECODER_QUERIES decoder queries it
stops with 413. A job whose estimated decoder queries (``cost``) exceed SURFR_LONG_JOB_QUERIES
is *long*: long jobs may hold all slots but SURFR_SHORT_JOB_SLOTS (at least one), so heavy
clients cannot starve uploads and ordinary meshes.
"""
from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import TypeVar

from anyio import to_thread
from fastapi import Request

from surfr.api.errors import ClientClosedRequest, PayloadTooLarge, Saturated
from surfr.api.metrics import Metrics
from surfr.cancellation import BudgetExceeded, WorkCancelled, WorkControl, checked
from surfr.memory import release_memory

T = TypeVar("T")

CLIENT_POLL_S = 0.25
"""How often a queued job checks whether its client is still there, in seconds."""


class JobRunner:
    def __init__(self, max_concurrent: int, queue_timeout_s: float, retry_after_s: int,
                 metrics: Metrics, trim_memory: bool = True, short_job_slots: int = 0,
                 long_job_queries: int | None = None, max_decoder_queries: int | None = None):
        self.queue_timeout_s = queue_timeout_s
        self.trim_memory = trim_memory
        self.retry_after_s = retry_after_s
        self.metrics = metrics
        self.long_job_queries = long_job_queries
        self.max_decoder_queries = max_decoder_queries
        self._slots = asyncio.Semaphore(max_concurrent)
        self._long_slots = asyncio.Semaphore(max(1, max_concurrent - short_job_slots))

    def for_request(self, request: Request) -> RequestJobs:
        """This runner, dropping the request's queued jobs once its client has gone."""
        return RequestJobs(self, request.is_disconnected)

    def is_long(self, cost: int) -> bool:
        return self.long_job_queries is not None and cost > self.long_job_queries

    async def run(self, job: Callable[..., T], *args: object,
                  client_gone: Callable[[], Awaitable[bool]] | None = None, cost: int = 0) -> T:
        """``job(*args)`` in a worker thread once a slot is free (a long job's too, for a
        ``cost`` over SURFR_LONG_JOB_QUERIES); Saturated if none frees in time,
        ClientClosedRequest if ``client_gone()`` turns true while it waits or runs (the work
        stops at its next decoder batch), PayloadTooLarge past the decoding budget.

        The slot is released when the work has really stopped.
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.queue_timeout_s
        held = []
        try:
            for slots in ((self._long_slots, self._slots) if self.is_long(cost)
                          else (self._slots,)):
                await self._acquire(slots, client_gone, deadline)
                held.append(slots)
            self.metrics.jobs_running.inc()
            try:
                return await self._run_controlled(job, args, client_gone)
            finally:
                self.metrics.jobs_running.dec()
        finally:
            for slots in held:
                slots.release()
            if held and self.trim_memory:
                await to_thread.run_sync(release_memory)

    async def _run_controlled(self, job: Callable[..., T], args: tuple,
                              client_gone: Callable[[], Awaitable[bool]] | None) -> T:
        control = WorkControl(self.max_decoder_queries)

        def controlled() -> T:
            with checked(control):
                return job(*args)

        watcher = (asyncio.ensure_future(_watch(client_gone, control))
                   if client_gone is not None else None)
        try:
            return await to_thread.run_sync(controlled)
        except BudgetExceeded as error:
            raise PayloadTooLarge(
                f"this request needs more than {error.budget} decoder queries "
                "(SURFR_MAX_DECODER_QUERIES): ask for fewer queries, a smaller ensemble, a "
                "lower resolution or a region") from None
        except WorkCancelled:
            raise ClientClosedRequest("the client went away while its job ran; the job was "
                                      "stopped") from None
        finally:
            if watcher is not None:
                watcher.cancel()

    async def _acquire(self, slots: asyncio.Semaphore,
                       client_gone: Callable[[], Awaitable[bool]] | None,
                       deadline: float) -> None:
        if not slots.locked():
            await slots.acquire()  # a slot is free: taken at once
            return
        loop = asyncio.get_running_loop()
        acquire = asyncio.ensure_future(slots.acquire())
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
                slots.release()  # acquired just as we gave up: hand the slot on
            raise


async def _watch(client_gone: Callable[[], Awaitable[bool]], control: WorkControl) -> None:
    """Cancel ``control`` once ``client_gone()`` turns true (polled every CLIENT_POLL_S)."""
    while not await client_gone():
        await asyncio.sleep(CLIENT_POLL_S)
    control.cancel()


class RequestJobs:
    """A :class:`JobRunner` bound to one request (what the routes' ``jobs`` dependency is)."""

    def __init__(self, runner: JobRunner, client_gone: Callable[[], Awaitable[bool]]):
        self.runner = runner
        self.client_gone = client_gone

    async def run(self, job: Callable[..., T], *args: object, cost: int = 0) -> T:
        """``job(*args)`` as :meth:`JobRunner.run` runs it; ``cost``: its estimated decoder
        queries (a long job above SURFR_LONG_JOB_QUERIES)."""
        return await self.runner.run(job, *args, client_gone=self.client_gone, cost=cost)
