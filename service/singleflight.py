"""One run of a piece of async work per key at a time in this process.

Six identical uploads arriving together must encode once: the first caller for a key runs the
work, callers that arrive while it runs await its result instead of starting their own. If the
leader fails (its client went away, the engine refused), waiting callers run the work
themselves, one after another through the same rule, so nobody inherits another's error.
"""
from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Generic, TypeVar

T = TypeVar("T")
_FAILED = object()


class SingleFlight(Generic[T]):
    """Use from one event loop only (it needs no lock)."""

    def __init__(self) -> None:
        self._running: dict[str, asyncio.Future] = {}

    def __len__(self) -> int:
        """Keys whose work is running now."""
        return len(self._running)

    async def run(self, key: str, work: Callable[[], Awaitable[T]]) -> tuple[T, bool]:
        """(the result of ``work()`` for ``key``, whether this call ran it)."""
        while (running := self._running.get(key)) is not None:
            outcome = await asyncio.shield(running)
            if outcome is not _FAILED:
                return outcome, False
        finished = asyncio.get_running_loop().create_future()
        self._running[key] = finished
        outcome = _FAILED
        try:
            outcome = await work()
            return outcome, True
        finally:
            del self._running[key]
            finished.set_result(outcome)
