"""Slices of a scan's image: orthogonal planes, trajectory reslices, window/level.

Every plane is a regular grid of pixels in the image frame (the frame of
:class:`services.scan.Volume`, in mm): pixel ``(row, col)`` sits at
``origin_mm + col * u_mm + row * v_mm`` with ``u_mm`` and ``v_mm`` orthogonal vectors of
length ``pixel_mm``. The geometry is returned beside the pixels, so a caller can map a mm
position to a pixel (:meth:`PlaneGeometry.to_pixel`) to draw markers, or a click back to mm
(:meth:`PlaneGeometry.to_mm`).

Planes
------
``axial``, ``coronal``, ``sagittal``
    Planes of constant image z, y and x. Axial shows +x to the right and +y down; coronal
    +x right and +z up; sagittal +y right and +z up. For a DICOM scan in LPS this is the
    radiological display (patient's left on the right of an axial slice, anterior at the
    top, superior at the top). The planes follow the image axes, not the patient axes:
    when ``patient_T_image`` is oblique, the orientation letters say what the edges face.
``inline``
    The plane containing a trajectory ``entry -> target`` and a perpendicular direction
    rotated about the path by ``angle_deg``; the path runs left to right (depth axis), so
    a force-depth plot can share the horizontal axis. ``angle_deg = 90`` gives the second
    inline view, orthogonal to the first.
``probe``
    The plane normal to the trajectory at ``depth_mm`` past the entry ("probe's eye").

Window/level maps intensities to grey: ``lo = level - width / 2`` maps to 0 and
``lo + width`` to 255. Presets for CT in HU: bone (level 400, width 1800), soft tissue
(level 40, width 400); for raw Micro-CT values they come from the image's statistics and
the bone threshold (:func:`window_preset`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import ndimage

from services.errors import DomainError

PlaneKind = Literal["axial", "coronal", "sagittal", "inline", "probe"]
PresetName = Literal["bone", "soft_tissue", "full"]

PLANES: tuple[str, ...] = ("axial", "coronal", "sagittal", "inline", "probe")
PRESETS: tuple[str, ...] = ("bone", "soft_tissue", "full")

#: CT presets (level, width) in HU, as radiology workstations ship them.
HU_PRESETS: dict[str, tuple[float, float]] = {"bone": (400.0, 1800.0), "soft_tissue": (40.0, 400.0)}

MAX_SIDE_PX = 2048
#: Bounds that keep every coordinate of a plane finite (a 2048-pixel side at 1 m per pixel).
MAX_PIXEL_MM = 1000.0
MAX_COORD_MM = 1e6
MAX_ANGLE_DEG = 1e4


class InvalidSlice(DomainError):
    """A slice request that cannot be drawn (names the parameter and the expected form)."""


@dataclass(frozen=True)
class ImageGrid:
    """Where a volume's voxels sit in the image frame.

    Attributes
    ----------
    shape : (nz, ny, nx)
    spacing_mm : (sx, sy, sz)
    origin_mm : (x, y, z) of the centre of voxel (0, 0, 0)
    patient_T_image : ndarray, shape (4, 4), optional
        Image frame -> patient LPS (mm). None: the orientation letters name image axes.
    """

    shape: tuple[int, int, int]
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    patient_T_image: np.ndarray | None = None

    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres of the first and last voxels, ``(x, y, z)`` each, in mm."""
        nz, ny, nx = self.shape
        lo = np.asarray(self.origin_mm, float)
        hi = lo + np.array([nx - 1, ny - 1, nz - 1], float) * np.asarray(self.spacing_mm)
        return lo, hi

    def centre_mm(self) -> np.ndarray:
        lo, hi = self.bounds_mm()
        return (lo + hi) / 2


@dataclass(frozen=True)
class PlaneGeometry:
    """A slice's pixel grid in the image frame.

    Attributes
    ----------
    kind : the plane's name (see the module docstring)
    origin_mm : ndarray, shape (3,)
        Centre of pixel (row 0, col 0), top left.
    u_mm, v_mm : ndarray, shape (3,)
        One pixel step along a row (to the right) and down a column; length ``pixel_mm``.
    width_px, height_px : int
    pixel_mm : float
    letters : dict
        Orientation letters at the ``left``, ``right``, ``top``, ``bottom`` edges
        ("R"/"L"/"A"/"P"/"S"/"I" with a patient frame, "+x"/"-x"... without).
    position_mm : float
        Orthogonal planes: the plane's coordinate along its normal axis. Trajectory planes:
        the angle (inline) or depth (probe).
    """

    kind: str
    origin_mm: np.ndarray
    u_mm: np.ndarray
    v_mm: np.ndarray
    width_px: int
    height_px: int
    pixel_mm: float
    letters: dict[str, str]
    position_mm: float

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u_mm, self.v_mm)
        return n / np.linalg.norm(n)

    def to_mm(self, col: float, row: float) -> np.ndarray:
        """Image-frame position (mm) of a (fractional) pixel position."""
        return self.origin_mm + col * self.u_mm + row * self.v_mm

    def to_pixel(self, p_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(col, row, distance to the plane in mm) of image-frame points, shape (..., 3)."""
        d = np.asarray(p_mm, float) - self.origin_mm
        s2 = self.pixel_mm**2
        col = d @ self.u_mm / s2
        row = d @ self.v_mm / s2
        return np.stack([col, row], axis=-1), d @ self.normal

    def as_dict(self) -> dict[str, object]:
        return {
            "kind": self.kind,
            "origin_mm": self.origin_mm.tolist(),
            "u_mm": self.u_mm.tolist(),
            "v_mm": self.v_mm.tolist(),
            "width_px": self.width_px,
            "height_px": self.height_px,
            "pixel_mm": self.pixel_mm,
            "letters": dict(self.letters),
            "position_mm": self.position_mm,
        }


@dataclass(frozen=True)
class Window:
    """Grey mapping: ``level - width/2`` -> black, ``level + width/2`` -> white."""

    level: float
    width: float

    @classmethod
    def from_range(cls, lo: float, hi: float) -> Window:
        return cls(level=(lo + hi) / 2, width=max(hi - lo, 1e-6))


@dataclass(frozen=True)
class ImageStats:
    """Intensity summary of a volume (from a subsample), for raw-value presets."""

    min: float
    max: float
    p01: float
    p999: float
    threshold: float | None = None


def image_stats(
    data: np.ndarray, *, threshold: float | None = None, max_samples: int = 200_000
) -> ImageStats:
    """Min, max and the 1st / 99.9th percentiles from an evenly strided subsample.

    Parameters
    ----------
    data : ndarray, shape (nz, ny, nx)
    threshold : the bone threshold of the scan's cloud, kept for :func:`window_preset`
    """
    step = max(1, math.ceil((data.size / max_samples) ** (1 / 3)))
    # a strided view, copied as float32: a fixed-size subsample (<= 4 bytes x max_samples)
    sample = np.array(data[::step, ::step, ::step], dtype=np.float32).reshape(-1)
    p01, p999 = np.percentile(sample, [1.0, 99.9], overwrite_input=True)
    return ImageStats(
        min=float(data.min()),
        max=float(data.max()),
        p01=float(p01),
        p999=float(p999),
        threshold=None if threshold is None else float(threshold),
    )


def window_preset(name: str, *, units: str, stats: ImageStats) -> Window:
    """The window of a preset.

    CT in HU: bone (level 400, width 1800), soft tissue (level 40, width 400). Raw values
    (Micro-CT): bone spans from half-way below the bone threshold to the 99.9th percentile,
    so trabeculae are grey and cortex white; soft tissue spans the 1st percentile to the
    threshold; no threshold falls back to the full range. ``full``: min to max.
    """
    if name not in PRESETS:
        raise InvalidSlice(f"window preset must be one of {', '.join(PRESETS)}, got {name!r}")
    if name == "full":
        return Window.from_range(stats.min, stats.max)
    if units == "HU":
        level, width = HU_PRESETS[name]
        return Window(level, width)
    t = stats.threshold
    if t is None or not stats.p01 < t < stats.p999:
        return Window.from_range(stats.min, stats.max)
    if name == "bone":
        return Window.from_range(t - 0.5 * (stats.p999 - t), stats.p999)
    return Window.from_range(stats.p01, t)


# --- plane geometry ---------------------------------------------------------------------

_AXES = np.eye(3)
# (u, v) unit directions per orthogonal plane, and the axis of its normal (x=0, y=1, z=2).
_ORTHO: dict[str, tuple[np.ndarray, np.ndarray, int]] = {
    "axial": (_AXES[0], _AXES[1], 2),
    "coronal": (_AXES[0], -_AXES[2], 1),
    "sagittal": (_AXES[1], -_AXES[2], 0),
}
_LPS_LETTERS = (("R", "L"), ("A", "P"), ("I", "S"))  # (negative, positive) per axis
_IMAGE_LETTERS = (("-x", "+x"), ("-y", "+y"), ("-z", "+z"))


def _letter(direction: np.ndarray, patient_T_image: np.ndarray | None) -> str:
    """The label of the edge a direction points to: its dominant patient (or image) axis."""
    if patient_T_image is None:
        d, names = direction, _IMAGE_LETTERS
    else:
        d, names = np.asarray(patient_T_image, float)[:3, :3] @ direction, _LPS_LETTERS
    axis = int(np.argmax(np.abs(d)))
    return names[axis][1 if d[axis] > 0 else 0]


def _letters(u: np.ndarray, v: np.ndarray, patient_T_image: np.ndarray | None) -> dict[str, str]:
    return {
        "left": _letter(-u, patient_T_image),
        "right": _letter(u, patient_T_image),
        "top": _letter(-v, patient_T_image),
        "bottom": _letter(v, patient_T_image),
    }


def _check_size(width_px: int, height_px: int) -> None:
    for name, n in (("width_px", width_px), ("height_px", height_px)):
        if not 8 <= n <= MAX_SIDE_PX:
            raise InvalidSlice(f"{name} must be between 8 and {MAX_SIDE_PX} pixels, got {n}")


def _check_pixel(pixel_mm: float) -> None:
    if not (math.isfinite(pixel_mm) and 0 < pixel_mm <= MAX_PIXEL_MM):
        raise InvalidSlice(
            f"pixel_mm must be a positive number up to {MAX_PIXEL_MM:g} mm, got {pixel_mm!r}"
        )


def _check_number(name: str, value: float, limit: float) -> None:
    if not (math.isfinite(value) and abs(value) <= limit):
        raise InvalidSlice(f"{name} must be a finite number within +-{limit:g}, got {value!r}")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def orthogonal_plane(
    grid: ImageGrid,
    kind: str,
    *,
    position_mm: float | None = None,
    width_px: int = 512,
    height_px: int = 512,
    pixel_mm: float | None = None,
    centre_mm: np.ndarray | None = None,
) -> PlaneGeometry:
    """An axial, coronal or sagittal plane.

    Parameters
    ----------
    grid : the volume's voxel grid
    kind : "axial" | "coronal" | "sagittal"
    position_mm : the plane's image z (axial), y (coronal) or x (sagittal) in mm; default
        the volume's centre. Must lie within the volume (to half a voxel).
    width_px, height_px : the slice's size in pixels
    pixel_mm : pixel size; default: the whole volume's in-plane extent fits
    centre_mm : in-plane point drawn at the slice's centre; default the volume's centre
    """
    if kind not in _ORTHO:
        raise InvalidSlice(f"plane must be one of axial, coronal, sagittal here, got {kind!r}")
    _check_size(width_px, height_px)
    u, v, axis = _ORTHO[kind]
    lo, hi = grid.bounds_mm()
    spacing = np.asarray(grid.spacing_mm, float)
    centre = grid.centre_mm() if centre_mm is None else np.asarray(centre_mm, float).copy()
    if centre.shape != (3,) or not np.all(np.abs(centre) <= MAX_COORD_MM):  # NaN fails too
        raise InvalidSlice(f"centre_mm must be 3 finite numbers within +-{MAX_COORD_MM:g} mm")
    if position_mm is None:
        position_mm = float(grid.centre_mm()[axis])
    half = spacing[axis] / 2
    if not (math.isfinite(position_mm) and lo[axis] - half <= position_mm <= hi[axis] + half):
        raise InvalidSlice(
            f"position_mm {position_mm:g} is outside the volume: {kind} planes run from "
            f"{lo[axis]:g} to {hi[axis]:g} mm"
        )
    centre[axis] = position_mm
    if pixel_mm is None:
        extent = (hi - lo) + spacing
        pixel_mm = float(max(abs(u) @ extent / width_px, abs(v) @ extent / height_px))
    _check_pixel(pixel_mm)
    origin = centre - (width_px - 1) / 2 * pixel_mm * u - (height_px - 1) / 2 * pixel_mm * v
    return PlaneGeometry(
        kind=kind,
        origin_mm=origin,
        u_mm=u * pixel_mm,
        v_mm=v * pixel_mm,
        width_px=width_px,
        height_px=height_px,
        pixel_mm=pixel_mm,
        letters=_letters(u, v, grid.patient_T_image),
        position_mm=float(position_mm),
    )


def path_frame(
    entry_mm: np.ndarray, target_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit path direction ``d`` and two perpendiculars ``(e1, e2)`` with ``e1 x e2 = d``.

    ``e1`` is the image axis most perpendicular to the path (z for a path in the axial plane,
    so the first inline view is the "coronal-like" one), made orthogonal to ``d``.
    """
    entry, target = np.asarray(entry_mm, float), np.asarray(target_mm, float)
    ok = entry.shape == (3,) and target.shape == (3,)
    if not (
        ok
        and np.all(np.isfinite([entry, target]))
        and np.all(np.abs([entry, target]) <= MAX_COORD_MM)
    ):
        raise InvalidSlice(
            f"entry_mm and target_mm must be 3 finite numbers (x, y, z in mm, within "
            f"+-{MAX_COORD_MM:g})"
        )
    length = float(np.linalg.norm(target - entry))
    if length < 1e-6:
        raise InvalidSlice("entry_mm and target_mm coincide: a trajectory needs two points")
    d = (target - entry) / length
    ref = _AXES[2 - int(np.argmin(np.abs(d[::-1])))]  # ties go to z, then y
    e1 = _unit(ref - (ref @ d) * d)
    if e1 @ ref < 0:
        e1 = -e1
    e2 = np.cross(d, e1)
    return d, e1, e2


def _rotate_about(
    d: np.ndarray, e1: np.ndarray, e2: np.ndarray, angle_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    a = math.radians(angle_deg)
    return math.cos(a) * e1 + math.sin(a) * e2, -math.sin(a) * e1 + math.cos(a) * e2


def inline_plane(
    grid: ImageGrid,
    entry_mm: np.ndarray,
    target_mm: np.ndarray,
    *,
    angle_deg: float = 0.0,
    width_px: int = 512,
    height_px: int = 256,
    pixel_mm: float | None = None,
    margin_mm: float = 10.0,
) -> PlaneGeometry:
    """The plane containing the path, rotated about it by ``angle_deg``.

    The path runs along a row from left to right: the entry sits ``margin_mm`` from the left
    edge, at the middle row; column ``c`` is at depth ``(c - c_entry) * pixel_mm`` past the
    entry. Default ``pixel_mm``: the path plus both margins fills the width. The vertical
    axis points down along ``-(cos a e1 + sin a e2)`` (see :func:`path_frame`).
    """
    _check_size(width_px, height_px)
    _check_number("angle_deg", angle_deg, MAX_ANGLE_DEG)
    _check_number("margin_mm", margin_mm, MAX_COORD_MM)
    if margin_mm < 0:
        raise InvalidSlice(f"margin_mm must be >= 0, got {margin_mm!r}")
    d, e1, e2 = path_frame(entry_mm, target_mm)
    length = float(np.linalg.norm(np.asarray(target_mm, float) - np.asarray(entry_mm, float)))
    if pixel_mm is None:
        pixel_mm = (length + 2 * margin_mm) / (width_px - 1)
    _check_pixel(pixel_mm)
    up, _ = _rotate_about(d, e1, e2, angle_deg)
    v = -up
    origin = np.asarray(entry_mm, float) - margin_mm * d - (height_px - 1) / 2 * pixel_mm * v
    return PlaneGeometry(
        kind="inline",
        origin_mm=origin,
        u_mm=d * pixel_mm,
        v_mm=v * pixel_mm,
        width_px=width_px,
        height_px=height_px,
        pixel_mm=float(pixel_mm),
        letters=_letters(d, v, grid.patient_T_image),
        position_mm=float(angle_deg),
    )


def probe_plane(
    grid: ImageGrid,
    entry_mm: np.ndarray,
    target_mm: np.ndarray,
    *,
    depth_mm: float,
    angle_deg: float = 0.0,
    width_px: int = 256,
    height_px: int = 256,
    pixel_mm: float | None = None,
    field_mm: float = 40.0,
) -> PlaneGeometry:
    """The plane normal to the path at ``depth_mm`` past the entry; the path is at its centre.

    ``u`` is ``e2`` and ``v`` is ``-e1`` rotated by ``angle_deg`` about the path, so with
    the same angle the probe's vertical matches the inline view's. Default ``pixel_mm``:
    ``field_mm`` across the smaller side.
    """
    _check_size(width_px, height_px)
    _check_number("depth_mm", depth_mm, MAX_COORD_MM)
    _check_number("angle_deg", angle_deg, MAX_ANGLE_DEG)
    d, e1, e2 = path_frame(entry_mm, target_mm)
    if pixel_mm is None:
        if not (math.isfinite(field_mm) and 0 < field_mm <= MAX_COORD_MM):
            raise InvalidSlice(f"field_mm must be a positive number, got {field_mm!r}")
        pixel_mm = field_mm / (min(width_px, height_px) - 1)
    _check_pixel(pixel_mm)
    up, side = _rotate_about(d, e1, e2, angle_deg)
    u, v = side, -up
    centre = np.asarray(entry_mm, float) + depth_mm * d
    origin = centre - (width_px - 1) / 2 * pixel_mm * u - (height_px - 1) / 2 * pixel_mm * v
    return PlaneGeometry(
        kind="probe",
        origin_mm=origin,
        u_mm=u * pixel_mm,
        v_mm=v * pixel_mm,
        width_px=width_px,
        height_px=height_px,
        pixel_mm=float(pixel_mm),
        letters=_letters(u, v, grid.patient_T_image),
        position_mm=float(depth_mm),
    )


# --- sampling and grey mapping ------------------------------------------------------------


def sample_plane(
    data: np.ndarray, grid: ImageGrid, plane: PlaneGeometry, *, order: int = 1
) -> np.ndarray:
    """Intensities on the plane's pixels, NaN outside the volume.

    Parameters
    ----------
    data : ndarray, shape (nz, ny, nx)
        The volume (a memory map works: only the voxels the plane touches are read).
    grid : the volume's grid (``grid.shape == data.shape``; a coarser pyramid level has
        its own grid)
    plane : from :func:`orthogonal_plane`, :func:`inline_plane` or :func:`probe_plane`
    order : spline order for :func:`scipy.ndimage.affine_transform` (0 nearest, 1 linear)

    Returns
    -------
    ndarray, shape (height_px, width_px), float32
    """
    if tuple(data.shape) != tuple(grid.shape):
        raise InvalidSlice(f"volume shape {data.shape} does not match its grid {grid.shape}")
    h, w = plane.height_px, plane.width_px
    spacing = np.asarray(grid.spacing_mm, float)
    # Voxel index (i, j, k) = o + col * du + row * dv: one affine map from pixels to voxels,
    # so scipy needs no coordinate arrays (ndimage.affine_transform, not map_coordinates).
    o = (plane.origin_mm - np.asarray(grid.origin_mm, float)) / spacing
    du, dv = plane.u_mm / spacing, plane.v_mm / spacing
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]
    inside = np.ones((h, w), dtype=bool)
    coords = []
    for axis, n in zip((2, 1, 0), grid.shape, strict=True):  # (z, y, x) = (k, j, i)
        c = np.float32(o[axis]) + rows * np.float32(dv[axis]) + cols * np.float32(du[axis])
        inside &= (c >= -0.5) & (c <= n - 0.5)
        coords.append(c)
    values = np.full((h, w), np.nan, dtype=np.float32)
    if not inside.any():
        return values
    # Only the box the plane crosses is read (a thin slab for the orthogonal planes).
    box = []
    for c, n in zip(coords, grid.shape, strict=True):
        a = max(0, int(math.floor(np.where(inside, c, np.inf).min())) - 1)
        b = min(n, int(math.ceil(np.where(inside, c, -np.inf).max())) + 2)
        box.append(slice(a, b))
    start = np.array([s.start for s in box], float)
    kji_o, kji_du, kji_dv = o[::-1] - start, du[::-1], dv[::-1]
    flat = np.nonzero((np.abs(kji_du) < 1e-12) & (np.abs(kji_dv) < 1e-12))[0]
    if flat.size:  # a plane of constant k, j or i: blend two voxel planes, then 2-D
        out = _sample_axis_plane(data, box, int(flat[0]), kji_o, kji_du, kji_dv, (h, w), order)
        values[inside] = out[inside]
        return values
    sub = np.asarray(data[tuple(box)])
    if sub.dtype.byteorder not in ("=", "|"):
        sub = sub.astype(sub.dtype.newbyteorder("="))
    matrix = np.zeros((3, 3))
    matrix[:, 1] = dv[::-1]  # output axes (0, row, col) -> input axes (k, j, i)
    matrix[:, 2] = du[::-1]
    out = ndimage.affine_transform(
        sub,
        matrix,
        offset=o[::-1] - start,
        output_shape=(1, h, w),
        order=order,
        mode="nearest",
        output=np.float32,
    )[0]
    values[inside] = out[inside]
    return values


def _sample_axis_plane(
    data: np.ndarray,
    box: list[slice],
    axis: int,
    o: np.ndarray,
    du: np.ndarray,
    dv: np.ndarray,
    shape: tuple[int, int],
    order: int,
) -> np.ndarray:
    """A plane normal to voxel axis ``axis`` (0 k, 1 j, 2 i) of the box: 4 neighbours, not 8.

    ``o``, ``du``, ``dv`` are the pixel -> box-index map in (k, j, i) order.
    """
    t = float(o[axis])
    n = box[axis].stop - box[axis].start
    t = min(max(t, 0.0), n - 1.0)
    i0 = min(int(math.floor(t)), n - 1)
    frac = t - i0
    if order == 0:
        i0, frac = int(round(t)), 0.0

    def plane_at(i: int) -> np.ndarray:
        index: list[slice | int] = list(box)
        index[axis] = box[axis].start + i
        return np.asarray(data[tuple(index)], dtype=np.float32)

    slab = plane_at(i0)
    if frac > 1e-9 and i0 + 1 < n:  # a new array: never scale the caller's volume in place
        slab = slab * np.float32(1.0 - frac) + np.float32(frac) * plane_at(i0 + 1)
    keep = [a for a in range(3) if a != axis]
    matrix = np.stack([dv[keep], du[keep]], axis=1)  # (row, col) -> the two in-plane axes
    return ndimage.affine_transform(
        slab,
        matrix,
        offset=o[keep],
        output_shape=shape,
        order=order,
        mode="nearest",
        output=np.float32,
    )


def apply_window(values: np.ndarray, window: Window) -> np.ndarray:
    """Grey levels uint8 of the same shape; NaN (outside the volume) -> 0."""
    if not (
        math.isfinite(window.level)
        and math.isfinite(window.width)
        and window.width > 0
        and abs(window.level) + window.width < 1e12
    ):
        raise InvalidSlice(
            f"window needs a finite level and a width > 0, got level {window.level!r}, "
            f"width {window.width!r}"
        )
    lo = window.level - window.width / 2
    scaled = (values - np.float32(lo)) * np.float32(255.0 / window.width)
    np.clip(scaled, 0, 255, out=scaled)
    out = np.nan_to_num(scaled, nan=0.0)
    return (out + 0.5).astype(np.uint8)


def downsample2(data: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Half-resolution copy by 2x2x2 block means (odd trailing voxels dropped), same dtype.

    Works two slices at a time, so the temporary memory is a few slices, not the volume;
    ``out`` (for instance a memory-mapped ``.npy``) receives the result.
    """
    nz, ny, nx = (n // 2 for n in data.shape)
    if min(nz, ny, nx) < 1:
        raise InvalidSlice(f"a volume of shape {data.shape} is too small to halve")
    if out is None:
        out = np.empty((nz, ny, nx), dtype=data.dtype)
    for k in range(nz):
        pair = np.asarray(data[2 * k : 2 * k + 2, : 2 * ny, : 2 * nx], dtype=np.float32)
        block = pair.reshape(2, ny, 2, nx, 2).mean(axis=(0, 2, 4))
        if np.issubdtype(data.dtype, np.integer):
            block = np.rint(block)
        out[k] = block.astype(data.dtype)
    return out


def halved_grid(grid: ImageGrid) -> ImageGrid:
    """The grid of :func:`downsample2`'s output (block centres)."""
    nz, ny, nx = grid.shape
    spacing = np.asarray(grid.spacing_mm, float)
    origin = np.asarray(grid.origin_mm, float) + spacing / 2
    return ImageGrid(
        shape=(nz // 2, ny // 2, nx // 2),
        spacing_mm=tuple(float(s) for s in 2 * spacing),  # type: ignore[arg-type]
        origin_mm=tuple(float(o) for o in origin),  # type: ignore[arg-type]
        patient_T_image=grid.patient_T_image,
    )


# --- the stored image: a folder of .npy levels beside the scan's cloud ---------------------

#: Levels are added (each half the previous) while a level holds more voxels than this.
PYRAMID_ABOVE_VOXELS = 256**3


@dataclass(frozen=True)
class StoredImage:
    """A scan's image as stored: full resolution first, then coarser levels (memory maps).

    Attributes
    ----------
    levels : tuple of (data, grid)
        ``levels[0]`` is the volume as uploaded; each next one halves it (:func:`downsample2`).
    units : "raw" | "HU"
    stats : intensity summary of the full-resolution volume
    frame_source : where ``patient_T_image`` came from ("dicom", "nifti", "assumed", or
        "none" when the scan had no patient frame)
    """

    levels: tuple[tuple[np.ndarray, ImageGrid], ...]
    units: str
    stats: ImageStats
    frame_source: str

    @property
    def grid(self) -> ImageGrid:
        return self.levels[0][1]

    def level_for(self, pixel_mm: float) -> tuple[np.ndarray, ImageGrid]:
        """The coarsest level whose voxels are no larger than ``pixel_mm`` (else the finest)."""
        best = self.levels[0]
        for data, grid in self.levels[1:]:
            if max(grid.spacing_mm) <= pixel_mm:
                best = (data, grid)
        return best


def save_image(
    folder: Path,
    data: np.ndarray,
    grid: ImageGrid,
    *,
    units: str,
    threshold: float | None = None,
    frame_source: str = "none",
    pyramid_above_voxels: int = PYRAMID_ABOVE_VOXELS,
) -> None:
    """Write ``level0.npy`` (the volume as given), coarser levels and ``image.json``.

    ``np.save`` streams the array to disk and the coarser levels are written slab by slab
    into memory-mapped files, so saving adds only a few slices of memory to the volume's.
    """
    folder.mkdir(parents=True, exist_ok=False)
    np.save(folder / "level0.npy", data, allow_pickle=False)
    grids = [grid]
    current: np.ndarray = data
    while int(np.prod(current.shape)) > pyramid_above_voxels and min(current.shape) >= 4:
        g = halved_grid(grids[-1])
        out = np.lib.format.open_memmap(
            folder / f"level{len(grids)}.npy", mode="w+", dtype=data.dtype, shape=g.shape
        )
        downsample2(current, out=out)
        out.flush()
        current = out
        grids.append(g)
    stats = image_stats(data, threshold=threshold)
    meta = {
        "units": units,
        "frame_source": frame_source,
        "stats": {k: getattr(stats, k) for k in ("min", "max", "p01", "p999", "threshold")},
        "patient_T_image": None
        if grid.patient_T_image is None
        else np.asarray(grid.patient_T_image, float).tolist(),
        "levels": [
            {
                "shape": list(g.shape),
                "spacing_mm": list(g.spacing_mm),
                "origin_mm": list(g.origin_mm),
            }
            for g in grids
        ],
    }
    (folder / "image.json").write_text(json.dumps(meta))


def load_image(folder: Path) -> StoredImage:
    """The image :func:`save_image` wrote, its levels memory-mapped (read on demand)."""
    meta = json.loads((folder / "image.json").read_text())
    frame = meta.get("patient_T_image")
    patient_T_image = None if frame is None else np.asarray(frame, float)
    levels = []
    for n, lv in enumerate(meta["levels"]):
        grid = ImageGrid(
            shape=tuple(lv["shape"]),
            spacing_mm=tuple(lv["spacing_mm"]),
            origin_mm=tuple(lv["origin_mm"]),
            patient_T_image=patient_T_image,
        )
        levels.append((np.load(folder / f"level{n}.npy", mmap_mode="r", allow_pickle=False), grid))
    return StoredImage(
        levels=tuple(levels),
        units=meta["units"],
        stats=ImageStats(**meta["stats"]),
        frame_source=meta.get("frame_source", "none"),
    )


__all__ = [
    "PYRAMID_ABOVE_VOXELS",
    "StoredImage",
    "load_image",
    "save_image",
    "HU_PRESETS",
    "PLANES",
    "PRESETS",
    "ImageGrid",
    "ImageStats",
    "InvalidSlice",
    "PlaneGeometry",
    "Window",
    "apply_window",
    "downsample2",
    "halved_grid",
    "image_stats",
    "inline_plane",
    "orthogonal_plane",
    "path_frame",
    "probe_plane",
    "sample_plane",
    "window_preset",
]
