"""The scan's data types and the validation every reader shares.

Arrays are indexed ``(z, y, x)`` (slice first); spacing and origin are given as ``(x, y, z)``
in mm, and voxel ``(k, j, i)`` has its centre at ``origin + (i*sx, j*sy, k*sz)`` in the image
frame. An explicit ``spacing_mm`` / ``origin_mm`` from the caller always wins over what the
file says (so a wrong header can be corrected); a volume whose spacing is known from neither is
refused (never guessed).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from services.errors import InvalidScan

if TYPE_CHECKING:
    from services.scan.threshold import Calibration

#: Largest volume accepted, in voxels (a 2e9-voxel uint8 volume is already 2 GB).
MAX_VOXELS = 2_000_000_000


#: Voxels handled per slab in the volume -> cloud loops (bounds the temporaries).
_SLAB_VOXELS = 1 << 20


#: Most a compressed scan (zip member, .npz, .nii.gz, compressed TIFF or DICOM pixel data) may
#: unpack to per stored byte, once it unpacks to more than ``_EXPANSION_FLOOR_BYTES``; checked on
#: the sizes the file declares, before inflating. Decompression bombs reach 1000:1, CT and
#: Micro-CT data rarely 20:1.
MAX_EXPANSION = 200


_EXPANSION_FLOOR_BYTES = 256 * 2**20


#: Where a volume's ``patient_T_image`` came from: the DICOM geometry, the NIfTI sform/qform, or
#: nowhere (identity assumed: TIFF, NumPy, point clouds, files without orientation).
FrameSource = Literal["dicom", "nifti", "assumed"]
SpacingLike = float | Sequence[float] | np.ndarray


PathLike = str | os.PathLike[str]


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
    patient_T_image : ndarray, shape (4, 4)
        Maps image-frame points (mm, homogeneous) to the patient frame, LPS in mm (the DICOM
        convention): ``p_lps = patient_T_image @ [x, y, z, 1]``. Identity when unknown.
    frame_source : {"dicom", "nifti", "assumed"}
        Where ``patient_T_image`` came from; ``"assumed"``: the file says nothing of the
        patient's orientation and the image frame is taken as LPS.
    warnings : tuple of str
        Plain sentences about what was read but may surprise (a single slice, a header that
        disagrees with itself).
    """

    data: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    units: Literal["raw", "HU"] = "raw"
    patient_T_image: np.ndarray = field(default_factory=lambda: np.eye(4))
    frame_source: FrameSource = "assumed"
    warnings: tuple[str, ...] = ()

    @property
    def voxel_volume_mm3(self) -> float:
        sx, sy, sz = self.spacing_mm
        return float(sx * sy * sz)

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(nz, ny, nx)``."""
        nz, ny, nx = self.data.shape
        return (int(nz), int(ny), int(nx))

    def extent_mm(self) -> tuple[float, float, float]:
        """Distance between the first and last voxel centres along ``(x, y, z)``, in mm."""
        nz, ny, nx = self.shape
        sx, sy, sz = self.spacing_mm
        return ((nx - 1) * sx, (ny - 1) * sy, (nz - 1) * sz)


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
    calibration : Calibration or None
        How grey values became bone volume fractions (the weights); None when the weights
        are not fractions (see ``services.scan.threshold.Calibration``).
    spacing_mm : (float, float, float) or None
        Voxel spacing of the scan the cloud was made from (mm), for the step defaults.
    """

    points_mm: np.ndarray
    weights: np.ndarray | None = None
    point_volume_mm3: float | None = None
    threshold: float | None = None
    calibration: Calibration | None = None
    spacing_mm: tuple[float, float, float] | None = None

    @property
    def n_points(self) -> int:
        return int(self.points_mm.shape[0])

    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds ``(min_xyz, max_xyz)``; raises InvalidScan on an empty cloud."""
        if self.n_points == 0:
            raise InvalidScan("the point cloud is empty")
        return self.points_mm.min(axis=0), self.points_mm.max(axis=0)


def _as_spacing(value: object, *, what: str = "spacing_mm") -> tuple[float, float, float]:
    """One positive finite number (isotropic) or three ``(sx, sy, sz)``, in mm."""
    if isinstance(value, bool | str | bytes):
        raise InvalidScan(f"{what} must be a number or three numbers (x, y, z), got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(
            f"{what} must be a number or three numbers (x, y, z), got {value!r}"
        ) from exc
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,):
        raise InvalidScan(f"{what} must be a number or three numbers (x, y, z), got {arr.size}")
    if not np.isfinite(arr).all():
        raise InvalidScan(f"{what} must be finite, got {tuple(arr.tolist())}")
    if (arr <= 0).any():
        raise InvalidScan(f"{what} must be > 0 along x, y and z, got {tuple(arr.tolist())}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _as_origin(value: object, *, what: str = "origin_mm") -> tuple[float, float, float]:
    """Three finite numbers ``(x, y, z)`` in mm."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(f"{what} must be three numbers (x, y, z), got {value!r}") from exc
    if arr.shape != (3,) or isinstance(value, bool | str | bytes):
        raise InvalidScan(f"{what} must be three numbers (x, y, z), got {value!r}")
    if not np.isfinite(arr).all():
        raise InvalidScan(f"{what} must be finite, got {tuple(arr.tolist())}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _check_voxel_count(shape: Sequence[int], what: str) -> None:
    n = math.prod(int(s) for s in shape)
    if n > MAX_VOXELS:
        raise InvalidScan(
            f"{what} has {n:.3g} voxels (shape {tuple(shape)}); at most {MAX_VOXELS:.3g} "
            "are accepted: crop or downsample it first"
        )


def _check_expansion(unpacked_bytes: int, stored_bytes: int, what: str) -> None:
    """Refuse a decompression bomb by its declared sizes (see :data:`MAX_EXPANSION`)."""
    if unpacked_bytes <= _EXPANSION_FLOOR_BYTES:
        return
    ratio = unpacked_bytes / max(stored_bytes, 1)
    if ratio > MAX_EXPANSION:
        raise InvalidScan(
            f"{what} would unpack {stored_bytes / 2**20:.3g} MiB into "
            f"{unpacked_bytes / 2**30:.3g} GiB ({ratio:.0f}:1); more than {MAX_EXPANSION}:1 is "
            "refused as a decompression bomb"
        )


def _numeric_data(data: np.ndarray, what: str) -> np.ndarray:
    """The array with a native-order numeric dtype (bool -> uint8, float16 -> float32)."""
    kind = data.dtype.kind
    if kind == "b":
        return data.view(np.uint8)
    if kind not in "iuf":
        raise InvalidScan(
            f"{what} has a non-numeric dtype {data.dtype} (expected integers or floats)"
        )
    if data.dtype == np.float16:
        return data.astype(np.float32)
    if not data.dtype.isnative:
        return data.astype(data.dtype.newbyteorder("="))
    return data


def _flat_chunks(data: np.ndarray) -> Iterator[np.ndarray]:
    flat = data.reshape(-1)
    for start in range(0, flat.size, _SLAB_VOXELS):
        yield flat[start : start + _SLAB_VOXELS]


def _check_finite(data: np.ndarray, what: str) -> None:
    if data.dtype.kind != "f":
        return
    for chunk in _flat_chunks(data):
        if not np.isfinite(chunk).all():
            raise InvalidScan(f"{what} contains NaN or infinite values")


def volume_from_array(
    data: np.ndarray,
    *,
    spacing_mm: SpacingLike,
    origin_mm: Sequence[float] = (0.0, 0.0, 0.0),
    units: Literal["raw", "HU"] = "raw",
    patient_T_image: np.ndarray | None = None,
    frame_source: FrameSource = "assumed",
    warnings: Sequence[str] = (),
) -> Volume:
    """A validated :class:`Volume` from an array.

    Parameters
    ----------
    data : ndarray, shape (nz, ny, nx) or (ny, nx)
        Intensities, integer or float (bool becomes uint8, float16 float32). A 2-D array is
        one slice.
    spacing_mm : float or 3 floats
        Voxel size in mm, isotropic or ``(sx, sy, sz)``; each finite and > 0.
    origin_mm : 3 floats
        Centre of voxel (0, 0, 0) in mm, ``(x, y, z)``.
    units : {"raw", "HU"}
    patient_T_image : ndarray, shape (4, 4), optional
        Image frame -> patient LPS (mm); default identity (see :class:`Volume`).
    frame_source : {"dicom", "nifti", "assumed"}
    warnings : sequence of str

    Returns
    -------
    Volume
        With C-contiguous native-order data (copied only when needed).

    Raises
    ------
    InvalidScan
        1-D or 4-D data, an empty axis, more than :data:`MAX_VOXELS` voxels, a non-numeric
        dtype, NaN or infinite values, spacing <= 0 or not finite.

    Examples
    --------
    >>> v = volume_from_array(np.zeros((2, 3, 4), np.uint8), spacing_mm=0.5)
    >>> v.shape, v.spacing_mm
    ((2, 3, 4), (0.5, 0.5, 0.5))
    """
    spacing = _as_spacing(spacing_mm)
    origin = _as_origin(origin_mm)
    if units not in ("raw", "HU"):
        raise InvalidScan(f"units must be 'raw' or 'HU', got {units!r}")
    arr = np.asarray(data)
    if arr.ndim == 2 and arr.shape[1] in (3, 4) and arr.shape[0] > 64:
        raise InvalidScan(
            f"a 2-D array of shape {arr.shape} is a list of {arr.shape[0]} points (x, y, z), "
            "not an image slice: give a point cloud as .ply or .pcd (with its "
            "point_volume_mm3), a volume as a 3-D (z, y, x) array"
        )
    if arr.ndim == 2:
        arr = arr[np.newaxis]
    if arr.ndim != 3:
        raise InvalidScan(
            f"a volume must be 2-D (one slice) or 3-D (z, y, x), got {arr.ndim}-D shape {arr.shape}"
        )
    if 0 in arr.shape:
        raise InvalidScan(f"the volume is empty (shape {arr.shape})")
    _check_voxel_count(arr.shape, "the volume")
    arr = np.ascontiguousarray(_numeric_data(arr, "the volume"))
    _check_finite(arr, "the volume")
    if frame_source not in ("dicom", "nifti", "assumed"):
        raise InvalidScan(f"frame_source must be dicom, nifti or assumed, got {frame_source!r}")
    return Volume(
        data=arr,
        spacing_mm=spacing,
        origin_mm=origin,
        units=units,
        patient_T_image=np.eye(4) if patient_T_image is None else as_transform(patient_T_image),
        frame_source=frame_source,
        warnings=tuple(str(w) for w in warnings),
    )


def as_transform(value: object, *, what: str = "patient_T_image") -> np.ndarray:
    """A validated 4x4 affine (finite, last row 0 0 0 1, invertible 3x3), float64 copy."""
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(f"{what} must be a 4x4 matrix of numbers") from exc
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InvalidScan(f"{what} must be a 4x4 matrix of finite numbers, got shape {m.shape}")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise InvalidScan(f"{what}: last row must be 0 0 0 1, got {m[3].tolist()}")
    if abs(float(np.linalg.det(m[:3, :3]))) < 1e-9:
        raise InvalidScan(f"{what}: the 3x3 part is singular")
    return m


def patient_transform(
    directions_lps: np.ndarray, corner_lps_mm: np.ndarray, origin_mm: Sequence[float]
) -> np.ndarray:
    """``patient_T_image`` from the axes' directions and voxel (0, 0, 0)'s patient position.

    The image point ``origin_mm`` (voxel (0, 0, 0)'s centre) maps to ``corner_lps_mm`` and a
    step along image axis ``a`` moves along column ``a`` of ``directions_lps``:
    ``p = corner + D (x - origin)``.
    """
    d = np.asarray(directions_lps, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = d
    m[:3, 3] = np.asarray(corner_lps_mm, dtype=np.float64) - d @ np.asarray(origin_mm, float)
    return m
