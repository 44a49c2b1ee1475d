"""Browser libraries served from installed Python packages (nothing big is committed)."""

from __future__ import annotations

import importlib.util
from functools import cache
from pathlib import Path

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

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
