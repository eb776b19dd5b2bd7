"""Stopping engine work between decoder batches: a client gone, a request's decoding budget spent.

numpy and onnxruntime calls cannot be interrupted, but a mesh or an SDF query is thousands of
decoder batches (``Engine.model_sdf``): the engine calls :func:`current_check` once per call and
the check it returns before each batch, with the batch's query count. Outside a
:func:`checked` block the check does nothing, so the library and the CLI are unaffected; the
service runs each job inside one (``surfr.api.jobs``) whose :class:`WorkControl` raises
:class:`WorkCancelled` once the request's client has gone, or :class:`BudgetExceeded` once the
job has asked for more decoder queries than the request's budget.
"""
from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

Check = Callable[[int], None]
"""Called with the number of decoder queries about to run; raises to stop the work."""

_CHECK: ContextVar[Check | None] = ContextVar("surfr_work_check", default=None)


class WorkCancelled(Exception):
    """Engine work stopped between two decoder batches because nobody waits for it."""


class BudgetExceeded(WorkCancelled):
    """Engine work stopped because it needed more decoder queries than its budget."""

    def __init__(self, budget: int):
        super().__init__(f"more than {budget} decoder queries")
        self.budget = budget


def _no_check(queries: int) -> None:
    pass


def current_check() -> Check:
    """The check of the job running in this thread (a no-op outside :func:`checked`)."""
    return _CHECK.get() or _no_check


@contextmanager
def checked(check: Check) -> Iterator[None]:
    """Engine calls in this block (this thread) run ``check`` before each decoder batch."""
    token = _CHECK.set(check)
    try:
        yield
    finally:
        _CHECK.reset(token)


class WorkControl:
    """One job's check: cancelled from any thread (``cancel``), counting decoder queries
    against ``budget`` (None: no budget)."""

    def __init__(self, budget: int | None = None):
        self.budget = budget
        self.decoded = 0
        self._cancelled = threading.Event()
        self._lock = threading.Lock()

    def cancel(self) -> None:
        self._cancelled.set()

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    def __call__(self, queries: int) -> None:
        if self._cancelled.is_set():
            raise WorkCancelled("the client went away")
        with self._lock:  # decoder batches run side by side
            self.decoded += queries
            if self.budget is not None and self.decoded > self.budget:
                raise BudgetExceeded(self.budget)
