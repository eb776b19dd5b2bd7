"""Request bodies: read within the byte limit, take the file out of a multipart form, parse it.

Bodies are read here rather than by FastAPI so that the byte limit holds however the client
sends them (Content-Length or chunked), and so that a raw body with any Content-Type (curl's
``--data-binary`` says form-urlencoded) is taken as the file it is.
"""
from __future__ import annotations

import hashlib
from typing import Annotated

import numpy as np
from fastapi import Query, Request
from pydantic import TypeAdapter, ValidationError
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.formparsers import MultiPartException

from service.api.errors import MalformedFile, PayloadTooLarge, UnsupportedFormat
from service.api.schemas import SdfRequest
from service.api.settings import Settings
from service.engine import check_points
from service.errors import InputError
from service.formats import CLOUD_FORMATS, format_from_name, read_cloud

UPLOAD_FIELD = "file"
"""Name of the multipart field that carries the cloud."""

CloudFormat = Annotated[str | None, Query(
    description=f"Format of the cloud: {', '.join(CLOUD_FORMATS)} (415 for any other); needed "
                "for a raw body, optional for a multipart upload whose file name says it.",
    json_schema_extra={"enum": list(CLOUD_FORMATS)})]

NPY_MEDIA_TYPES = ("application/octet-stream", "application/x-npy")

_SDF_REQUEST = TypeAdapter(SdfRequest)


async def read_body(request: Request, max_bytes: int) -> bytes:
    """The whole body, or PayloadTooLarge as soon as it exceeds ``max_bytes``."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > max_bytes:
        raise PayloadTooLarge(f"the body is {int(declared)} bytes; the limit is {max_bytes} "
                              "(SURFR_MAX_UPLOAD_BYTES)")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:
            raise PayloadTooLarge(f"the body exceeds the limit of {max_bytes} bytes "
                                  "(SURFR_MAX_UPLOAD_BYTES)")
        chunks.append(chunk)
    return b"".join(chunks)


async def _multipart_file(request: Request, body: bytes) -> tuple[bytes, str]:
    """The bytes and file name of the form's ``file`` field."""

    async def replay() -> dict:
        return {"type": "http.request", "body": body, "more_body": False}

    form_request = Request(request.scope, replay)
    try:
        form = await form_request.form(max_files=1, max_fields=16)
    except (MultiPartException, StarletteHTTPException) as error:
        raise MalformedFile(f"malformed multipart form: {getattr(error, 'detail', error)}")
    try:
        upload = form.get(UPLOAD_FIELD)
        if not isinstance(upload, UploadFile):
            raise MalformedFile(f"the multipart form has no file field named {UPLOAD_FIELD!r}")
        return await upload.read(), upload.filename or ""
    finally:
        await form.close()


def _cloud_format(stated: str | None, filename: str) -> str:
    if stated:
        fmt = stated.lower().lstrip(".")
        if fmt not in CLOUD_FORMATS:
            raise UnsupportedFormat(f"unknown cloud format {stated!r}; use one of "
                                    f"{', '.join(CLOUD_FORMATS)}")
        return fmt
    if filename:
        try:
            fmt = format_from_name(filename)
        except InputError as error:
            raise UnsupportedFormat(str(error)) from None
        if fmt not in CLOUD_FORMATS:
            raise UnsupportedFormat(f"{filename!r} is a mesh file; upload a point cloud: "
                                    f"{', '.join(CLOUD_FORMATS)}")
        return fmt
    raise UnsupportedFormat("say which format the body is in: ?format= one of "
                            f"{', '.join(CLOUD_FORMATS)}, or upload a multipart form whose "
                            f"{UPLOAD_FIELD!r} field has a file name with that extension")


async def read_cloud_upload(request: Request, settings: Settings, stated_format: str | None
                            ) -> np.ndarray:
    """The uploaded cloud [P, 3] in its own coordinates.

    400 when it cannot be parsed, 413 over the byte or point limit, 415 for an unknown format.
    422 (the engine's check, made here before any job slot is taken) when the model cannot use
    it: NaN/inf, fewer than 16 points, all points equal, collinear.
    """
    body = await read_body(request, settings.max_upload_bytes)
    if request.headers.get("content-type", "").startswith("multipart/form-data"):
        data, filename = await _multipart_file(request, body)
    else:
        data, filename = body, ""
    fmt = _cloud_format(stated_format, filename)
    if not data:
        raise MalformedFile("the upload is empty")
    try:
        points = read_cloud(data, fmt)
    except InputError as error:
        raise MalformedFile(f"could not read the {fmt} file: {error}") from None
    if len(points) > settings.max_points:
        raise PayloadTooLarge(f"the cloud has {len(points)} points; the limit is "
                              f"{settings.max_points} (SURFR_MAX_POINTS)")
    check_points(points)
    return points


def content_id(points: np.ndarray) -> str:
    """The cloud's id: sha256 of its parsed coordinates (float64, little-endian, row-major),
    so the same cloud gets the same id whatever file it came in and however often it comes."""
    canonical = np.ascontiguousarray(points, dtype="<f8")
    return hashlib.sha256(canonical.tobytes()).hexdigest()


async def read_sdf_queries(request: Request, settings: Settings) -> np.ndarray:
    """Query points [Q, 3] from a JSON body ``{"points": [[x, y, z], ...]}`` or an NPY array."""
    body = await read_body(request, settings.max_upload_bytes)
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type in NPY_MEDIA_TYPES:
        try:
            queries = read_cloud(body, "npy")
        except InputError as error:
            raise MalformedFile(f"not a readable NPY array of query points: {error}") from None
    elif content_type in ("application/json", ""):
        try:
            queries = np.asarray(_SDF_REQUEST.validate_json(body).points, dtype=np.float64)
        except ValidationError as error:
            problems = error.errors(include_input=False)
            if any(problem["type"] == "json_invalid" for problem in problems):
                raise MalformedFile(f"the body is not valid JSON: {problems[0]['msg']}") from None
            raise InputError("; ".join(f"{'.'.join(str(p) for p in problem['loc'])}: "
                                       f"{problem['msg']}" for problem in problems[:5])) from None
    else:
        raise UnsupportedFormat(f"send the queries as application/json or as NPY "
                                f"(application/octet-stream), not {content_type!r}")
    if len(queries) == 0:
        raise InputError("no query points")
    if len(queries) > settings.max_queries:
        raise PayloadTooLarge(f"{len(queries)} query points; the limit is {settings.max_queries} "
                              "(SURFR_MAX_QUERIES)")
    return queries
