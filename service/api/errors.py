"""API errors and the handlers that turn every failure into a JSON :class:`ErrorBody`.

No traceback reaches a client: user-fixable problems get 400/401/404/408/413/415/422/429 with a
message that says what to change, saturation gets 503 with Retry-After, a client that went away
mid-request is logged in one line and counted as 499, and anything unexpected is logged here and
answered with a generic 500 body.
"""
from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from surfr.api.schemas import ErrorBody, FieldError
from surfr.cache import CacheUnavailable
from surfr.errors import InputError, NoSurfaceError

log = logging.getLogger("surfr.api")


class ApiError(Exception):
    """An error with its HTTP status; subclasses fix the status and the code."""

    status = 400
    code = "bad_request"

    def __init__(self, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.message = message
        self.headers = headers


class MalformedFile(ApiError):
    """The body could not be parsed as the stated format (truncated, not a cloud, bad form)."""

    status, code = 400, "malformed_file"


class UnknownCloud(ApiError):
    """No encoding under this id: never uploaded, evicted, expired or deleted."""

    status, code = 404, "unknown_cloud"

    def __init__(self, cloud_id: str):
        super().__init__(f"no cloud with id {cloud_id!r}: it was never uploaded, or it has been "
                         "deleted, evicted or has expired; upload the cloud again "
                         "(POST /v1/clouds) to get an id")


class PayloadTooLarge(ApiError):
    status, code = 413, "too_large"


class UnsupportedFormat(ApiError):
    status, code = 415, "unsupported_format"


class Saturated(ApiError):
    """Every engine slot is busy and the wait for one timed out, or the bytes of request bodies
    in flight are at their cap."""

    status, code = 503, "saturated"

    def __init__(self, retry_after_s: int, reason: str = "the service is busy"):
        super().__init__(f"{reason}; retry in {retry_after_s} s",
                         headers={"Retry-After": str(retry_after_s)})


class Unauthorized(ApiError):
    """API keys are on and the request carries none, or an unknown one."""

    status, code = 401, "unauthorized"

    def __init__(self, message: str):
        super().__init__(message, headers={"WWW-Authenticate": "Bearer"})


class BodyTimeout(ApiError):
    """The client did not send its whole body within SURFR_BODY_TIMEOUT_S."""

    status, code = 408, "body_timeout"


class RateLimited(ApiError):
    """This key (or client address) sent more requests than SURFR_RATE_LIMIT_PER_MINUTE, or
    this address more requests with unknown keys than SURFR_AUTH_FAILURES_PER_MINUTE."""

    status, code = 429, "rate_limited"

    def __init__(self, limit_per_minute: int, retry_after_s: int, what: str = "requests"):
        super().__init__(f"more than {limit_per_minute} {what} a minute; retry in "
                         f"{retry_after_s} s", headers={"Retry-After": str(retry_after_s)})


class UnknownJob(ApiError):
    """No job under this id: never submitted, or its result has expired."""

    status, code = 404, "unknown_job"

    def __init__(self, job_id: str):
        super().__init__(f"no job with id {job_id!r}: it was never submitted, or it ended more "
                         "than SURFR_JOB_RESULT_TTL_S ago and has expired; submit it again "
                         "(POST /v1/jobs)")


class JobNotFinished(ApiError):
    """The job's mesh was asked for before the job finished."""

    status, code = 409, "job_not_finished"


class QueueUnavailable(ApiError):
    """The job queue (Redis) cannot be reached."""

    status, code = 503, "queue_unavailable"

    def __init__(self, retry_after_s: int):
        super().__init__(f"the job queue (Redis, SURFR_REDIS_URL) cannot be reached; retry in "
                         f"{retry_after_s} s", headers={"Retry-After": str(retry_after_s)})


class ClientClosedRequest(ApiError):
    """The client went away before its answer (nginx's 499): nobody reads the body."""

    status, code = 499, "client_closed_request"


def error_response(status: int, code: str, message: str, detail: list[FieldError] | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    body = ErrorBody(status=status, error=code, message=message, detail=detail)
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status, headers=headers)


def api_error_response(error: ApiError) -> JSONResponse:
    """The JSON answer to an ApiError (also sent by the middlewares, outside the routes)."""
    return error_response(error.status, error.code, error.message, headers=error.headers)


async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
    if isinstance(exc, ClientClosedRequest):
        log.info("client went away during %s %s: %s", request.method, request.url.path,
                 exc.message)
    return api_error_response(exc)


def engine_error_body(error: InputError | NoSurfaceError | ApiError) -> ErrorBody:
    """The error body of a failure the user can fix (also what a failed job reports)."""
    if isinstance(error, ApiError):
        return ErrorBody(status=error.status, error=error.code, message=error.message)
    code = "no_surface" if isinstance(error, NoSurfaceError) else "invalid_input"
    return ErrorBody(status=422, error=code, message=str(error))


async def _input_error(request: Request, exc: InputError) -> JSONResponse:
    body = engine_error_body(exc)
    return error_response(body.status, body.error, body.message)


async def _no_surface(request: Request, exc: NoSurfaceError) -> JSONResponse:
    body = engine_error_body(exc)
    return error_response(body.status, body.error, body.message)


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    detail = [FieldError(loc=list(e.get("loc", ())), msg=e.get("msg", ""), type=e.get("type", ""))
              for e in exc.errors()]
    message = "; ".join(f"{'.'.join(str(p) for p in d.loc)}: {d.msg}" for d in detail)
    return error_response(422, "invalid_parameters", message or "invalid request", detail)


_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 404: "not_found",
               405: "method_not_allowed", 413: "too_large", 415: "unsupported_format",
               429: "rate_limited"}


async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    return error_response(exc.status_code, _HTTP_CODES.get(exc.status_code, "http_error"),
                          str(exc.detail), headers=getattr(exc, "headers", None))


async def _cache_unavailable(request: Request, exc: CacheUnavailable) -> JSONResponse:
    retry_after_s = request.app.state.settings.retry_after_s
    return error_response(503, "cache_unavailable", f"{exc}; retry in {retry_after_s} s",
                          headers={"Retry-After": str(retry_after_s)})


async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return error_response(500, "internal", "internal error; it has been logged")


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(InputError, _input_error)
    app.add_exception_handler(NoSurfaceError, _no_surface)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(CacheUnavailable, _cache_unavailable)
    app.add_exception_handler(Exception, _unexpected)
