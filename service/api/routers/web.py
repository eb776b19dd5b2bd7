"""The web page at ``/`` and Swagger UI at ``/docs``, both from files shipped in the package.

Everything the browser loads (the page, three.js, swagger-ui) is under ``service/api/web`` and
served at ``/web``: no CDN at run time, so an air-gapped deployment shows the same page.
URLs are built relative to the ASGI ``root_path`` so the page also works behind a path prefix.
"""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
"""The page (index.html, app.js, style.css) and the vendored libraries (vendor/…)."""

STATIC_PATH = "/web"
"""Where WEB_DIR is served."""

SWAGGER_UI_PATH = f"{STATIC_PATH}/vendor/swagger-ui"

router = APIRouter(include_in_schema=False)


@router.get("/", response_class=FileResponse)
async def index() -> FileResponse:
    """The page: drop a cloud, see its mesh, slide the resolution."""
    return FileResponse(WEB_DIR / "index.html", media_type="text/html")


@router.get("/docs", response_class=HTMLResponse)
async def swagger_ui(request: Request) -> HTMLResponse:
    """FastAPI's Swagger UI page, pointed at the packaged swagger-ui-dist instead of a CDN."""
    root = request.scope.get("root_path", "").rstrip("/")
    return get_swagger_ui_html(
        openapi_url=root + request.app.openapi_url,
        title=f"{request.app.title} - Swagger UI",
        swagger_js_url=f"{root}{SWAGGER_UI_PATH}/swagger-ui-bundle.js",
        swagger_css_url=f"{root}{SWAGGER_UI_PATH}/swagger-ui.css",
        swagger_favicon_url=f"{root}{SWAGGER_UI_PATH}/favicon-32x32.png",
        # The default validator badge is an image from validator.swagger.io.
        swagger_ui_parameters={"validatorUrl": None},
    )


def install(app: FastAPI) -> None:
    """Serve the page, the static files and /docs on ``app`` (created with ``docs_url=None``)."""
    app.include_router(router)
    app.mount(STATIC_PATH, StaticFiles(directory=WEB_DIR), name="web")
