"""Micro-CT volume -> point cloud (spec section 2).

Loaders for DICOM series (folder or zip), TIFF (multi-page or a folder/zip of slices), NumPy
``.npy``/``.npz``, NIfTI and ready point clouds (``.ply``/``.pcd``). Arrays are indexed
``(z, y, x)`` (slice first); spacing and origin are given as ``(x, y, z)`` in mm, and voxel
``(k, j, i)`` has its centre at ``origin + (i*sx, j*sy, k*sz)`` in the image frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.errors import InvalidScan

__all__ = ["InvalidScan", "PointCloud", "Volume"]


@dataclass(frozen=True)
class Volume:
    """A scalar volume in the image frame.

    Attributes
    ----------
    data : ndarray, shape (nz, ny, nx)
        Intensities (raw units, or Hounsfield units when ``units == "HU"``).
    spacing_mm : tuple of 3 floats
        Voxel size ``(sx, sy, sz)`` in mm, all > 0.
    origin_mm : tuple of 3 floats
        Centre of voxel (0, 0, 0) in mm, ``(x, y, z)``.
    units : {"raw", "HU"}
    """

    data: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    units: Literal["raw", "HU"] = "raw"

    @property
    def voxel_volume_mm3(self) -> float:
        sx, sy, sz = self.spacing_mm
        return float(sx * sy * sz)


@dataclass(frozen=True)
class PointCloud:
    """Bone points in the image frame.

    Attributes
    ----------
    points_mm : ndarray, shape (N, 3), float32
        ``(x, y, z)`` in mm, image frame.
    weights : ndarray, shape (N,), float32, or None
        Per-point weight (None means 1 for every point).
    point_volume_mm3 : float or None
        The volume one point stands for (the voxel volume for a reconstructed scan), needed
        for the resolution-independent ``K_area`` of spec section 5. None when unknown.
    threshold : float or None
        The intensity threshold the cloud was reconstructed with (None for a ready cloud).
    """

    points_mm: np.ndarray
    weights: np.ndarray | None = None
    point_volume_mm3: float | None = None
    threshold: float | None = None

    @property
    def n_points(self) -> int:
        return int(self.points_mm.shape[0])

    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds ``(min_xyz, max_xyz)``; raises InvalidScan on an empty cloud."""
        if self.n_points == 0:
            raise InvalidScan("the point cloud is empty")
        return self.points_mm.min(axis=0), self.points_mm.max(axis=0)
