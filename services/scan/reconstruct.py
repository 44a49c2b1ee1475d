"""Volume -> point cloud: voxel centres weighted by their bone volume fraction (spec 2, 11)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from services.errors import InvalidScan
from services.scan.threshold import (
    MIN_BONE_FRACTION,
    Calibration,
    otsu_threshold,
    two_phase_calibration,
)
from services.scan.volume import (
    _SLAB_VOXELS,
    PointCloud,
    Volume,
    _as_origin,
    _as_spacing,
    _check_finite,
    _numeric_data,
)

#: For a volume in HU, the default Otsu threshold is computed over voxels above this value
#: only, so that it separates bone from soft tissue rather than soft tissue from air.
HU_SOFT_TISSUE_FLOOR = -200.0


Weighting = Literal["fraction", "unit", "intensity"]


def _checked_data(volume: Volume) -> np.ndarray:
    """The volume's data, checked (3-D, numeric, finite; spacing and origin valid)."""
    _as_spacing(volume.spacing_mm, what="volume spacing_mm")
    _as_origin(volume.origin_mm, what="volume origin_mm")
    data = np.asarray(volume.data)
    if data.ndim != 3:
        raise InvalidScan(f"a volume must be 3-D (z, y, x), got shape {data.shape}")
    if data.size == 0:
        raise InvalidScan(f"the volume is empty (shape {data.shape})")
    data = np.ascontiguousarray(_numeric_data(data, "the volume"))
    _check_finite(data, "the volume")
    return data


def _at_or_above(slab: np.ndarray, threshold: float) -> np.ndarray:
    """Boolean mask ``slab >= threshold``, comparing integers as integers (exact and fast)."""
    if slab.dtype.kind in "iu":
        info = np.iinfo(slab.dtype)
        t = math.ceil(threshold)
        if t > info.max:
            return np.zeros(slab.shape, dtype=bool)
        if t <= info.min:
            return np.ones(slab.shape, dtype=bool)
        return slab >= slab.dtype.type(t)
    return slab >= np.float64(threshold)


def _subdivisions(
    spacing_mm: tuple[float, float, float], max_point_spacing_mm: float | None
) -> tuple[int, int, int]:
    if max_point_spacing_mm is None:
        return (1, 1, 1)
    return tuple(max(1, math.ceil(s / max_point_spacing_mm - 1e-9)) for s in spacing_mm)  # type: ignore[return-value]


def _subdivide(
    points: np.ndarray,
    weights: np.ndarray | None,
    spacing_mm: tuple[float, float, float],
    max_point_spacing_mm: float | None,
) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Each voxel as ``prod(n_k)`` points evenly inside it, ``n_k = ceil(s_k / max spacing)``."""
    subs = _subdivisions(spacing_mm, max_point_spacing_mm)
    if subs == (1, 1, 1):
        return points, weights, 1
    axes = [((np.arange(k) + 0.5) / k - 0.5) * s for k, s in zip(subs, spacing_mm, strict=True)]
    offsets = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    out = (points[:, None, :] + offsets[None, :, :].astype(np.float32)).reshape(-1, 3)
    w = None if weights is None else np.repeat(weights, offsets.shape[0])
    return out, w, int(offsets.shape[0])


def _plain_threshold(
    data: np.ndarray,
    units: str,
    threshold: float | None,
    levels: tuple[float, float] | None,
    weighting: str,
) -> float:
    """The bone threshold of the ``unit`` and ``intensity`` weightings."""
    if levels is not None:
        raise InvalidScan("levels apply to weighting='fraction' only")
    if threshold is None:
        above = HU_SOFT_TISSUE_FLOOR if units == "HU" else None
        t = otsu_threshold(data, above=above)
    else:
        t = float(threshold)
        if not math.isfinite(t):
            raise InvalidScan(f"threshold must be finite, got {threshold!r}")
    if weighting == "intensity" and t <= 0:
        raise InvalidScan(f"intensity weighting needs a threshold > 0, got {t:g}")
    return t


def volume_to_cloud(
    volume: Volume,
    *,
    threshold: float | None = None,
    weighting: Weighting = "fraction",
    levels: tuple[float, float] | None = None,
    min_fraction: float = MIN_BONE_FRACTION,
    max_point_spacing_mm: float | None = 1.0,
) -> PointCloud:
    """Bone points at the voxel centres, each weighted by its voxel's bone volume fraction.

    Spec sections 2 and 11. With the default ``weighting="fraction"`` every voxel with a bone
    volume fraction ``phi >= min_fraction`` becomes a point of weight ``phi`` from the
    volume's :class:`Calibration` (see :func:`two_phase_calibration`: given ``levels``, else
    the class means on either side of ``threshold``, else the HU map for a CT, else Otsu's two
    classes for Micro-CT grey values).

    Parameters
    ----------
    volume : Volume
        Data of shape (nz, ny, nx).
    threshold : float, optional
        In the volume's units (HU for a CT). ``"fraction"``: splits the two phases whose means
        become the calibration levels. ``"unit"``/``"intensity"``: the bone threshold (default
        :func:`otsu_threshold`; for ``units == "HU"`` over voxels above
        :data:`HU_SOFT_TISSUE_FLOOR` only, so that it separates bone from soft tissue).
    weighting : {"fraction", "unit", "intensity"}
        ``"fraction"``: weights = bone volume fractions (spec section 11). ``"unit"``: weights
        None (1 per point, the voxels at or above the threshold). ``"intensity"``:
        ``value / threshold`` (>= 1), which needs a threshold > 0.
    levels : (float, float), optional
        ``(low, high)`` grey values (volume units) of ``phi = 0`` and ``phi = 1``.
    min_fraction : float
        Voxels with a smaller bone volume fraction are left out (memory).
    max_point_spacing_mm : float or None
        A voxel longer than this along an axis (a 3 mm CT slice against a 3 mm drill) is
        represented by several points along that axis, each standing for an equal part of
        the voxel, so a drill-sized cylinder samples it evenly (``"fraction"`` weighting
        only). None: one point per voxel.

    Returns
    -------
    PointCloud
        ``points_mm`` float32 (N, 3), ``(x, y, z) = origin + (i*sx, j*sy, k*sz)`` in mm, in
        C order of the voxels (z slowest); ``weights`` the bone fractions (float32) or as
        ``weighting`` says; ``point_volume_mm3`` the voxel volume (over the points per voxel);
        ``threshold`` the lowest grey value kept; ``calibration`` (fraction weighting) and
        ``spacing_mm`` the scan's voxel spacing.

    Raises
    ------
    InvalidScan
        An invalid volume, threshold or levels, no voxel at or above the cut-off.

    Notes
    -----
    The work runs slab by slab (about 1 M voxels each): a first pass counts the voxels per
    slab, a second fills a preallocated float32 array, so the peak memory is the output
    plus small slab temporaries (no full-volume float64 or int64 arrays).

    Examples
    --------
    >>> from services.scan import volume_from_array
    >>> v = volume_from_array(np.array([[[0, 9], [0, 0]]], np.uint8), spacing_mm=(0.5, 1, 1))
    >>> volume_to_cloud(v, threshold=5, weighting="unit").points_mm
    array([[0.5, 0. , 0. ]], dtype=float32)
    >>> volume_to_cloud(v, levels=(0, 12)).weights
    array([0.75], dtype=float32)
    """
    data = _checked_data(volume)
    if weighting not in ("fraction", "unit", "intensity"):
        raise InvalidScan(f"weighting must be 'fraction', 'unit' or 'intensity', got {weighting!r}")
    if max_point_spacing_mm is not None and not (
        math.isfinite(max_point_spacing_mm) and max_point_spacing_mm > 0
    ):
        raise InvalidScan(f"max_point_spacing_mm must be > 0, got {max_point_spacing_mm!r}")
    calibration: Calibration | None = None
    if weighting == "fraction":
        calibration = two_phase_calibration(
            data,
            units=volume.units,
            threshold=threshold,
            levels=levels,
            min_fraction=min_fraction,
            hu_floor=HU_SOFT_TISSUE_FLOOR,
        )
        t = calibration.cutoff
    else:
        t = _plain_threshold(data, volume.units, threshold, levels, weighting)
    nz, ny, nx = data.shape
    step = max(1, _SLAB_VOXELS // (ny * nx))
    starts = range(0, nz, step)
    counts = [int(np.count_nonzero(_at_or_above(data[z0 : z0 + step], t))) for z0 in starts]
    n = sum(counts)
    if n == 0:
        what = "the bone fraction cut-off" if calibration is not None else "the threshold"
        raise InvalidScan(
            f"no voxel at or above {what} {t:g} (the volume's maximum is {float(data.max()):g})"
        )
    points = np.empty((n, 3), dtype=np.float32)
    weights = np.empty(n, dtype=np.float32) if weighting != "unit" else None
    sz = volume.spacing_mm[2]
    buffer = np.empty(max(counts), dtype=np.float64)  # one slab's coordinates, in float64
    pos = 0
    for z0, count in zip(starts, counts, strict=True):
        if count == 0:
            continue
        slab = data[z0 : z0 + step]
        mask = _at_or_above(slab, t)
        seg = slice(pos, pos + count)
        tmp = buffer[:count]
        for axis, index in enumerate(reversed(np.nonzero(mask))):  # (i, j, k) -> (x, y, z)
            np.multiply(index, volume.spacing_mm[axis], out=tmp)
            tmp += volume.origin_mm[axis] + (z0 * sz if axis == 2 else 0.0)
            points[seg, axis] = tmp
        if weights is not None and calibration is not None:
            weights[seg] = calibration.fraction(slab[mask])
        elif weights is not None:
            np.divide(slab[mask], t, out=tmp)
            weights[seg] = tmp
        pos += count
    spacing = (
        float(volume.spacing_mm[0]),
        float(volume.spacing_mm[1]),
        float(volume.spacing_mm[2]),
    )
    per_voxel = 1
    if calibration is not None:
        points, weights, per_voxel = _subdivide(points, weights, spacing, max_point_spacing_mm)
    point_volume = volume.voxel_volume_mm3 / per_voxel
    return PointCloud(
        points_mm=points,
        weights=weights,
        point_volume_mm3=point_volume,
        threshold=t,
        calibration=calibration,
        spacing_mm=spacing,
    )
