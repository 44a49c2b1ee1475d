"""Picking a cloud point under a click: the point nearest the camera close to the click's ray.

A point cloud has no surface to intersect, so a click is a ray (origin at the camera, through
the clicked pixel) and the picked point is, among the points within ``max_distance_mm`` of
that ray and in front of the camera, the one with the smallest distance *along* the ray: the
surface the user sees, not whatever lies behind it.

``pick_point`` does this on any (N, 3) array; ``pick_in_index`` gives the same answer on a
``CloudIndex`` while reading only the grid cells along the ray (a few thousand points of a
25 M point scan), walking from the camera outwards and stopping once nothing nearer can come.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.errors import InvalidParameters
from services.path import CloudIndex

__all__ = ["Pick", "pick_in_index", "pick_point", "ray_box_interval"]

_CHUNK_SAMPLES = 32
"""Ray samples per batch of cells in ``pick_in_index`` (the early exit works per batch)."""


@dataclass(frozen=True)
class Pick:
    """A picked cloud point.

    Attributes
    ----------
    index : int
        Row of the point in the array searched (``points_mm`` or ``CloudIndex.points_mm``).
    point_mm : tuple of 3 float
        The point (mm).
    t_mm : float
        Its distance along the ray from the ray's origin (mm).
    off_ray_mm : float
        Its distance from the ray (mm), at most the ``max_distance_mm`` asked for.
    """

    index: int
    point_mm: tuple[float, float, float]
    t_mm: float
    off_ray_mm: float


def _ray(
    origin: object, direction: object, max_distance_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    d = np.asarray(direction, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or d.shape != (3,):
        raise InvalidParameters("ray_origin_mm and ray_direction must each be three numbers")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise InvalidParameters("ray_origin_mm and ray_direction must be finite")
    norm = float(np.linalg.norm(d))
    if norm < 1e-12:
        raise InvalidParameters("ray_direction has zero length: the ray points nowhere")
    if not (math.isfinite(max_distance_mm) and max_distance_mm > 0):
        raise InvalidParameters(f"max_distance_mm must be a number > 0, got {max_distance_mm!r}")
    return o, d / norm


def _box(within_mm: tuple[object, object] | None) -> tuple[np.ndarray, np.ndarray] | None:
    if within_mm is None:
        return None
    lo = np.asarray(within_mm[0], dtype=np.float64).reshape(-1)
    hi = np.asarray(within_mm[1], dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise InvalidParameters("within_mm must be two corners (lo, hi) of three numbers each")
    return lo, hi


def _nearest_on_ray(
    points: np.ndarray,
    o: np.ndarray,
    u: np.ndarray,
    r: float,
    box: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[int, float, float] | None:
    """(row, t, off-ray distance) of the smallest-t point within ``r`` of the ray, or None."""
    if points.shape[0] == 0:
        return None
    p = points.astype(np.float64)
    d = p - o
    t = d @ u
    off2 = np.einsum("ij,ij->i", d, d) - t * t
    ok = (t >= 0.0) & (off2 <= r * r)
    if box is not None:
        ok &= np.all((p >= box[0]) & (p <= box[1]), axis=1)
    if not np.any(ok):
        return None
    rows = np.flatnonzero(ok)
    k = int(rows[np.argmin(t[rows])])
    return k, float(t[k]), math.sqrt(max(float(off2[k]), 0.0))


def pick_point(
    points_mm: np.ndarray,
    ray_origin_mm: object,
    ray_direction: object,
    *,
    max_distance_mm: float,
    within_mm: tuple[object, object] | None = None,
) -> Pick | None:
    """The point nearest the ray's origin among those within ``max_distance_mm`` of the ray.

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        The cloud (mm), any float dtype.
    ray_origin_mm : array_like, shape (3,)
        Where the ray starts (the camera, mm). Points behind it are never picked.
    ray_direction : array_like, shape (3,)
        Direction of the ray; any non-zero length.
    max_distance_mm : float
        Largest distance of a picked point from the ray (mm); about a displayed point's size.
    within_mm : (array_like, array_like), optional
        Corners ``(lo, hi)``, each shape (3,), of a box (mm): only points inside it can be
        picked (the part of the cloud shown when the view cuts some of it away). Infinite
        corners are allowed.

    Returns
    -------
    Pick or None
        None when no point lies within ``max_distance_mm`` of the ray in front of its origin.

    Examples
    --------
    >>> pts = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 2.0], [3.0, 0.0, 1.0]])
    >>> pick_point(pts, (0, 0, 0), (0, 0, 1), max_distance_mm=0.1).index
    1
    """
    o, u = _ray(ray_origin_mm, ray_direction, max_distance_mm)
    pts = np.asarray(points_mm)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidParameters(f"points_mm must have shape (N, 3), got {pts.shape}")
    hit = _nearest_on_ray(pts, o, u, max_distance_mm, _box(within_mm))
    if hit is None:
        return None
    k, t, off = hit
    p = pts[k].astype(np.float64)
    return Pick(index=k, point_mm=(float(p[0]), float(p[1]), float(p[2])), t_mm=t, off_ray_mm=off)


def ray_box_interval(
    ray_origin_mm: np.ndarray, unit_direction: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray
) -> tuple[float, float] | None:
    """Distances ``(t0, t1)``, ``0 <= t0 <= t1``, along the ray inside the box, or None.

    Parameters
    ----------
    ray_origin_mm, unit_direction : ndarray, shape (3,)
    lo_mm, hi_mm : ndarray, shape (3,)
        Opposite corners of an axis-aligned box (mm).
    """
    t0, t1 = 0.0, math.inf
    for i in range(3):
        o, d = float(ray_origin_mm[i]), float(unit_direction[i])
        if abs(d) < 1e-15:
            if o < lo_mm[i] or o > hi_mm[i]:
                return None
            continue
        a, b = (float(lo_mm[i]) - o) / d, (float(hi_mm[i]) - o) / d
        if a > b:
            a, b = b, a
        t0, t1 = max(t0, a), min(t1, b)
        if t0 > t1:
            return None
    return t0, t1


def pick_in_index(
    index: CloudIndex,
    ray_origin_mm: object,
    ray_direction: object,
    *,
    max_distance_mm: float,
    within_mm: tuple[object, object] | None = None,
) -> Pick | None:
    """``pick_point`` on an indexed cloud, reading only the grid cells along the ray.

    Parameters
    ----------
    index : CloudIndex
    ray_origin_mm, ray_direction : array_like, shape (3,)
    max_distance_mm, within_mm
        As in ``pick_point``.

    Returns
    -------
    Pick or None
        ``Pick.index`` is a row of ``index.points_mm`` (which is sorted by cell, not in the
        order of the original cloud).

    Notes
    -----
    The ray is clipped to the grid's box grown by ``max_distance_mm`` and sampled every half
    cell; the cells within reach of each sample (``k = ceil((r + step/2) / cell)`` cells in
    each direction) hold every point within ``r`` of the ray. Batches of samples are read from
    the camera outwards; once a hit is nearer than anything the next batch's cells can hold,
    the walk stops.
    """
    o, u = _ray(ray_origin_mm, ray_direction, max_distance_mm)
    r = float(max_distance_mm)
    cell = index.cell_mm
    lo = index.lo_mm
    hi = lo + index.dims * cell
    box = _box(within_mm)
    if box is not None:
        lo_b, hi_b = np.maximum(lo, box[0]), np.minimum(hi, box[1])
        if np.any(lo_b > hi_b):
            return None
    else:
        lo_b, hi_b = lo, hi
    span = ray_box_interval(o, u, lo_b - r, hi_b + r)
    if span is None:
        return None
    t0, t1 = span
    step = cell / 2.0
    n_samples = int(math.floor((t1 - t0) / step)) + 2
    k = math.ceil((r + step / 2.0) / cell)
    rng = np.arange(-k, k + 1)
    offsets = np.stack(np.meshgrid(rng, rng, rng, indexing="ij"), axis=-1).reshape(-1, 3)
    # a point in a batch's cells lies at most this far before the batch's first sample
    margin = (k + 1) * cell * math.sqrt(3.0) + step
    dims = index.dims
    best: tuple[int, float, float] | None = None
    for first in range(0, n_samples, _CHUNK_SAMPLES):
        t_first = t0 + first * step
        if best is not None and best[1] < t_first - margin:
            break
        ts = t_first + step * np.arange(min(_CHUNK_SAMPLES, n_samples - first))
        centres = o + ts[:, None] * u
        base = np.floor((centres - lo) / cell).astype(np.int64)
        cells = (base[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
        inside = np.all((cells >= 0) & (cells < dims), axis=1)
        cells = cells[inside]
        if cells.shape[0] == 0:
            continue
        keys = np.unique((cells[:, 2] * dims[1] + cells[:, 1]) * dims[0] + cells[:, 0])
        pos = np.minimum(np.searchsorted(index.cell_keys, keys), index.cell_keys.size - 1)
        pos = pos[index.cell_keys[pos] == keys]
        if pos.size == 0:
            continue
        begin, end = index.cell_starts[pos], index.cell_starts[pos + 1]
        lengths = end - begin
        rows = np.arange(int(lengths.sum())) + np.repeat(
            begin - (np.cumsum(lengths) - lengths), lengths
        )
        hit = _nearest_on_ray(index.points_mm[rows], o, u, r, box)
        if hit is not None and (best is None or hit[1] < best[1]):
            best = (int(rows[hit[0]]), hit[1], hit[2])
    if best is None:
        return None
    row, t, off = best
    p = index.points_mm[row].astype(np.float64)
    return Pick(index=row, point_mm=(float(p[0]), float(p[1]), float(p[2])), t_mm=t, off_ray_mm=off)
