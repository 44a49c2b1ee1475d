"""Micro-CT/CT scan -> Volume -> point cloud (spec section 2).

Loaders for DICOM series (folder or zip), TIFF (multi-page or a folder/zip of slices), NumPy
``.npy``/``.npz``, NIfTI and ready point clouds (``.ply``/``.pcd``), dispatched by the reader
registry of :mod:`services.scan.readers`. Arrays are indexed ``(z, y, x)`` (slice first);
spacing and origin are given as ``(x, y, z)`` in mm, and voxel ``(k, j, i)`` has its centre at
``origin + (i*sx, j*sy, k*sz)`` in the image frame.

========================  ==================================================================
module                    owns
========================  ==================================================================
``volume``                Volume, PointCloud, ``volume_from_array`` and shared validation
``sources``               files, folders and zip members; decompression-bomb checks
``readers``               the reader registry, ``load_volume``, ``load_scan``
``dicom``                 DICOM series: ordering, spacing, rescale
``tiff``                  multi-page TIFF and TIFF slices, ImageJ spacing
``numpy_io``              ``.npy`` / ``.npz`` without unpickling
``nifti``                 NIfTI via nibabel
``cloud_io``              ``.ply`` / ``.pcd`` read and write
``threshold``             Otsu's threshold, the bone fraction calibration
``reconstruct``           ``volume_to_cloud``
========================  ==================================================================
"""

from services.errors import InvalidScan
from services.scan.cloud_io import load_point_cloud, write_point_cloud
from services.scan.dicom import SLICE_SPACING_RTOL
from services.scan.readers import READERS, Reader, load_scan, load_volume, reader_for
from services.scan.reconstruct import HU_SOFT_TISSUE_FLOOR, Weighting, volume_to_cloud
from services.scan.sources import check_zip_listing
from services.scan.threshold import (
    HU_BONE_FRACTION_0,
    HU_BONE_FRACTION_1,
    MIN_BONE_FRACTION,
    Calibration,
    otsu_threshold,
    two_phase_calibration,
)
from services.scan.volume import (
    MAX_EXPANSION,
    MAX_VOXELS,
    PathLike,
    PointCloud,
    SpacingLike,
    Volume,
    volume_from_array,
)

__all__ = [
    "HU_BONE_FRACTION_0",
    "HU_BONE_FRACTION_1",
    "HU_SOFT_TISSUE_FLOOR",
    "MIN_BONE_FRACTION",
    "Calibration",
    "MAX_EXPANSION",
    "MAX_VOXELS",
    "READERS",
    "SLICE_SPACING_RTOL",
    "InvalidScan",
    "PathLike",
    "PointCloud",
    "Reader",
    "SpacingLike",
    "Volume",
    "Weighting",
    "check_zip_listing",
    "load_point_cloud",
    "load_scan",
    "load_volume",
    "otsu_threshold",
    "reader_for",
    "two_phase_calibration",
    "volume_from_array",
    "volume_to_cloud",
    "write_point_cloud",
]
