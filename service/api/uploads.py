"""Request bodies: received within the limits, the file taken out of a multipart form, parsed
off the event loop.

Bodies are read here rather than by FastAPI so that every limit holds however the client sends
them (Content-Length or chunked, fast or slow), and so that a raw body with any Content-Type
(curl's ``--data-binary`` says form-urlencoded) is taken as the file it is. While a body arrives:
its bytes count against SURFR_MAX_UPLOAD_BYTES and against the process-wide
:class:`BodyBudget`; the whole body must arrive within SURFR_BODY_TIMEOUT_S; and as soon as a PLY
or NPY header is in, a cloud declaring more than the point limit is refused (413) without
reading the rest. Parsing (numpy, chunked) and hashing run in a worker thread.
"""
from __future__ import annotations

import asyncio
import hashlib
from pathlib import Path
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Annotated

import numpy as np
from fastapi import Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from surfr.api.errors import (BodyTimeout, ClientClosedRequest, MalformedFile,
                                PayloadTooLarge, Saturated, UnsupportedFormat)
from surfr.api.multipart import form_file
from surfr.api.settings import Settings
from surfr.api.spool import Spool
from surfr.prepare.checks import check_points
from surfr.errors import InputError
from surfr.io.cloud import Cloud
from surfr.io.formats import (MAX_HEADER_BYTES, READ_FORMATS, SURVEY_FORMATS, TooManyPoints,
                             declared_point_count, format_from_name, read_cloud,
                             read_cloud_with_colours)
from surfr.io.json_points import MalformedJson, TooManyRows, read_points_json

UPLOAD_FIELD = "file"
"""Name of the multipart field that carries the cloud."""

CloudFormat = Annotated[str | None, Query(
    description=f"Format of the cloud: {', '.join(READ_FORMATS)} (415 for any other); needed "
                "for a raw body, optional for a multipart upload whose file name says it.",
    json_schema_extra={"enum": list(READ_FORMATS)})]

NPY_MEDIA_TYPES = ("application/octet-stream", "application/x-npy")

MULTIPART_HEADROOM = 4096
"""Bytes of multipart boundary and part headers allowed before the file's own header."""


class BodyBudget:
    """Bytes of request bodies this process holds at once, being received or parsed
    (SURFR_MAX_BODY_BYTES_IN_FLIGHT). Used from the event loop only, so it needs no lock."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self.held = 0

    def take(self, size: int) -> bool:
        """Count ``size`` more bytes, or False (nothing counted) when that would pass the cap."""
        if self.held + size > self.max_bytes:
            return False
        self.held += size
        return True

    def give_back(self, size: int) -> None:
        self.held -= size


def _is_multipart(request: Request) -> bool:
    return request.headers.get("content-type", "").startswith("multipart/form-data")


def _refuse_declared_excess(prefix: bytearray, multipart: bool, limit: int, setting: str
                            ) -> None:
    """PayloadTooLarge when the PLY/NPY header at the start of the file (after the multipart
    part headers, for a form) declares more than ``limit`` points."""
    start = 0
    if multipart:
        field = prefix.find(f'name="{UPLOAD_FIELD}"'.encode())
        start = prefix.find(b"\r\n\r\n", field) + 4 if field >= 0 else -1
        if start < 4:
            return
    declared = declared_point_count(bytes(prefix[start:start + MAX_HEADER_BYTES]))
    if declared is not None and declared > limit:
        raise PayloadTooLarge(f"the file declares {declared} points; the limit is {limit} "
                              f"({setting}); the rest of the body was not read")


@asynccontextmanager
async def received_body(request: Request, settings: Settings, budget: BodyBudget, limit: int,
                        setting: str, max_bytes: int | None = None,
                        bytes_setting: str = "SURFR_MAX_UPLOAD_BYTES"
                        ) -> AsyncIterator[bytearray]:
    """The whole body while the ``with`` block runs (its bytes stay counted in ``budget`` until
    the block ends). 413 over ``max_bytes`` (SURFR_MAX_UPLOAD_BYTES unless given;
    ``bytes_setting`` names it) or when the file's header declares more than ``limit`` points
    (``setting`` names the limit), 408 when it takes longer than SURFR_BODY_TIMEOUT_S, 503 when
    the budget is full, 499 when the client goes away."""
    max_bytes = settings.max_upload_bytes if max_bytes is None else max_bytes
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > max_bytes:
        raise PayloadTooLarge(f"the body is {int(declared)} bytes; the limit is {max_bytes} "
                              f"({bytes_setting})")
    multipart = _is_multipart(request)
    prefix_bytes = MAX_HEADER_BYTES + MULTIPART_HEADROOM
    body, held, header_checked = bytearray(), 0, False
    try:
        try:
            async with asyncio.timeout(settings.body_timeout_s):
                async for chunk in request.stream():
                    if len(body) + len(chunk) > max_bytes:
                        raise PayloadTooLarge(f"the body exceeds the limit of {max_bytes} bytes "
                                              f"({bytes_setting})")
                    if not budget.take(len(chunk)):
                        raise Saturated(settings.retry_after_s,
                                        "too many request bodies are being received at once")
                    held += len(chunk)
                    body += chunk
                    if not header_checked:
                        _refuse_declared_excess(body, multipart, limit, setting)
                        header_checked = len(body) >= prefix_bytes
        except TimeoutError:
            raise BodyTimeout(f"the body did not arrive within {settings.body_timeout_s:g} s "
                              "(SURFR_BODY_TIMEOUT_S): send it faster, or send a smaller "
                              "cloud") from None
        except ClientDisconnect:
            raise ClientClosedRequest("the client disconnected while sending its body") from None
        yield body
    finally:
        budget.give_back(held)


def _cloud_format(stated: str | None, filename: str) -> str:
    if stated:
        fmt = stated.lower().lstrip(".")
        if fmt not in READ_FORMATS:
            raise UnsupportedFormat(f"unknown cloud format {stated!r}; use one of "
                                    f"{', '.join(READ_FORMATS)}")
        return fmt
    if filename:
        try:
            fmt = format_from_name(filename)
        except InputError as error:
            raise UnsupportedFormat(str(error)) from None
        if fmt not in READ_FORMATS:
            raise UnsupportedFormat(f"{filename!r} is a mesh file; upload a point cloud: "
                                    f"{', '.join(READ_FORMATS)}")
        return fmt
    raise UnsupportedFormat("say which format the body is in: ?format= one of "
                            f"{', '.join(READ_FORMATS)}, or upload a multipart form whose "
                            f"{UPLOAD_FIELD!r} field has a file name with that extension")


def parse_cloud(body: bytearray, content_type: str, stated_format: str | None,
                max_points: int, points_setting: str = "SURFR_MAX_POINTS",
                colours: bool = True) -> tuple[Cloud, str]:
    """The cloud of an upload's body (the file itself, or a multipart form carrying it): its
    points [P, 3] and, when the file has them and ``colours``, colours; runs in a worker thread.

    400 when it cannot be parsed, 413 over the point limit, 415 for an unknown format, 422 (the
    engine's check, made here before any job slot is taken) when the model cannot use it:
    NaN/inf, fewer than 16 points, all points equal, collinear.
    """
    data, filename = body, ""
    if content_type.startswith("multipart/form-data"):
        data, filename = form_file(body, content_type, UPLOAD_FIELD)
    fmt = _cloud_format(stated_format, filename)
    if not data:
        raise MalformedFile("the upload is empty")
    def read() -> Cloud:
        if colours:
            return read_cloud_with_colours(data, fmt, max_points)
        return Cloud(read_cloud(data, fmt, max_points))
    return checked_cloud(read, fmt, points_setting)


def checked_cloud(read, fmt: str, points_setting: str) -> tuple[Cloud, str]:
    """``read()``'s cloud, its errors as the API's (400, 413), checked for the model (422)."""
    try:
        cloud = read()
    except TooManyPoints as error:
        raise PayloadTooLarge(f"{error} ({points_setting})") from None
    except InputError as error:
        raise MalformedFile(f"could not read the {fmt} file: {error}") from None
    check_points(cloud.points)
    return cloud, content_id(cloud.points, cloud.colors)


def upload_limits(settings: Settings, for_job: bool) -> tuple[int, str, int, str]:
    """The point limit, its setting, the byte limit and its setting of an upload or a job."""
    if for_job:
        return (settings.max_job_points, "SURFR_MAX_JOB_POINTS", settings.max_job_bytes,
                "SURFR_MAX_JOB_BYTES")
    return (settings.max_points, "SURFR_MAX_POINTS", settings.max_upload_bytes,
            "SURFR_MAX_UPLOAD_BYTES")


async def read_cloud_upload(request: Request, settings: Settings, budget: BodyBudget,
                            stated_format: str | None, for_job: bool = False,
                            colours: bool = True) -> tuple[Cloud, str]:
    """The uploaded cloud (points [P, 3] in its own coordinates, colours when it has them and
    ``colours``) and its id (see :func:`parse_cloud` for the errors; 415 for an unknown format).
    ``for_job``: the limits of POST /v1/jobs (SURFR_MAX_JOB_POINTS, SURFR_MAX_JOB_BYTES)
    instead of an upload's."""
    points, setting, max_bytes, bytes_setting = upload_limits(settings, for_job)
    async with received_body(request, settings, budget, points, setting, max_bytes,
                             bytes_setting) as body:
        return await run_in_threadpool(parse_cloud, body, request.headers.get("content-type", ""),
                                       stated_format, points, setting, colours)


async def spool_cloud_upload(request: Request, settings: Settings, spool: Spool, job_id: str,
                             stated_format: str | None) -> tuple[Cloud, str]:
    """A job's raw body streamed into its spool entry (SURFR_MAX_JOB_BYTES, the spool's quota,
    SURFR_JOB_BODY_TIMEOUT_S), then read from there: LAS and LAZ in chunks, never whole in
    memory. The cloud and its id; on any error the entry is removed (the errors of
    :func:`parse_cloud`, 408 past the deadline, 503 when the spool has no room now)."""
    fmt = _cloud_format(stated_format, "")
    _, points_setting, max_bytes, bytes_setting = upload_limits(settings, for_job=True)
    declared = request.headers.get("content-length", "")
    try:
        async with asyncio.timeout(settings.job_body_timeout_s):
            path = await spool.receive(job_id, fmt, _header_checked(request.stream(),
                                                                     settings.max_job_points,
                                                                     points_setting),
                                       int(declared) if declared.isdigit() else None,
                                       max_bytes, bytes_setting)
    except TimeoutError:
        spool.remove(job_id)
        raise BodyTimeout(f"the body did not arrive within {settings.job_body_timeout_s:g} s "
                          "(SURFR_JOB_BODY_TIMEOUT_S)") from None
    except ClientDisconnect:
        spool.remove(job_id)
        raise ClientClosedRequest("the client disconnected while sending its body") from None

    def read() -> tuple[Cloud, str]:
        if path.stat().st_size == 0:
            raise MalformedFile("the upload is empty")
        return checked_cloud(lambda: read_cloud_path(path, fmt, settings.max_job_points), fmt,
                             points_setting)
    try:
        return await run_in_threadpool(read)
    except BaseException:
        spool.remove(job_id)
        raise


async def _header_checked(chunks: AsyncIterator[bytes], limit: int, setting: str
                          ) -> AsyncIterator[bytes]:
    """The chunks, refused (413) as soon as the file's header declares more than ``limit``
    points (PLY, NPY, LAS/LAZ)."""
    prefix, checked = bytearray(), False
    async for chunk in chunks:
        if not checked:
            prefix += chunk[:MAX_HEADER_BYTES]
            _refuse_declared_excess(prefix, False, limit, setting)
            checked = len(prefix) >= MAX_HEADER_BYTES
        yield chunk


def read_cloud_path(path: Path, fmt: str, max_points: int) -> Cloud:
    """The cloud in the file at ``path`` in format ``fmt`` (whatever its name)."""
    if fmt in SURVEY_FORMATS:
        from surfr.io.las import read_las

        return read_las(path, max_points, colours=True)
    return read_cloud_with_colours(path.read_bytes(), fmt, max_points)


def content_id(points: np.ndarray, colors: np.ndarray | None = None) -> str:
    """The cloud's id: sha256 of its parsed coordinates (float64, little-endian, row-major)
    and, when it has them, of its colours as 16-bit values, so the same cloud gets the same id
    whatever file it came in and however often it comes (a coloured cloud's mesh differs from
    the same points' without colours, so it has another id)."""
    digest = hashlib.sha256(memoryview(np.ascontiguousarray(points, dtype="<f8")).cast("B"))
    if colors is not None:
        stored = np.round(np.clip(colors, 0.0, 1.0) * 65535).astype("<u2")
        digest.update(b"colours")
        digest.update(memoryview(np.ascontiguousarray(stored)).cast("B"))
    return digest.hexdigest()


def _parse_queries(body: bytearray, content_type: str, max_queries: int) -> np.ndarray:
    """Query points [Q, 3] of a JSON or NPY body (runs in a worker thread)."""
    if content_type in NPY_MEDIA_TYPES:
        try:
            queries = read_cloud(body, "npy", max_queries)
        except TooManyPoints as error:
            raise PayloadTooLarge(f"{error} (SURFR_MAX_QUERIES)") from None
        except InputError as error:
            raise MalformedFile(f"not a readable NPY array of query points: {error}") from None
    else:
        try:
            queries = read_points_json(body, max_queries)
        except TooManyRows:
            raise PayloadTooLarge(f"the body holds more than {max_queries} query points; the "
                                  f"limit is {max_queries} (SURFR_MAX_QUERIES); the rest was "
                                  "not read") from None
        except MalformedJson as error:
            raise MalformedFile(str(error)) from None
    if len(queries) == 0:
        raise InputError("no query points")
    if not np.isfinite(queries).all():
        raise InputError("the queries contain NaN or infinite coordinates: remove them")
    if len(queries) > max_queries:
        raise PayloadTooLarge(f"{len(queries)} query points; the limit is {max_queries} "
                              "(SURFR_MAX_QUERIES)")
    return queries


async def read_sdf_queries(request: Request, settings: Settings, budget: BodyBudget
                           ) -> np.ndarray:
    """Query points [Q, 3] from a JSON body ``{"points": [[x, y, z], ...]}`` or an NPY array."""
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type not in NPY_MEDIA_TYPES + ("application/json", ""):
        raise UnsupportedFormat(f"send the queries as application/json or as NPY "
                                f"(application/octet-stream), not {content_type!r}")
    async with received_body(request, settings, budget, settings.max_queries,
                             "SURFR_MAX_QUERIES") as body:
        return await run_in_threadpool(_parse_queries, body, content_type, settings.max_queries)
