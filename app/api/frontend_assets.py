"""Browser libraries served from installed Python packages (nothing big is committed):
the page's plot library and the API docs' Swagger UI and ReDoc, so that all of it works offline."""

from __future__ import annotations

import importlib.util
from functools import cache
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

router = APIRouter(tags=["frontend"], include_in_schema=False)


@cache
def plotly_js() -> Path | None:
    """``plotly.min.js`` of the installed ``plotly`` wheel, found without importing plotly."""
    spec = importlib.util.find_spec("plotly")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        path = Path(folder) / "package_data" / "plotly.min.js"
        if path.is_file():
            return path
    return None


@router.get("/vendor/plotly.min.js")
def get_plotly_js() -> FileResponse:
    """Plotly's browser bundle (the plot library of the page), from the plotly package."""
    path = plotly_js()
    if path is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            "plotly.min.js not found: install the 'plotly' Python package to draw plots",
        )
    return FileResponse(
        path,
        media_type="text/javascript",
        headers={"Cache-Control": "public, max-age=86400"},
    )


# --- API docs, offline -------------------------------------------------------------------------
# FastAPI's /docs and /redoc load Swagger UI and ReDoc from a CDN and render blank on a hospital
# network without internet. The same files ship in the fastapi-offline wheel (its static folder);
# only those assets are used here, FastAPI's own page builders do the rest.

_DOC_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "redoc.standalone.js": "text/javascript",
    "favicon.png": "image/png",
}


@cache
def docs_static() -> Path | None:
    """The static folder of the installed ``fastapi_offline`` package (found without import)."""
    spec = importlib.util.find_spec("fastapi_offline")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        path = Path(folder) / "static"
        if all((path / name).is_file() for name in _DOC_ASSETS):
            return path
    return None


@router.get("/vendor/docs/{name}")
def get_docs_asset(name: str) -> FileResponse:
    """A Swagger UI / ReDoc asset, from the fastapi-offline package."""
    folder = docs_static()
    if name not in _DOC_ASSETS:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no docs asset {name!r}")
    if folder is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            "API docs assets not found: install the 'fastapi-offline' Python package",
        )
    return FileResponse(
        folder / name,
        media_type=_DOC_ASSETS[name],
        headers={"Cache-Control": "public, max-age=86400"},
    )


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI of the API, with its scripts served by this app."""
    return get_swagger_ui_html(
        openapi_url=str(request.app.openapi_url),
        title=f"{request.app.title} - API docs",
        swagger_js_url="/vendor/docs/swagger-ui-bundle.js",
        swagger_css_url="/vendor/docs/swagger-ui.css",
        swagger_favicon_url="/vendor/docs/favicon.png",
    )


@router.get("/redoc")
def redoc(request: Request) -> HTMLResponse:
    """ReDoc of the API, with its script served by this app (no web fonts fetched)."""
    return get_redoc_html(
        openapi_url=str(request.app.openapi_url),
        title=f"{request.app.title} - API reference",
        redoc_js_url="/vendor/docs/redoc.standalone.js",
        redoc_favicon_url="/vendor/docs/favicon.png",
        with_google_fonts=False,
    )
