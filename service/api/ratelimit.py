"""Per-key request rate limit (SURFR_RATE_LIMIT_PER_MINUTE): a token bucket per API key (per
client address when keys are off), per replica, over ``/v1`` requests; 429 + Retry-After.

A bucket holds up to ``per_minute`` tokens (the burst) and refills at ``per_minute / 60`` a
second. Behind a balancer with N replicas a key may get up to N times the limit.
"""
from __future__ import annotations

import math

from starlette.types import ASGIApp, Receive, Scope, Send

from surfr.api.auth import API_PREFIX, OWNER_STATE
from surfr.api.buckets import MAX_BUCKETS, TokenBuckets  # noqa: F401 (re-exported)
from surfr.api.errors import RateLimited, api_error_response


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
