"""The service's edges: who the client is (forwarded headers only from trusted proxies), guessing
API keys (throttled per address), the limiter's memory, what /readyz tells strangers, owner ids,
and connections that never finish their headers. ``surfr serve`` runs as a real process where
uvicorn's own behaviour is what is tested.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from api_support import REPO, free_port, wait_until
from surfr.api import buckets
from surfr.api.app import create_app
from surfr.api.buckets import TokenBuckets
from surfr.api.ownership import owner_of
from surfr.api.settings import Settings

UNKNOWN = f"/v1/clouds/{'0' * 64}"


class Served:
    """``surfr serve`` in a subprocess on a free loopback port."""

    def __init__(self, env: dict[str, str], log: Path):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._log = open(log, "wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "surfr.cli", "serve", "--port", str(self.port)], cwd=REPO,
            env={**os.environ, "SURFR_THREADS": "1", "SURFR_WARM_UP": "false", **env},
            stdout=self._log, stderr=subprocess.STDOUT)

    def __enter__(self) -> "Served":
        def answers() -> bool:
            assert self.process.poll() is None, "surfr serve exited"
            try:
                return httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until(answers, 120, "surfr serve")
        return self

    def __exit__(self, *exc) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self._log.close()


# ------------------------------------------------------------------------- forwarded headers

def statuses_with_fresh_forwarded_for(url: str, count: int) -> list[int]:
    with httpx.Client(timeout=10) as http:
        return [http.get(f"{url}{UNKNOWN}", headers={"X-Forwarded-For": f"203.0.113.{i}"}
                         ).status_code for i in range(count)]


def test_a_fresh_forwarded_for_per_request_does_not_walk_around_the_rate_limit(tmp_path):
    with Served({"SURFR_RATE_LIMIT_PER_MINUTE": "30"}, tmp_path / "serve.log") as served:
        statuses = statuses_with_fresh_forwarded_for(served.url, 45)
    assert statuses.count(429) >= 10, statuses  # one client, one bucket: 30 then 429s


def test_forwarded_for_from_a_trusted_proxy_names_the_client(tmp_path):
    env = {"SURFR_RATE_LIMIT_PER_MINUTE": "30", "SURFR_TRUSTED_PROXIES": "127.0.0.1"}
    with Served(env, tmp_path / "serve.log") as served:
        statuses = statuses_with_fresh_forwarded_for(served.url, 45)
    assert 429 not in statuses and set(statuses) == {404}  # 45 clients behind the proxy


# ----------------------------------------------------------------------------- key guessing

def test_wrong_key_guessing_is_throttled_per_address():
    settings = Settings(threads=1, warm_up=False, api_keys="the-key",
                        auth_failures_per_minute=10)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        statuses = [client.get(UNKNOWN, headers={"X-API-Key": f"guess-{i}"}).status_code
                    for i in range(40)]
        assert statuses[:10] == [401] * 10 and set(statuses[10:]) == {429}, statuses
        blocked = client.get(UNKNOWN, headers={"X-API-Key": "the-key"})
        assert blocked.status_code == 429 and blocked.headers["retry-after"]  # keys unchecked
        assert "unknown API key" in blocked.json()["message"]


# ---------------------------------------------------------------------------- limiter memory

def test_token_buckets_stay_bounded_when_every_caller_is_recent(monkeypatch):
    monkeypatch.setattr(buckets, "MAX_BUCKETS", 100)
    limiter = TokenBuckets(30, clock=lambda: 1000.0)  # all at one instant: none refilled
    for caller in range(1000):
        limiter.take(f"addr:{caller}")
    assert len(limiter) == 100
    for _ in range(29):
        limiter.take("addr:999")  # the most recent caller kept its state
    assert limiter.take("addr:999") > 0


# ----------------------------------------------------------------------- readyz, owner ids

def test_readyz_without_a_key_says_only_whether_it_is_ready():
    settings = Settings(threads=1, warm_up=False, api_keys="the-key")
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        assert client.get("/readyz").json() == {"status": "ready"}
        full = client.get("/readyz", headers={"X-API-Key": "the-key"}).json()
        assert full["cache"]["backend"] == "memory" and full["model_version"]
        assert not any(char.isdigit() for char in full["cache"]["detail"])  # no contents


def test_owner_ids_are_hmacs_under_the_server_secret():
    key = "the-key"
    plain = hashlib.sha256(f"surfr-api-key:{key}".encode()).hexdigest()[:32]
    owner = owner_of(key, b"secret")
    assert owner == hmac.new(b"secret", f"surfr-api-key:{key}".encode(),
                             hashlib.sha256).hexdigest()
    assert owner != plain and not owner.startswith(plain)
    assert owner_of(key, b"another secret") != owner


# ------------------------------------------------------------------- slow and endless headers

def test_connections_dribbling_their_headers_are_closed(tmp_path):
    env = {"SURFR_HEADER_TIMEOUT_S": "1"}
    with Served(env, tmp_path / "serve.log") as served:
        sockets = [socket.create_connection(("127.0.0.1", served.port)) for _ in range(20)]
        request = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 200
        closed = [False] * len(sockets)
        try:
            for sock in sockets:
                sock.setblocking(False)
            for step in range(40):  # one byte each 0.2 s: 8 s at most
                for i, sock in enumerate(sockets):
                    if closed[i]:
                        continue
                    try:
                        sock.send(request[step:step + 1])
                        answer = sock.recv(4096)
                        closed[i] = answer == b"" or answer.startswith(b"HTTP/1.1 408")
                    except BlockingIOError:
                        pass
                    except OSError:
                        closed[i] = True
                if all(closed):
                    break
                time.sleep(0.2)
        finally:
            for sock in sockets:
                sock.close()
        assert all(closed), f"{closed.count(False)} of {len(closed)} slow connections still open"
        assert httpx.get(f"{served.url}/healthz", timeout=5).status_code == 200


def test_connections_beyond_the_limit_get_503(tmp_path):
    with Served({"SURFR_MAX_CONNECTIONS": "4"}, tmp_path / "serve.log") as served:
        idle = [socket.create_connection(("127.0.0.1", served.port)) for _ in range(4)]
        try:
            time.sleep(0.3)
            response = httpx.get(f"{served.url}/healthz", timeout=5)
        finally:
            for sock in idle:
                sock.close()
        assert response.status_code == 503
