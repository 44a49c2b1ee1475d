"""Reading and clicking the planning view's slice panels (frontend/js/slices.js) in a test.

Each panel's canvas carries its plane's geometry (``data-geometry``: origin, in-plane axes and
pixel size in mm) and a draw counter (``data-seq``), so a test maps image-frame points to screen
pixels with the page's own numbers and waits for a redraw without sleeping.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np


def geometry(page: Any, kind: str) -> dict[str, Any]:
    """The plane geometry the panel ``kind`` (axial, coronal, ...) was drawn with."""
    return json.loads(page.get_attribute(f"#slice-{kind}", "data-geometry"))


def wait_drawn(page: Any, kind: str, after: int = 0) -> None:
    """Wait until the panel has been drawn more than ``after`` times."""
    page.wait_for_function(
        f"Number(document.getElementById('slice-{kind}')?.dataset.seq || 0) > {after}"
    )


def pixel_of(page: Any, kind: str, p_mm: Any) -> tuple[float, float]:
    """(column, row) of the image-frame point in the panel's slice image (float pixels)."""
    g = geometry(page, kind)
    d = np.asarray(p_mm) - np.asarray(g["origin_mm"])
    s2 = g["pixel_mm"] ** 2
    return float(d @ np.asarray(g["u_mm"]) / s2), float(d @ np.asarray(g["v_mm"]) / s2)


def screen_xy(page: Any, kind: str, p_mm: Any) -> tuple[float, float]:
    """Where on the screen the image-frame point lies in the panel's slice (float pixels)."""
    col, row = pixel_of(page, kind, p_mm)
    g = geometry(page, kind)
    canvas = page.locator(f"#slice-{kind}")
    canvas.scroll_into_view_if_needed()
    box = canvas.bounding_box()
    return (
        box["x"] + (col + 0.5) * box["width"] / g["width_px"],
        box["y"] + (row + 0.5) * box["height"] / g["height_px"],
    )
