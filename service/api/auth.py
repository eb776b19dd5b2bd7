"""Optional API keys (SURFR_API_KEYS): which paths need one, and who the caller is.

With keys on, every ``/v1`` request needs a configured key, as ``Authorization: Bearer <key>``
or ``X-API-Key: <key>``, else 401. ``/metrics`` and the OpenAPI docs follow their settings;
``/healthz``, ``/readyz`` and everything else (the web page and its assets) stay open. The
middleware puts the caller's owner id (:func:`surfr.api.ownership.owner_of`) in the request
state for the routes (cloud ownership) and the rate limiter.
"""
from __future__ import annotations

import hmac
import math

from starlette.types import ASGIApp, Receive, Scope, Send

from surfr.api.errors import RateLimited, Unauthorized, api_error_response
from surfr.api.ownership import owner_of
from surfr.api.buckets import TokenBuckets
from surfr.api.settings import Settings

API_PREFIX = "/v1/"
DOCS_PATHS = ("/docs", "/redoc", "/openapi.json")
METRICS_PATH = "/metrics"
OWNER_STATE = "owner"
"""Key of the caller's owner id in the ASGI scope's ``state`` (None: keys are off)."""


def needs_key(path: str, settings: Settings) -> bool:
    """Whether a request for ``path`` must carry an API key (when keys are on)."""
    if path.startswith(API_PREFIX):
        return True
    if path == METRICS_PATH:
        return settings.metrics_need_key
    if path.startswith(DOCS_PATHS):
        return settings.docs_need_key
    return False


def presented_key(headers: dict[bytes, bytes]) -> str | None:
    """The key in ``Authorization: Bearer`` or ``X-API-Key``, if any."""
    authorization = headers.get(b"authorization", b"").decode("latin-1")
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    key = headers.get(b"x-api-key", b"").decode("latin-1").strip()
    return key or None


class ApiKeyMiddleware:
    def __init__(self, app: ASGIApp, settings: Settings, owner_secret: bytes = b""):
        self.app = app
        self.settings = settings
        self.owner_secret = owner_secret
        self.keys = tuple(key.encode() for key in settings.api_key_list)
        per_minute = settings.auth_failures_per_minute
        self.failures = TokenBuckets(per_minute) if per_minute > 0 else None

    def _known(self, key: str) -> bool:
        candidate = key.encode("latin-1", "replace")
        return any(hmac.compare_digest(candidate, known) for known in self.keys)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.keys:
            await self.app(scope, receive, send)
            return
        key = presented_key(dict(scope["headers"]))
        address = (scope.get("client") or ("?",))[0]
        if self.failures is not None and key is not None and needs_key(scope["path"],
                                                                        self.settings):
            wait_s = self.failures.wait(address)
            if wait_s > 0:  # too many wrong keys from here: no key is checked until it refills
                error = RateLimited(self.settings.auth_failures_per_minute,
                                    max(1, math.ceil(wait_s)),
                                    "requests with an unknown API key from this address")
                await api_error_response(error)(scope, receive, send)
                return
        if key is not None and self._known(key):
            scope.setdefault("state", {})[OWNER_STATE] = owner_of(key, self.owner_secret)
        elif needs_key(scope["path"], self.settings):
            if key is not None and self.failures is not None:
                self.failures.take(address)
            problem = "no API key" if key is None else "an unknown API key"
            error = Unauthorized(f"this request carries {problem}: send a key of this service "
                                 "as 'Authorization: Bearer <key>' or 'X-API-Key: <key>'")
            await api_error_response(error)(scope, receive, send)
            return
        await self.app(scope, receive, send)


EXPOSED_HEADERS = ("X-Cloud-Id", "X-Mesh-Vertices", "X-Mesh-Faces", "Server-Timing",
                   "Retry-After")
"""Response headers a browser page may read (CORS)."""


def cors_options(settings: Settings) -> dict:
    """Keyword arguments of Starlette's CORSMiddleware for SURFR_CORS_ORIGINS."""
    return {"allow_origins": list(settings.cors_origin_list),
            "allow_methods": ["GET", "POST", "DELETE", "OPTIONS"],
            "allow_headers": ["Authorization", "X-API-Key", "Content-Type"],
            "expose_headers": list(EXPOSED_HEADERS), "max_age": 600}
