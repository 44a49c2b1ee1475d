"""Slices of a scan's image: orthogonal planes and trajectory reslices as PNG/WebP (issue 16).

``GET /api/scans/{id}/slice`` answers the picture, with the plane's geometry (JSON) in the
``X-Slice-Geometry`` header; ``GET /api/scans/{id}/slice/geometry`` answers the same
geometry as a JSON body without drawing, and ``GET /api/scans/{id}/image`` describes the
stored image (grid, units, patient frame, window presets).
"""

from __future__ import annotations

import io
import json
import math
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response, status
from PIL import Image
from pydantic import BaseModel, Field

from app import schemas
from app.deps import StoreDep
from services import slices
from services.slices import PlaneGeometry, StoredImage, Window

router = APIRouter(prefix="/api/scans", tags=["slices"], responses=schemas.ERROR_RESPONSES)

Vec3 = tuple[float, float, float]


class WindowOut(BaseModel):
    level: float
    width: float


class ImageOut(BaseModel):
    """A scan's stored image: what the slice routes can draw."""

    scan_id: str
    shape: tuple[int, int, int]
    spacing_mm: Vec3
    origin_mm: Vec3
    bounds_mm: tuple[Vec3, Vec3]
    units: str
    frame_source: str
    patient_T_image: list[list[float]] | None
    presets: dict[str, WindowOut]
    n_levels: int


class GeometryOut(BaseModel):
    """A slice's pixel grid: pixel (row, col) is at ``origin_mm + col * u_mm + row * v_mm``."""

    kind: str
    origin_mm: Vec3
    u_mm: Vec3
    v_mm: Vec3
    width_px: int
    height_px: int
    pixel_mm: float
    letters: dict[str, str]
    position_mm: float
    window: WindowOut
    level_used: int
    entry_mm: Vec3 | None = None
    target_mm: Vec3 | None = None


def _vec(text: str | None, name: str) -> np.ndarray | None:
    if text is None or not text.strip():
        return None
    try:
        values = [float(v) for v in text.replace(";", ",").split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"{name} must be 3 finite numbers 'x,y,z' in mm, got {text!r}",
        )
    return np.array(values)


def _presets(image: StoredImage) -> dict[str, WindowOut]:
    out = {}
    for name in slices.PRESETS:
        w = slices.window_preset(name, units=image.units, stats=image.stats)
        out[name] = WindowOut(level=w.level, width=w.width)
    return out


class SliceQuery(BaseModel):
    """Which slice to draw and how (query parameters of the slice routes)."""

    model_config = {"extra": "forbid"}

    plane: slices.PlaneKind = Field(
        "axial", description="axial | coronal | sagittal | inline | probe"
    )
    position_mm: float | None = Field(
        None,
        ge=-slices.MAX_COORD_MM,
        le=slices.MAX_COORD_MM,
        description="orthogonal planes: the image z / y / x in mm (default the centre)",
    )
    entry_mm: str | None = Field(None, description="inline/probe: 'x,y,z' in mm (image frame)")
    target_mm: str | None = Field(None, description="inline/probe: 'x,y,z' in mm (image frame)")
    plan_id: str | None = Field(None, description="inline/probe: entry and target of this plan")
    angle_deg: float = Field(
        0.0,
        ge=-slices.MAX_ANGLE_DEG,
        le=slices.MAX_ANGLE_DEG,
        description="inline/probe: rotation about the path, degrees",
    )
    depth_mm: float = Field(
        0.0,
        ge=-slices.MAX_COORD_MM,
        le=slices.MAX_COORD_MM,
        description="probe: depth past the entry along the path, mm",
    )
    width_px: int = Field(512, ge=8, le=slices.MAX_SIDE_PX)
    height_px: int | None = Field(None, ge=8, le=slices.MAX_SIDE_PX)
    pixel_mm: float | None = Field(
        None, gt=0, le=slices.MAX_PIXEL_MM, description="pixel size in mm (default: fit)"
    )
    centre_mm: str | None = Field(
        None, description="orthogonal planes: 'x,y,z' in mm drawn at the slice's centre"
    )
    preset: slices.PresetName = Field("bone", description="bone | soft_tissue | full")
    level: float | None = Field(
        None, ge=-1e9, le=1e9, description="custom window centre (with width)"
    )
    width: float | None = Field(None, gt=0, le=1e9, description="custom window width (with level)")
    format: Literal["png", "webp"] = Field("png", description="picture format (slice only)")


def _plane(
    store: Any, image: StoredImage, q: SliceQuery
) -> tuple[PlaneGeometry, np.ndarray | None, np.ndarray | None]:
    grid = image.grid
    if q.pixel_mm is not None and not (math.isfinite(q.pixel_mm) and q.pixel_mm > 0):
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "pixel_mm must be > 0")
    if q.plane in ("axial", "coronal", "sagittal"):
        plane = slices.orthogonal_plane(
            grid,
            q.plane,
            position_mm=q.position_mm,
            width_px=q.width_px,
            height_px=q.height_px or q.width_px,
            pixel_mm=q.pixel_mm,
            centre_mm=_vec(q.centre_mm, "centre_mm"),
        )
        return plane, None, None
    entry, target = _vec(q.entry_mm, "entry_mm"), _vec(q.target_mm, "target_mm")
    if q.plan_id is not None and (entry is None or target is None):
        row = store.plan(q.plan_id)
        entry = np.asarray(row.params["entry_mm"], float) if entry is None else entry
        target = np.asarray(row.params["target_mm"], float) if target is None else target
    if entry is None or target is None:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"the {q.plane} plane needs entry_mm and target_mm ('x,y,z' in mm) or a plan_id",
        )
    if q.plane == "inline":
        plane = slices.inline_plane(
            grid,
            entry,
            target,
            angle_deg=q.angle_deg,
            width_px=q.width_px,
            height_px=q.height_px or q.width_px // 2,
            pixel_mm=q.pixel_mm,
        )
    else:
        plane = slices.probe_plane(
            grid,
            entry,
            target,
            depth_mm=q.depth_mm,
            angle_deg=q.angle_deg,
            width_px=q.width_px,
            height_px=q.height_px or q.width_px,
            pixel_mm=q.pixel_mm,
        )
    return plane, entry, target


def _window(image: StoredImage, q: SliceQuery) -> Window:
    if (q.level is None) != (q.width is None):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            "give both level and width for a custom window, or neither (to use the preset)",
        )
    if q.level is not None and q.width is not None:
        if not (math.isfinite(q.level) and math.isfinite(q.width) and q.width > 0):
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT, "level must be finite and width > 0"
            )
        return Window(q.level, q.width)
    return slices.window_preset(q.preset, units=image.units, stats=image.stats)


def _vec3(p: np.ndarray | None) -> Vec3 | None:
    return None if p is None else (float(p[0]), float(p[1]), float(p[2]))


def _geometry_out(
    plane: PlaneGeometry, window: Window, level_used: int, entry: Any, target: Any
) -> GeometryOut:
    d = plane.as_dict()
    return GeometryOut(
        **d,  # type: ignore[arg-type]
        window=WindowOut(level=window.level, width=window.width),
        level_used=level_used,
        entry_mm=_vec3(entry),
        target_mm=_vec3(target),
    )


def _render(store: Any, scan_id: str, q: SliceQuery) -> tuple[np.ndarray, GeometryOut]:
    image = store.image(scan_id)
    plane, entry, target = _plane(store, image, q)
    window = _window(image, q)
    data, grid = image.level_for(plane.pixel_mm)
    level_used = next(n for n, (_, g) in enumerate(image.levels) if g is grid)
    gray = slices.apply_window(slices.sample_plane(data, grid, plane), window)
    return gray, _geometry_out(plane, window, level_used, entry, target)


SliceQ = Annotated[SliceQuery, Query()]


@router.get("/{scan_id}/image")
def get_image(scan_id: str, store: StoreDep) -> ImageOut:
    """Describe the scan's stored image: grid, units, patient frame and window presets."""
    image = store.image(scan_id)
    g = image.grid
    lo, hi = g.bounds_mm()
    return ImageOut(
        scan_id=scan_id,
        shape=g.shape,
        spacing_mm=g.spacing_mm,
        origin_mm=g.origin_mm,
        bounds_mm=(_vec3(lo), _vec3(hi)),  # type: ignore[arg-type]
        units=image.units,
        frame_source=image.frame_source,
        patient_T_image=None if g.patient_T_image is None else g.patient_T_image.tolist(),
        presets=_presets(image),
        n_levels=len(image.levels),
    )


@router.get(
    "/{scan_id}/slice",
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "image/webp": {}}}},
)
def get_slice(scan_id: str, store: StoreDep, q: SliceQ) -> Response:
    """Draw a slice of the scan's image (PNG or WebP; geometry in X-Slice-Geometry)."""
    gray, geometry = _render(store, scan_id, q)
    buf = io.BytesIO()
    if q.format == "webp":
        Image.fromarray(gray).save(buf, format="WEBP", lossless=True, method=0)
    else:
        Image.fromarray(gray).save(buf, format="PNG", compress_level=1)
    return Response(
        buf.getvalue(),
        media_type=f"image/{q.format}",
        headers={
            "X-Slice-Geometry": json.dumps(geometry.model_dump(mode="json")),
            "Cache-Control": "no-store",
        },
    )


@router.get("/{scan_id}/slice/geometry")
def get_slice_geometry(scan_id: str, store: StoreDep, q: SliceQ) -> GeometryOut:
    """The geometry of the slice the same query draws (no picture)."""
    image = store.image(scan_id)
    plane_geom, entry, target = _plane(store, image, q)
    window = _window(image, q)
    _, grid = image.level_for(plane_geom.pixel_mm)
    level_used = next(n for n, (_, g) in enumerate(image.levels) if g is grid)
    return _geometry_out(plane_geom, window, level_used, entry, target)
