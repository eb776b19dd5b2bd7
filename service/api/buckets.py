"""Token buckets by caller: the request rate limit's and the failed-authentication limit's."""
from __future__ import annotations

import time
from collections import OrderedDict

MAX_BUCKETS = 10_000
"""Buckets kept at most: the least recently used go first, so unknown addresses cannot grow
memory (an evicted caller starts again with a full bucket)."""


class TokenBuckets:
    """One bucket per caller, least recently used first; ``clock`` in seconds (monotonic)."""

    def __init__(self, per_minute: int, clock=time.monotonic):
        self.capacity = float(per_minute)
        self.refill_per_s = per_minute / 60.0
        self.clock = clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # (tokens, at)

    def __len__(self) -> int:
        return len(self._buckets)

    def _tokens(self, caller: str, now: float) -> float:
        tokens, at = self._buckets.get(caller, (self.capacity, now))
        return min(self.capacity, tokens + (now - at) * self.refill_per_s)

    def wait(self, caller: str) -> float:
        """Seconds until ``caller`` has a token (0: it has one now); takes none."""
        tokens = self._tokens(caller, self.clock())
        return 0.0 if tokens >= 1.0 else (1.0 - tokens) / self.refill_per_s

    def take(self, caller: str) -> float:
        """0 when the request may go ahead (a token taken), else seconds until one is free."""
        now = self.clock()
        tokens = self._tokens(caller, now)
        taken = tokens >= 1.0
        self._buckets[caller] = (tokens - 1.0 if taken else tokens, now)
        self._buckets.move_to_end(caller)
        self._prune(now)
        return 0.0 if taken else (1.0 - tokens) / self.refill_per_s

    def _prune(self, now: float) -> None:
        """Drop the least recently used buckets while there are too many, or while the oldest
        has refilled (it says nothing a fresh bucket would not): O(1) per request."""
        full_after_s = self.capacity / self.refill_per_s
        while self._buckets:
            oldest, (_, at) = next(iter(self._buckets.items()))
            if len(self._buckets) <= MAX_BUCKETS and now - at < full_after_s:
                return
            del self._buckets[oldest]
