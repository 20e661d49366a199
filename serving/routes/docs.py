"""``/docs`` and ``/redoc`` without a CDN: Swagger UI and ReDoc from the fastapi-offline
package's own copies, served at ``/static/docs/``. FastAPI's built-in pages load both from a
CDN and stay blank on a closed network; without fastapi-offline installed, these pages are
FastAPI's (a warning says so)."""

from __future__ import annotations

import logging
from functools import cache
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse

router = APIRouter(include_in_schema=False)
log = logging.getLogger("drivecast.serve")
STATIC_URL = "/static/docs"
OAUTH2_REDIRECT = "/docs/oauth2-redirect"


@cache
def assets() -> Path | None:
    """The folder of the Swagger UI and ReDoc bundles (fastapi-offline's ``static/``), or None
    without that package."""
    try:
        import fastapi_offline
    except ImportError:
        log.warning("fastapi-offline is not installed: /docs and /redoc load from a CDN")
        return None
    return Path(fastapi_offline.__file__).parent / "static"


def _urls(**names: str) -> dict[str, str]:
    """The asset URLs of ``names`` (argument -> file), or none (FastAPI's CDN defaults)."""
    return {k: f"{STATIC_URL}/{v}" for k, v in names.items()} if assets() else {}


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    app = request.app
    return get_swagger_ui_html(
        openapi_url=app.openapi_url,
        title=f"{app.title} - Swagger UI",
        **_urls(
            swagger_js_url="swagger-ui-bundle.js",
            swagger_css_url="swagger-ui.css",
            swagger_favicon_url="favicon.png",
        ),
        oauth2_redirect_url=OAUTH2_REDIRECT,
        swagger_ui_parameters=app.swagger_ui_parameters,
    )


@router.get(OAUTH2_REDIRECT)
async def swagger_ui_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


@router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    app = request.app
    return get_redoc_html(
        openapi_url=app.openapi_url,
        title=f"{app.title} - ReDoc",
        **_urls(redoc_js_url="redoc.standalone.js", redoc_favicon_url="favicon.png"),
        with_google_fonts=assets() is None,
    )
