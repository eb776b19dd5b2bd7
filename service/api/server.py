"""How ``surfr serve`` runs uvicorn: which proxies' forwarded headers to trust, and the bounds on
connections that never finish their headers.

uvicorn trusts ``X-Forwarded-For`` from 127.0.0.1 by default and closes no connection that is
still sending its request head: a client could take any address it likes (walking around the
per-address limits), and a thousand connections dribbling their headers a byte a second would
stay open for ever. Here forwarded headers are honoured only from SURFR_TRUSTED_PROXIES, and the
HTTP protocol is uvicorn's h11 one with a deadline on the request head (:class:`HeadDeadline`,
nginx's ``client_header_timeout``), besides uvicorn's own bounds: the keep-alive timeout, the
connection limit (503 beyond it) and the largest request head.
"""
from __future__ import annotations

import asyncio
import json
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

from surfr.api.settings import Settings


class HeadDeadline(H11Protocol):
    """uvicorn's h11 protocol, closing a connection whose request head (request line and
    headers) has not fully arrived ``head_timeout_s`` after the connection opened or its last
    response ended: answered 408, then closed."""

    head_timeout_s: float = 10.0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_cycle = self.cycle
        self._head_deadline: asyncio.TimerHandle | None = None
        self._arm_head_deadline()

    def _arm_head_deadline(self) -> None:
        self._disarm_head_deadline()
        self._head_cycle = self.cycle
        self._head_deadline = self.loop.call_later(self.head_timeout_s, self._head_too_slow)

    def _disarm_head_deadline(self) -> None:
        if getattr(self, "_head_deadline", None) is not None:
            self._head_deadline.cancel()
            self._head_deadline = None

    def handle_events(self) -> None:
        super().handle_events()
        if self.cycle is not self._head_cycle:  # a request's head arrived
            self._disarm_head_deadline()

    def on_response_complete(self) -> None:
        self._arm_head_deadline()  # the next request's head has as long (keep-alive included)
        super().on_response_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_deadline()
        super().connection_lost(exc)

    def _head_too_slow(self) -> None:
        self._head_deadline = None
        if self.transport.is_closing() or self.cycle is not self._head_cycle:
            return
        body = json.dumps({"status": 408, "error": "header_timeout",
                           "message": f"the request head did not arrive within "
                                      f"{self.head_timeout_s:g} s"}).encode()
        self.transport.write(b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json"
                             b"\r\nconnection: close\r\ncontent-length: "
                             + str(len(body)).encode() + b"\r\n\r\n" + body)
        self.transport.close()


def trusted_proxies(settings: Settings) -> list[str]:
    return [part.strip() for part in (settings.trusted_proxies or "").split(",")
            if part.strip()]


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments of ``uvicorn.run`` for these settings (besides the app, host, port)."""
    proxies = trusted_proxies(settings)
    protocol = type("SurfrH11Protocol", (HeadDeadline,),
                    {"head_timeout_s": settings.header_timeout_s})
    return {"http": protocol, "proxy_headers": bool(proxies),
            "forwarded_allow_ips": proxies or [], "timeout_keep_alive": settings.keep_alive_s,
            "limit_concurrency": settings.max_connections,
            "h11_max_incomplete_event_size": settings.max_header_bytes}
