"""Per-key request rate limit (SURFR_RATE_LIMIT_PER_MINUTE): a token bucket per API key (per
client address when keys are off), per replica, over ``/v1`` requests; 429 + Retry-After.

A bucket holds up to ``per_minute`` tokens (the burst) and refills at ``per_minute / 60`` a
second. Behind a balancer with N replicas a key may get up to N times the limit.
"""
from __future__ import annotations

import math
import time

from starlette.types import ASGIApp, Receive, Scope, Send

from surfr.api.auth import API_PREFIX, OWNER_STATE
from surfr.api.errors import RateLimited, api_error_response

MAX_BUCKETS = 10_000
"""Buckets kept before full (idle) ones are dropped, so unknown addresses cannot grow memory."""


class TokenBuckets:
    """One bucket per caller; ``clock`` in seconds (monotonic)."""

    def __init__(self, per_minute: int, clock=time.monotonic):
        self.capacity = float(per_minute)
        self.refill_per_s = per_minute / 60.0
        self.clock = clock
        self._buckets: dict[str, tuple[float, float]] = {}  # caller -> (tokens, at)

    def take(self, caller: str) -> float:
        """0 when the request may go ahead (a token taken), else seconds until one is free."""
        now = self.clock()
        tokens, at = self._buckets.get(caller, (self.capacity, now))
        tokens = min(self.capacity, tokens + (now - at) * self.refill_per_s)
        if tokens >= 1.0:
            self._buckets[caller] = (tokens - 1.0, now)
            self._prune(now)
            return 0.0
        self._buckets[caller] = (tokens, now)
        return (1.0 - tokens) / self.refill_per_s

    def _prune(self, now: float) -> None:
        if len(self._buckets) <= MAX_BUCKETS:
            return
        full_after_s = self.capacity / self.refill_per_s
        self._buckets = {caller: state for caller, state in self._buckets.items()
                         if now - state[1] < full_after_s}


class RateLimitMiddleware:
    def __init__(self, app: ASGIApp, per_minute: int):
        self.app = app
        self.per_minute = per_minute
        self.buckets = TokenBuckets(per_minute) if per_minute > 0 else None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (self.buckets is None or scope["type"] != "http"
                or not scope["path"].startswith(API_PREFIX)):
            await self.app(scope, receive, send)
            return
        owner = scope.get("state", {}).get(OWNER_STATE)
        caller = f"key:{owner}" if owner else f"addr:{(scope.get('client') or ('?',))[0]}"
        wait_s = self.buckets.take(caller)
        if wait_s > 0:
            error = RateLimited(self.per_minute, max(1, math.ceil(wait_s)))
            await api_error_response(error)(scope, receive, send)
            return
        await self.app(scope, receive, send)
