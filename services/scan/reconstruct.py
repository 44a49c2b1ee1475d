"""Volume -> point cloud: the centre of every voxel at or above the threshold (spec section 2)."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from services.errors import InvalidScan
from services.scan.threshold import otsu_threshold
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


Weighting = Literal["unit", "intensity"]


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


def volume_to_cloud(
    volume: Volume, *, threshold: float | None = None, weighting: Weighting = "unit"
) -> PointCloud:
    """Bone points: the centre of every voxel at or above the threshold (spec section 2).

    Parameters
    ----------
    volume : Volume
        Data of shape (nz, ny, nx).
    threshold : float, optional
        In the volume's units (HU for a CT). Default: :func:`otsu_threshold` of the volume;
        for ``units == "HU"`` computed over voxels above :data:`HU_SOFT_TISSUE_FLOOR`
        (-200 HU) only, so that it separates bone from soft tissue instead of soft tissue
        from the air around the patient.
    weighting : {"unit", "intensity"}
        ``"unit"``: weights None (1 per point). ``"intensity"``: ``value / threshold``
        (>= 1), which needs a threshold > 0.

    Returns
    -------
    PointCloud
        ``points_mm`` float32 (N, 3), ``(x, y, z) = origin + (i*sx, j*sy, k*sz)`` in mm, in
        C order of the voxels (z slowest); ``point_volume_mm3`` the voxel volume;
        ``threshold`` the one used.

    Raises
    ------
    InvalidScan
        An invalid volume, a threshold that is not finite, no voxel at or above it.

    Notes
    -----
    The work runs slab by slab (about 1 M voxels each): a first pass counts the voxels per
    slab, a second fills a preallocated float32 array, so the peak memory is the output
    plus small slab temporaries (no full-volume float64 or int64 arrays).

    Examples
    --------
    >>> v = volume_from_array(np.array([[[0, 9], [0, 0]]], np.uint8), spacing_mm=(0.5, 1, 2))
    >>> volume_to_cloud(v, threshold=5).points_mm
    array([[0.5, 0. , 0. ]], dtype=float32)
    """
    data = _checked_data(volume)
    if weighting not in ("unit", "intensity"):
        raise InvalidScan(f"weighting must be 'unit' or 'intensity', got {weighting!r}")
    if threshold is None:
        above = HU_SOFT_TISSUE_FLOOR if volume.units == "HU" else None
        t = otsu_threshold(data, above=above)
    else:
        t = float(threshold)
        if not math.isfinite(t):
            raise InvalidScan(f"threshold must be finite, got {threshold!r}")
    if weighting == "intensity" and t <= 0:
        raise InvalidScan(f"intensity weighting needs a threshold > 0, got {t:g}")
    nz, ny, nx = data.shape
    step = max(1, _SLAB_VOXELS // (ny * nx))
    starts = range(0, nz, step)
    counts = [int(np.count_nonzero(_at_or_above(data[z0 : z0 + step], t))) for z0 in starts]
    n = sum(counts)
    if n == 0:
        raise InvalidScan(
            f"no voxel at or above the threshold {t:g} (the volume's maximum is "
            f"{float(data.max()):g})"
        )
    points = np.empty((n, 3), dtype=np.float32)
    weights = np.empty(n, dtype=np.float32) if weighting == "intensity" else None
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
        if weights is not None:
            np.divide(slab[mask], t, out=tmp)
            weights[seg] = tmp
        pos += count
    return PointCloud(
        points_mm=points, weights=weights, point_volume_mm3=volume.voxel_volume_mm3, threshold=t
    )
