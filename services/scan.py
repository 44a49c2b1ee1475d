"""Micro-CT volume -> point cloud (spec section 2).

Loaders for DICOM series (folder or zip), TIFF (multi-page or a folder/zip of slices), NumPy
``.npy``/``.npz``, NIfTI and ready point clouds (``.ply``/``.pcd``). Arrays are indexed
``(z, y, x)`` (slice first); spacing and origin are given as ``(x, y, z)`` in mm, and voxel
``(k, j, i)`` has its centre at ``origin + (i*sx, j*sy, k*sz)`` in the image frame.

Choices the spec leaves open, fixed here:

- An explicit ``spacing_mm`` / ``origin_mm`` from the caller always wins over what the file says
  (so a wrong header can be corrected); the file's value is used otherwise; a volume whose
  spacing is known from neither is refused (never guessed).
- DICOM: slices are ordered by ``ImagePositionPatient`` projected on the slice normal
  ``n = row x column`` of ``ImageOrientationPatient`` (falling back to ``InstanceNumber`` when
  positions are missing); ``sz`` is the mean gap between those positions (never
  ``SliceThickness``, which may differ from the gap), and gaps that differ by more than
  ``SLICE_SPACING_RTOL`` are refused. The image frame has its axes along the row direction,
  the column direction and ``n`` (the patient frame itself for an axial series), and the
  origin is the first slice's ``ImagePositionPatient`` in that frame. Rescale slope and
  intercept are applied; CT gives units ``"HU"``.
- TIFF: a folder or zip of slices is stacked in natural file-name order (``img2`` before
  ``img10``). When the caller gives no spacing, the ImageJ tags are used if they carry a
  length unit (``XResolution``/``YResolution`` for x, y and ``spacing`` for z, with ``unit``
  ``mm``, ``micron``/``um``, ``nm``, ``cm`` or ``m``); without a unit they are ignored (a bare
  ``spacing`` is often a resampling factor, not a size).
- NIfTI: nibabel indexes ``(x, y, z)``; the array is transposed to ``(z, y, x)``. Spacing is
  the header's ``pixdim`` (an ``unknown`` spatial unit is read as mm, as most tools do); the
  image frame has its axes along the affine's columns, so a header whose affine has a negative
  determinant (radiological storage) gives an image frame mirrored with respect to the
  scanner's.
- Zip archives are read member by member in memory, never extracted; members with absolute
  or ``..`` paths make the whole archive refused.
"""

from __future__ import annotations

import io
import math
import os
import re
import tokenize
import warnings
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any, Literal

import numpy as np

from services.errors import InvalidScan

__all__ = [
    "HU_SOFT_TISSUE_FLOOR",
    "MAX_EXPANSION",
    "MAX_VOXELS",
    "SLICE_SPACING_RTOL",
    "InvalidScan",
    "PointCloud",
    "Volume",
    "load_point_cloud",
    "load_scan",
    "load_volume",
    "otsu_threshold",
    "volume_from_array",
    "volume_to_cloud",
    "write_point_cloud",
]

#: Largest volume accepted, in voxels (a 2e9-voxel uint8 volume is already 2 GB).
MAX_VOXELS = 2_000_000_000
#: For a volume in HU, the default Otsu threshold is computed over voxels above this value
#: only, so that it separates bone from soft tissue rather than soft tissue from air.
HU_SOFT_TISSUE_FLOOR = -200.0
#: Largest relative difference between DICOM slice gaps before a series is refused.
SLICE_SPACING_RTOL = 0.01
_SLICE_SPACING_ATOL_MM = 1e-3
#: Voxels handled per slab in the volume -> cloud loops (bounds the temporaries).
_SLAB_VOXELS = 1 << 20
#: Largest total uncompressed size of a zip of slices (guards against zip bombs).
_MAX_ZIP_BYTES = 16 * 2**30
#: Most a compressed scan (zip member, .npz, .nii.gz, compressed TIFF or DICOM pixel data) may
#: unpack to per stored byte, once it unpacks to more than ``_EXPANSION_FLOOR_BYTES``; checked on
#: the sizes the file declares, before inflating. Decompression bombs reach 1000:1, CT and
#: Micro-CT data rarely 20:1.
MAX_EXPANSION = 200
_EXPANSION_FLOOR_BYTES = 256 * 2**20
#: Integer histograms use one bin per value up to this span, then equal-width groups.
_MAX_INT_SPAN = 1 << 20

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_TIFF_SUFFIXES = (".tif", ".tiff")
_CLOUD_SUFFIXES = (".ply", ".pcd")
_IGNORED_SUFFIXES = frozenset(
    {".txt", ".md", ".json", ".xml", ".csv", ".log", ".ini", ".htm", ".html", ".pdf", ".db"}
)
_LENGTH_UNITS_MM = {
    "mm": 1.0,
    "millimeter": 1.0,
    "millimetre": 1.0,
    "micron": 1e-3,
    "microns": 1e-3,
    "um": 1e-3,
    "µm": 1e-3,
    "μm": 1e-3,
    "nm": 1e-6,
    "cm": 10.0,
    "m": 1000.0,
    "meter": 1000.0,
    "metre": 1000.0,
}
_NIFTI_UNITS_MM = {"mm": 1.0, "unknown": 1.0, "micron": 1e-3, "meter": 1000.0}

Weighting = Literal["unit", "intensity"]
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
    """

    data: np.ndarray
    spacing_mm: tuple[float, float, float]
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    units: Literal["raw", "HU"] = "raw"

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


# --------------------------------------------------------------------------------------------
# Validation shared by every loader
# --------------------------------------------------------------------------------------------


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
    return Volume(data=arr, spacing_mm=spacing, origin_mm=origin, units=units)


# --------------------------------------------------------------------------------------------
# Sources: a file, a folder of files or a zip of files
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Member:
    """One file of a folder or zip: a display name and a way to open it (binary, readable)."""

    name: str
    open: Callable[[], IO[bytes]]


@dataclass(frozen=True)
class _Loaded:
    """What a reader found in a file (spacing/origin None when the file does not say)."""

    data: np.ndarray
    spacing_mm: tuple[float, float, float] | None = None
    origin_mm: tuple[float, float, float] | None = None
    units: Literal["raw", "HU"] = "raw"


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _ignored(name: str) -> bool:
    parts = PurePosixPath(name).parts
    base = parts[-1] if parts else name
    return (
        base.startswith(".")
        or "__MACOSX" in parts
        or base.upper() == "DICOMDIR"
        or PurePosixPath(base).suffix.lower() in _IGNORED_SUFFIXES
    )


def _is_tiff_name(name: str) -> bool:
    return name.lower().endswith(_TIFF_SUFFIXES)


def _file_opener(path: Path) -> Callable[[], IO[bytes]]:
    def open_file() -> IO[bytes]:
        return path.open("rb")

    return open_file


def _folder_members(folder: Path) -> list[_Member]:
    files = [p for p in folder.rglob("*") if p.is_file()]
    return [_Member(name=p.relative_to(folder).as_posix(), open=_file_opener(p)) for p in files]


def _unsafe_member_name(name: str) -> bool:
    norm = name.replace("\\", "/")
    return (
        norm.startswith("/")
        or re.match(r"^[A-Za-z]:", norm) is not None
        or ".." in PurePosixPath(norm).parts
    )


def _zip_members(zf: zipfile.ZipFile, what: str) -> list[_Member]:
    infos = zf.infolist()
    for info in infos:
        if _unsafe_member_name(info.filename):
            raise InvalidScan(
                f"{what} has a member with an unsafe path {info.filename!r} (absolute or with "
                "'..'); refused"
            )
    files = [i for i in infos if not i.is_dir()]
    total = sum(i.file_size for i in files)
    if total > _MAX_ZIP_BYTES:
        raise InvalidScan(f"{what} unpacks to {total / 2**30:.1f} GiB; at most 16 GiB accepted")
    _check_expansion(total, sum(i.compress_size for i in files), what)
    for i in files:
        _check_expansion(i.file_size, i.compress_size, f"{what}: member {i.filename!r}")

    def opener(info: zipfile.ZipInfo) -> Callable[[], IO[bytes]]:
        def read() -> IO[bytes]:
            try:
                # In chunks: one zf.read() inflates up to 2 GiB in a single call before it
                # cuts the data to the member's declared size, whatever the header says.
                buf = io.BytesIO()
                with zf.open(info) as fh:
                    while chunk := fh.read(1 << 20):
                        buf.write(chunk)
                buf.seek(0)
                return buf
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
                raise InvalidScan(
                    f"{what}: member {info.filename!r} is truncated or corrupt ({exc})"
                ) from exc
            except (NotImplementedError, RuntimeError) as exc:
                raise InvalidScan(
                    f"{what}: member {info.filename!r} cannot be read ({exc})"
                ) from exc

        return read

    return [_Member(name=i.filename, open=opener(i)) for i in files]


def _load_members(members: list[_Member], what: str) -> _Loaded:
    """A folder or zip: TIFF slices when every image file is a TIFF, else a DICOM series."""
    members = [m for m in members if not _ignored(m.name)]
    if not members:
        raise InvalidScan(f"{what} is empty (no image files)")
    tiffs = [m for m in members if _is_tiff_name(m.name)]
    if tiffs and len(tiffs) != len(members):
        other = next(m.name for m in members if not _is_tiff_name(m.name))
        raise InvalidScan(f"{what} mixes TIFF slices with other files (e.g. {other!r})")
    members = sorted(members, key=lambda m: _natural_key(m.name))
    if tiffs:
        return _load_tiff_slices(members, what)
    return _load_dicom_series(members, what)


def _read_head(path: Path, n: int = 512) -> bytes:
    with path.open("rb") as fh:
        return fh.read(n)


def _file_kind(path: Path) -> str:
    """'npy', 'npz', 'nifti', 'tiff', 'zip', 'dicom' or 'cloud', by suffix then by content."""
    name = path.name.lower()
    if path.stat().st_size == 0:
        raise InvalidScan(f"{path.name} is an empty file")
    by_suffix = {
        ".npy": "npy",
        ".npz": "npz",
        ".nii": "nifti",
        ".tif": "tiff",
        ".tiff": "tiff",
        ".zip": "zip",
        ".dcm": "dicom",
        ".dicom": "dicom",
        ".ima": "dicom",
        ".ply": "cloud",
        ".pcd": "cloud",
    }
    if name.endswith(".nii.gz"):
        return "nifti"
    suffix = path.suffix.lower()
    if suffix in by_suffix:
        return by_suffix[suffix]
    head = _read_head(path)
    if head.startswith(_NPY_MAGIC):
        return "npy"
    if head.startswith(_TIFF_MAGIC):
        return "tiff"
    if head.startswith(_ZIP_MAGIC):
        try:
            with zipfile.ZipFile(path) as zf:
                names = zf.namelist()
        except zipfile.BadZipFile:
            return "zip"  # refused, with its message, by the zip reader
        return "npz" if names and all(n.endswith(".npy") for n in names) else "zip"
    if head[344:348] == b"n+1\x00":
        return "nifti"
    if head.startswith(b"ply"):
        return "cloud"
    if head[128:132] == b"DICM" or _plausible_raw_dicom(head):
        return "dicom"
    raise InvalidScan(
        f"{path.name}: unrecognised scan format (expected DICOM, TIFF, .npy/.npz, NIfTI, "
        "a zip or folder of slices, or a .ply/.pcd point cloud)"
    )


# --------------------------------------------------------------------------------------------
# DICOM
# --------------------------------------------------------------------------------------------

_DICOM_FIRST_GROUPS = frozenset({0x0000, 0x0002, 0x0004, 0x0008, 0x0010, 0x0018, 0x0020, 0x0028})


def _plausible_raw_dicom(head: bytes) -> bool:
    """A DICOM stream without the 128-byte preamble starts with a low, even tag group."""
    if len(head) < 8:
        return False
    little = int.from_bytes(head[0:2], "little")
    big = int.from_bytes(head[0:2], "big")
    return little in _DICOM_FIRST_GROUPS or big in _DICOM_FIRST_GROUPS


def _read_dicom(member: _Member, *, stop_before_pixels: bool) -> Any:
    import pydicom
    from pydicom.errors import InvalidDicomError
    from pydicom.uid import ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian

    with member.open() as fh:
        head = fh.read(132)
        if len(head) == 0:
            raise InvalidScan(f"DICOM slice {member.name!r} is an empty file")
        fh.seek(0)
        if head[128:132] != b"DICM" and not _plausible_raw_dicom(head):
            raise InvalidScan(f"{member.name!r} is not a DICOM file")
        try:
            # force=True: files without the preamble are common (as in the clinical CT set);
            # pydicom's warnings about odd elements are noise here, the checks below decide.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = pydicom.dcmread(fh, force=True, stop_before_pixels=stop_before_pixels)
        except (InvalidDicomError, ValueError, EOFError, OSError, KeyError, TypeError) as exc:
            raise InvalidScan(f"{member.name!r} is not a readable DICOM file ({exc})") from exc
    if "Rows" not in ds or "Columns" not in ds:
        raise InvalidScan(f"{member.name!r} is not a DICOM image (no Rows/Columns)")
    if "TransferSyntaxUID" not in ds.file_meta:
        implicit, little = ds.original_encoding
        ds.file_meta.TransferSyntaxUID = (
            ImplicitVRLittleEndian
            if implicit
            else (ExplicitVRLittleEndian if little is not False else ExplicitVRBigEndian)
        )
    return ds


def _dicom_floats(ds: Any, keyword: str, n: int, name: str) -> np.ndarray | None:
    if keyword not in ds or ds[keyword].value is None or ds[keyword].value == "":
        return None
    try:
        arr = np.asarray([float(v) for v in ds[keyword].value], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(f"{name!r}: {keyword} is not a list of numbers") from exc
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise InvalidScan(f"{name!r}: {keyword} must hold {n} finite numbers")
    return arr


def _dicom_float(ds: Any, keyword: str, name: str) -> float | None:
    value = ds.get(keyword)
    if value is None or value == "":
        return None
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(f"{name!r}: {keyword} is not a number ({value!r})") from exc
    if not math.isfinite(out):
        raise InvalidScan(f"{name!r}: {keyword} is not finite")
    return out


@dataclass(frozen=True)
class _Slice:
    member: _Member
    rows: int
    cols: int
    position: np.ndarray | None
    orientation: np.ndarray | None
    instance: int | None
    slope: float
    intercept: float


def _dicom_slices(members: list[_Member], what: str) -> tuple[list[_Slice], Any]:
    slices: list[_Slice] = []
    first_ds = None
    series: set[str] = set()
    headers: list[tuple[_Member, Any]] = []
    for m in members:
        ds = _read_dicom(m, stop_before_pixels=True)
        headers.append((m, ds))
        if first_ds is None:
            first_ds = ds
        if int(ds.get("NumberOfFrames", 1) or 1) > 1:
            raise InvalidScan(
                f"{m.name!r} is a multi-frame DICOM; only single-frame slices are supported"
            )
        if int(ds.get("SamplesPerPixel", 1) or 1) != 1:
            raise InvalidScan(f"{m.name!r} is a colour DICOM image; a greyscale scan is needed")
        if "SeriesInstanceUID" in ds:
            series.add(str(ds.SeriesInstanceUID))
        instance = ds.get("InstanceNumber")
        slope = _dicom_float(ds, "RescaleSlope", m.name)
        intercept = _dicom_float(ds, "RescaleIntercept", m.name)
        slices.append(
            _Slice(
                member=m,
                rows=int(ds.Rows),
                cols=int(ds.Columns),
                position=_dicom_floats(ds, "ImagePositionPatient", 3, m.name),
                orientation=_dicom_floats(ds, "ImageOrientationPatient", 6, m.name),
                instance=None if instance in (None, "") else int(instance),
                slope=1.0 if slope is None else slope,
                intercept=0.0 if intercept is None else intercept,
            )
        )
    if len(series) > 1:
        raise InvalidScan(f"{what} holds {len(series)} DICOM series; give one series at a time")
    pixel_spacings = {
        None if (ps := _dicom_floats(ds_ps, "PixelSpacing", 2, m.name)) is None else tuple(ps)
        for m, ds_ps in headers
    }
    if len(pixel_spacings) > 1:
        raise InvalidScan(
            f"{what}: slices with different PixelSpacing {sorted(map(str, pixel_spacings))}"
        )
    sizes = {(s.rows, s.cols) for s in slices}
    if len(sizes) > 1:
        a = slices[0]
        b = next(s for s in slices if (s.rows, s.cols) != (a.rows, a.cols))
        raise InvalidScan(
            f"{what}: slices of different sizes: {a.rows}x{a.cols} ({a.member.name!r}) and "
            f"{b.rows}x{b.cols} ({b.member.name!r})"
        )
    return slices, first_ds


def _order_dicom_slices(
    slices: list[_Slice], what: str
) -> tuple[list[_Slice], float | None, tuple[float, float, float] | None]:
    """Slices in order along the normal, their gap in mm (None if unknown) and the origin."""
    origin: tuple[float, float, float] | None
    if all(s.position is not None and s.orientation is not None for s in slices):
        iops = [s.orientation for s in slices if s.orientation is not None]
        positions = [s.position for s in slices if s.position is not None]
        iop = iops[0]
        for s, other in zip(slices[1:], iops[1:], strict=True):
            if not np.allclose(other, iop, atol=1e-4):
                raise InvalidScan(
                    f"{what}: slices of different orientations ({s.member.name!r}); "
                    "give one series at a time"
                )
        row, col = iop[:3], iop[3:]
        normal = np.cross(row, col)
        norm = float(np.linalg.norm(normal))
        if not norm > 0.5:
            raise InvalidScan(f"{what}: ImageOrientationPatient is degenerate {iop.tolist()}")
        row, col, normal = row / np.linalg.norm(row), col / np.linalg.norm(col), normal / norm
        proj = np.array([float(p @ normal) for p in positions])
        order = np.argsort(proj, kind="stable")
        ordered = [slices[i] for i in order]
        p0 = positions[int(order[0])]
        origin = (float(p0 @ row), float(p0 @ col), float(p0 @ normal))
        if len(ordered) == 1:
            return ordered, None, origin
        gaps = np.diff(proj[order])
        dup = int(np.argmin(gaps))
        if gaps[dup] <= _SLICE_SPACING_ATOL_MM:
            raise InvalidScan(
                f"{what}: two slices at the same position ({ordered[dup].member.name!r} and "
                f"{ordered[dup + 1].member.name!r})"
            )
        gap = float((proj[order][-1] - proj[order][0]) / (len(ordered) - 1))
        worst = float(np.max(np.abs(gaps - gap)))
        if worst > max(_SLICE_SPACING_ATOL_MM, SLICE_SPACING_RTOL * gap):
            raise InvalidScan(
                f"{what}: non-uniform slice spacing (gaps from {gaps.min():.4g} to "
                f"{gaps.max():.4g} mm; missing slices?)"
            )
        return ordered, gap, origin
    if all(s.instance is not None for s in slices):
        ordered = sorted(slices, key=lambda s: s.instance or 0)
        numbers = [s.instance for s in ordered]
        if len(set(numbers)) != len(numbers):
            raise InvalidScan(
                f"{what}: no slice positions and duplicate InstanceNumber; cannot order slices"
            )
        first_position = ordered[0].position
        origin = (
            None
            if first_position is None
            else (float(first_position[0]), float(first_position[1]), float(first_position[2]))
        )
        return ordered, None, origin
    if len(slices) == 1:
        return slices, None, None
    raise InvalidScan(
        f"{what}: slices have neither ImagePositionPatient/ImageOrientationPatient nor "
        "InstanceNumber; cannot order them"
    )


def _dicom_pixels(member: _Member, rows: int, cols: int) -> np.ndarray:
    ds = _read_dicom(member, stop_before_pixels=False)
    if "PixelData" not in ds:
        raise InvalidScan(f"{member.name!r} has no pixel data")
    bits = int(ds.get("BitsAllocated", 16) or 16)
    _check_expansion(
        rows * cols * max(1, bits // 8), len(ds.PixelData), f"{member.name!r}: pixel data"
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.asarray(ds.pixel_array)
    except (ValueError, RuntimeError, NotImplementedError, AttributeError, TypeError) as exc:
        raise InvalidScan(
            f"{member.name!r}: pixel data is truncated or cannot be decoded ({exc})"
        ) from exc
    if arr.shape != (rows, cols):
        raise InvalidScan(f"{member.name!r}: pixel data has shape {arr.shape}, not {rows}x{cols}")
    return arr


def _load_dicom_series(members: list[_Member], what: str) -> _Loaded:
    slices, first = _dicom_slices(members, what)
    ordered, gap, origin = _order_dicom_slices(slices, what)
    rows, cols = ordered[0].rows, ordered[0].cols
    _check_voxel_count((len(ordered), rows, cols), what)
    name = ordered[0].member.name
    pixel = _dicom_floats(first, "PixelSpacing", 2, name)
    if gap is None:
        # No positions to measure the gap: SpacingBetweenSlices, or for a lone slice its
        # thickness, is the best the file offers.
        gap = _dicom_float(first, "SpacingBetweenSlices", name)
        if gap is None and len(ordered) == 1:
            gap = _dicom_float(first, "SliceThickness", name)
    spacing = None
    if pixel is not None and gap is not None:
        # PixelSpacing is (row spacing = along y, column spacing = along x).
        spacing = _as_spacing((pixel[1], pixel[0], gap), what=f"{what}: DICOM spacing")
    units: Literal["raw", "HU"] = "HU" if str(first.get("Modality", "")).upper() == "CT" else "raw"
    slopes = np.array([s.slope for s in ordered])
    intercepts = np.array([s.intercept for s in ordered])
    rescale = bool((slopes != 1).any() or (intercepts != 0).any())
    integral = bool(
        (slopes == np.round(slopes)).all() and (intercepts == np.round(intercepts)).all()
    )
    first_arr = _dicom_pixels(ordered[0].member, rows, cols)
    dtype = first_arr.dtype if not rescale else (np.int32 if integral else np.float32)
    out = np.empty((len(ordered), rows, cols), dtype=dtype)
    for k, s in enumerate(ordered):
        arr = first_arr if k == 0 else _dicom_pixels(s.member, rows, cols)
        if not rescale:
            out[k] = arr
        elif integral:
            out[k] = arr.astype(np.int32) * int(s.slope) + int(s.intercept)
        else:
            out[k] = arr.astype(np.float32) * np.float32(s.slope) + np.float32(s.intercept)
    if out.dtype == np.int32:
        info = np.iinfo(np.int16)
        if out.min() >= info.min and out.max() <= info.max:
            out = out.astype(np.int16)
    return _Loaded(out, spacing, origin, units)


# --------------------------------------------------------------------------------------------
# TIFF
# --------------------------------------------------------------------------------------------


def _imagej_spacing(tif: Any) -> tuple[float, float, float] | None:
    """``(sx, sy, sz)`` in mm from ImageJ tags, only when they name a length unit."""
    meta = tif.imagej_metadata
    if not meta:
        return None
    unit = str(meta.get("unit", "")).strip().replace("\\u00B5", "µ").replace("\\u00b5", "µ")
    scale = _LENGTH_UNITS_MM.get(unit.lower())
    if scale is None:
        return None
    page = tif.pages[0]
    sizes = []
    for tag in ("XResolution", "YResolution"):
        t = page.tags.get(tag)
        if t is None:
            return None
        num, den = t.value
        if not num:
            return None
        sizes.append(den / num)
    z = meta.get("spacing")
    if z is None:
        return None
    try:
        return _as_spacing((sizes[0] * scale, sizes[1] * scale, float(z) * scale))
    except (InvalidScan, TypeError, ValueError):
        return None


def _read_tiff(member: _Member) -> tuple[np.ndarray, tuple[float, float, float] | None]:
    """A 2-D or 3-D greyscale array from one TIFF file, and its ImageJ spacing if any."""
    import tifffile

    with member.open() as fh:
        head = fh.read(4)
        if len(head) == 0:
            raise InvalidScan(f"TIFF {member.name!r} is an empty file")
        if head not in _TIFF_MAGIC:
            raise InvalidScan(f"{member.name!r} is not a TIFF file")
        fh.seek(0)
        try:
            with tifffile.TiffFile(fh) as tif:
                if len(tif.pages) == 0 or len(tif.series) == 0:
                    raise InvalidScan(f"TIFF {member.name!r} holds no image (corrupt?)")
                if len(tif.series) > 1:
                    shapes = [s.shape for s in tif.series[:3]]
                    raise InvalidScan(
                        f"TIFF {member.name!r} holds {len(tif.series)} images of different "
                        f"sizes ({shapes}...); pages must all have one size"
                    )
                series = tif.series[0]
                axes, shape = series.axes, series.shape
                if "S" in axes and shape[axes.index("S")] > 1:
                    raise InvalidScan(
                        f"TIFF {member.name!r} is a colour image (axes {axes}); a greyscale "
                        "scan is needed"
                    )
                _check_voxel_count(shape, f"TIFF {member.name!r}")
                _check_expansion(
                    math.prod(shape) * np.dtype(series.dtype).itemsize,
                    fh.seek(0, io.SEEK_END),
                    f"TIFF {member.name!r}",
                )
                data = np.asarray(series.asarray())
                spacing = _imagej_spacing(tif)
        except InvalidScan:
            raise
        except (
            tifffile.TiffFileError,
            ValueError,
            IndexError,
            KeyError,
            OSError,
            EOFError,
            TypeError,
        ) as exc:
            raise InvalidScan(f"TIFF {member.name!r} is truncated or corrupt ({exc})") from exc
    if len(axes) == data.ndim:  # drop singleton axes other than Y and X (samples, time...)
        data = data.reshape(
            [n for a, n in zip(axes, data.shape, strict=True) if n != 1 or a in "YX"]
        )
    if data.ndim > 3:
        raise InvalidScan(f"TIFF {member.name!r} has {data.ndim} dimensions (axes {axes})")
    return data, spacing


def _load_tiff_slices(members: list[_Member], what: str) -> _Loaded:
    if len(members) == 1:
        data, spacing = _read_tiff(members[0])
        return _Loaded(data, spacing)
    first = members[0]
    out: np.ndarray | None = None
    spacing = None
    for k, m in enumerate(members):
        arr, sp = _read_tiff(m)
        if arr.ndim != 2:
            raise InvalidScan(
                f"{what}: {m.name!r} holds {arr.shape[0]} pages; a folder of slices needs one "
                "image per file"
            )
        if out is None:
            _check_voxel_count((len(members), *arr.shape), what)
            out = np.empty((len(members), *arr.shape), dtype=arr.dtype)
            spacing = sp
        if arr.shape != out.shape[1:]:
            raise InvalidScan(
                f"{what}: slices of different sizes: {out.shape[1]}x{out.shape[2]} "
                f"({first.name!r}) and {arr.shape[0]}x{arr.shape[1]} ({m.name!r})"
            )
        elif arr.dtype != out.dtype:
            raise InvalidScan(
                f"{what}: slices of different types: {out.dtype} ({first.name!r}) and "
                f"{arr.dtype} ({m.name!r})"
            )
        out[k] = arr
    if out is None:
        raise InvalidScan(f"{what} is empty (no image files)")
    return _Loaded(out, spacing)


# --------------------------------------------------------------------------------------------
# NumPy
# --------------------------------------------------------------------------------------------


def _npy_header(fh: IO[bytes], name: str) -> tuple[tuple[int, ...], np.dtype[Any], int]:
    """Shape, dtype and data offset of a .npy stream, read without loading (or unpickling)."""
    magic = fh.read(6)
    if magic != _NPY_MAGIC:
        raise InvalidScan(f"{name} is not a .npy file")
    fh.seek(0)
    try:
        version = np.lib.format.read_magic(fh)
        # A header is parsed with ast.literal_eval (SyntaxError, RecursionError) and, for an
        # old one, numpy's tokenizer (TokenError) with a UserWarning.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise InvalidScan(
                    f"{name}: .npy format version {version} (structured) not supported"
                )
    except (
        ValueError,
        SyntaxError,
        RecursionError,
        tokenize.TokenError,
        EOFError,
        OSError,
    ) as exc:
        raise InvalidScan(f"{name} has a truncated or corrupt .npy header ({exc})") from exc
    if dtype.hasobject:
        raise InvalidScan(
            f"{name} holds Python objects (a pickled array); refused, save a numeric array"
        )
    if dtype.kind not in "biuf":
        raise InvalidScan(f"{name} has a non-numeric dtype {dtype} (expected integers or floats)")
    return tuple(int(s) for s in shape), dtype, fh.tell()


def _load_npy(path: Path) -> _Loaded:
    with path.open("rb") as fh:
        shape, dtype, offset = _npy_header(fh, path.name)
    _check_voxel_count(shape, path.name)
    expected = offset + math.prod(shape) * dtype.itemsize
    if path.stat().st_size < expected:
        raise InvalidScan(
            f"{path.name} is truncated ({path.stat().st_size} bytes, {expected} expected)"
        )
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:
        raise InvalidScan(f"{path.name} cannot be read as .npy ({exc})") from exc
    return _Loaded(np.asarray(data))


_NPZ_META = ("spacing_mm", "origin_mm", "units")


def _load_npz(path: Path) -> _Loaded:
    what = path.name
    try:
        with zipfile.ZipFile(path) as zf:
            names = [n for n in zf.namelist() if n.endswith(".npy")]
            keys = [n[: -len(".npy")] for n in names]
            arrays = [k for k in keys if k not in _NPZ_META]
            if "volume" in keys:
                key = "volume"
            elif len(arrays) == 1:
                key = arrays[0]
            elif not arrays:
                raise InvalidScan(f"{what} holds no array (expected a 'volume' array)")
            else:
                raise InvalidScan(
                    f"{what} holds several arrays {arrays[:5]}; name the volume 'volume'"
                )
            info = zf.getinfo(f"{key}.npy")
            _check_expansion(info.file_size, info.compress_size, f"{what}: array {key!r}")
            with zf.open(info) as fh:
                shape, _, _ = _npy_header(fh, f"{what}:{key}")
            _check_voxel_count(shape, what)
        with np.load(path, allow_pickle=False) as npz:
            data = np.asarray(npz[key])
            spacing = (
                _as_spacing(npz["spacing_mm"], what=f"{what}: spacing_mm")
                if "spacing_mm" in npz.files
                else None
            )
            origin = (
                _as_origin(npz["origin_mm"], what=f"{what}: origin_mm")
                if "origin_mm" in npz.files
                else None
            )
            units = str(npz["units"][()]) if "units" in npz.files else "raw"
    except InvalidScan:
        raise
    except (zipfile.BadZipFile, zlib.error, ValueError, EOFError, OSError, KeyError) as exc:
        raise InvalidScan(f"{what} is truncated or not a valid .npz ({exc})") from exc
    if units not in ("raw", "HU"):
        raise InvalidScan(f"{what}: units must be 'raw' or 'HU', got {units!r}")
    return _Loaded(data, spacing, origin, units)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# NIfTI
# --------------------------------------------------------------------------------------------


def _short_floats(values: np.ndarray) -> np.ndarray:
    """Header values stored as float32, as their shortest decimal (0.034, not 0.0340000018)."""
    return np.array([float(str(np.float32(v))) for v in values], dtype=np.float64)


def _load_nifti(path: Path) -> _Loaded:
    import nibabel as nib

    what = path.name
    try:
        img: Any = nib.load(str(path), mmap=False)
        shape = tuple(int(s) for s in img.shape)
        while len(shape) > 3 and shape[-1] == 1:
            shape = shape[:-1]
        if len(shape) > 3:
            raise InvalidScan(f"{what} is {len(shape)}-D (shape {shape}); a 3-D volume is needed")
        _check_voxel_count(shape, what)
        _check_expansion(
            math.prod(shape) * np.dtype(img.get_data_dtype()).itemsize,
            path.stat().st_size,
            what,
        )
        data = np.asanyarray(img.dataobj).reshape(shape)
        header = img.header
        pixdim = np.abs(np.asarray(header["pixdim"][1:4], dtype=np.float64))
        unit = str(header.get_xyzt_units()[0])
        affine = np.asarray(img.affine, dtype=np.float64)
    except InvalidScan:
        raise
    except (nib.filebasedimages.ImageFileError, ValueError, EOFError, OSError, zlib.error) as exc:
        reason = str(exc).replace(str(path), what)  # nibabel names the full path
        raise InvalidScan(f"{what} is not a readable NIfTI file ({reason})") from exc
    scale = _NIFTI_UNITS_MM.get(unit)
    spacing = None
    if scale is not None and np.isfinite(pixdim).all() and (pixdim > 0).all():
        spacing = _as_spacing(_short_floats(pixdim) * scale, what=f"{what}: pixdim")
    # Image frame axes along the affine's columns (the voxel i, j, k directions).
    cols = affine[:3, :3]
    norms = np.linalg.norm(cols, axis=0)
    origin = None
    if (norms > 0).all() and np.isfinite(affine).all():
        origin_v = (cols / norms).T @ _short_floats(affine[:3, 3]) * (scale or 1.0)
        origin = (float(origin_v[0]), float(origin_v[1]), float(origin_v[2]))
    # nibabel indexes (x, y, z); the project indexes (z, y, x).
    data = np.ascontiguousarray(data.T)
    return _Loaded(data, spacing, origin)


# --------------------------------------------------------------------------------------------
# Public loaders
# --------------------------------------------------------------------------------------------


def load_volume(
    path: PathLike,
    *,
    spacing_mm: SpacingLike | None = None,
    origin_mm: Sequence[float] | None = None,
) -> Volume:
    """Load a scan volume, dispatching on what ``path`` is.

    Parameters
    ----------
    path : str or path-like
        A folder or ``.zip`` of DICOM slices or of TIFF slices, a multi-page ``.tif``, a
        single DICOM file, ``.npy``, ``.npz`` (array ``volume`` or the only array, optional
        ``spacing_mm``, ``origin_mm`` and ``units`` entries) or NIfTI ``.nii``/``.nii.gz``.
        Files without a known suffix are recognised by content.
    spacing_mm : float or 3 floats, optional
        Voxel size in mm, isotropic or ``(sx, sy, sz)``. Overrides the file's; needed when the
        file has none (plain TIFF, ``.npy``).
    origin_mm : 3 floats, optional
        Centre of voxel (0, 0, 0), ``(x, y, z)`` in mm. Overrides the file's; default the
        file's or ``(0, 0, 0)``.

    Returns
    -------
    Volume
        ``data`` of shape (nz, ny, nx); ``units`` "HU" for a CT DICOM series.

    Raises
    ------
    InvalidScan
        A nonexistent path, an empty, truncated or unrecognised file, slices of different
        sizes or uneven spacing, unsafe or empty zips, pickled or non-numeric arrays, NaN,
        1-D or 4-D data, more than :data:`MAX_VOXELS` voxels, missing or invalid spacing.
    """
    p = Path(path)
    spacing = None if spacing_mm is None else _as_spacing(spacing_mm)
    origin = None if origin_mm is None else _as_origin(origin_mm)
    if not p.exists():
        raise InvalidScan(f"scan path does not exist: {p.name!r}")
    if p.is_dir():
        loaded = _load_members(_folder_members(p), f"folder {p.name!r}")
    else:
        kind = _file_kind(p)
        if kind == "cloud":
            raise InvalidScan(f"{p.name} is a point cloud, not a volume; use load_point_cloud")
        if kind == "zip":
            what = f"zip {p.name!r}"
            try:
                with zipfile.ZipFile(p) as zf:
                    loaded = _load_members(_zip_members(zf, what), what)
            except zipfile.BadZipFile as exc:
                raise InvalidScan(f"{what} is truncated or not a zip ({exc})") from exc
        elif kind == "npy":
            loaded = _load_npy(p)
        elif kind == "npz":
            loaded = _load_npz(p)
        elif kind == "nifti":
            loaded = _load_nifti(p)
        else:
            member = _Member(name=p.name, open=_file_opener(p))
            loaded = (
                _load_tiff_slices([member], p.name)
                if kind == "tiff"
                else _load_dicom_series([member], p.name)
            )
    final_spacing = spacing or loaded.spacing_mm
    if final_spacing is None:
        raise InvalidScan(f"{p.name} does not say its voxel size; give spacing_mm (mm)")
    return volume_from_array(
        loaded.data,
        spacing_mm=final_spacing,
        origin_mm=origin or loaded.origin_mm or (0.0, 0.0, 0.0),
        units=loaded.units,
    )


def _ply_header(path: Path) -> tuple[str, int, int | None, int]:
    """``(format, vertex count, vertex row bytes or None, header bytes)`` of a PLY file."""
    sizes = {
        "char": 1,
        "int8": 1,
        "uchar": 1,
        "uint8": 1,
        "short": 2,
        "int16": 2,
        "ushort": 2,
        "uint16": 2,
        "int": 4,
        "int32": 4,
        "uint": 4,
        "uint32": 4,
        "float": 4,
        "float32": 4,
        "double": 8,
        "float64": 8,
    }
    head = _read_head(path, 1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InvalidScan(f"{path.name} is not a PLY file (no 'ply ... end_header' header)")
    header_len = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    fmt = ""
    count: int | None = None
    row: int | None = 0
    first_element = True
    current = ""
    for raw in head[:end].decode("ascii", "replace").splitlines():
        words = raw.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            if current == "vertex":
                break
            current = words[1]
            if current == "vertex":
                count = int(words[2]) if words[2].isdigit() else None
                row = 0 if first_element else None
            first_element = False
        elif words[0] == "property" and current == "vertex" and row is not None:
            row = None if words[1] == "list" else row + sizes.get(words[1], 0)
    if count is None:
        raise InvalidScan(f"{path.name}: PLY header has no 'element vertex N'")
    return fmt, count, row, header_len


def _data_lines(path: Path, offset: int) -> int:
    """Non-empty lines from byte ``offset`` to the end (the records of an ASCII cloud)."""
    lines, last = 0, b"\n"
    with path.open("rb") as fh:
        fh.seek(offset)
        while block := fh.read(1 << 20):
            lines += block.count(b"\n") - block.count(b"\n\n")
            last = block[-1:]
    return lines + (last != b"\n")


def _pcd_header(path: Path) -> tuple[str, int, int | None, int]:
    """``(DATA kind, POINTS, record bytes or None, header bytes)`` of a PCD file."""
    head = _read_head(path, 1 << 16)
    count: int | None = None
    row: int | None = None
    sizes: list[int] = []
    counts: list[int] = []
    pos = 0
    for raw in head.splitlines(keepends=True):
        pos += len(raw)
        words = raw.decode("ascii", "replace").split()
        if not words or words[0].startswith("#"):
            continue
        key, values = words[0].upper(), words[1:]
        if key == "POINTS" and values and values[0].isdigit():
            count = int(values[0])
        elif key == "SIZE":
            sizes = [int(v) for v in values if v.isdigit()]
        elif key == "COUNT":
            counts = [int(v) for v in values if v.isdigit()]
        elif key == "DATA":
            if count is None:
                break
            if sizes:
                row = sum(a * b for a, b in zip(sizes, counts or [1] * len(sizes), strict=False))
            return (values[0].lower() if values else ""), count, row, pos
    raise InvalidScan(f"{path.name} is not a PCD file (no 'POINTS N' ... 'DATA' header)")


def _expected_points(path: Path) -> int:
    """Points announced by the header; raises InvalidScan when the file is visibly truncated.

    open3d fills the records a truncated file lacks with zeros or leftovers and only prints a
    warning, so the record count is checked here against the file's size or its lines.
    """
    if path.suffix.lower() == ".ply":
        fmt, count, row, header_len = _ply_header(path)
        binary = fmt.startswith("binary")
    else:
        fmt, count, row, header_len = _pcd_header(path)
        binary = fmt == "binary"
        if fmt not in ("ascii", "binary"):
            return count  # binary_compressed: open3d checks the compressed sizes itself
    if binary and row:
        size = path.stat().st_size
        if size < header_len + count * row:
            raise InvalidScan(
                f"{path.name} is truncated ({size} bytes; the header announces {count} points)"
            )
    elif not binary and _data_lines(path, header_len) < count:
        raise InvalidScan(f"{path.name} is truncated (fewer records than the {count} announced)")
    return count


def load_point_cloud(path: PathLike, *, point_volume_mm3: float | None = None) -> PointCloud:
    """Load a ready point cloud (``.ply`` or ``.pcd``) via open3d.

    Parameters
    ----------
    path : str or path-like
    point_volume_mm3 : float, optional
        The volume one point stands for (spec section 5's ``v_point``), > 0.

    Returns
    -------
    PointCloud
        ``points_mm`` float32 (N, 3) in mm as stored; ``weights`` from a ``weights``
        attribute when the file has one (as :func:`write_point_cloud` writes), else None.

    Raises
    ------
    InvalidScan
        A nonexistent, empty, truncated or unreadable file, no points, NaN coordinates.
    """
    import open3d as o3d

    p = Path(path)
    if point_volume_mm3 is not None and not (
        math.isfinite(point_volume_mm3) and point_volume_mm3 > 0
    ):
        raise InvalidScan(f"point_volume_mm3 must be finite and > 0, got {point_volume_mm3!r}")
    if not p.is_file():
        raise InvalidScan(f"point cloud file does not exist: {p.name!r}")
    if p.suffix.lower() not in _CLOUD_SUFFIXES:
        raise InvalidScan(f"{p.name}: a point cloud must be .ply or .pcd")
    if p.stat().st_size == 0:
        raise InvalidScan(f"{p.name} is an empty file")
    expected = _expected_points(p)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.t.io.read_point_cloud(p)
    if "positions" not in pc.point or pc.is_empty():
        raise InvalidScan(f"{p.name} holds no readable points (empty, truncated or corrupt)")
    points = np.ascontiguousarray(pc.point.positions.numpy(), dtype=np.float32).reshape(-1, 3)
    if points.shape[0] != expected:
        raise InvalidScan(
            f"{p.name} is truncated: the header announces {expected} points, {points.shape[0]} read"
        )
    if not np.isfinite(points).all():
        raise InvalidScan(f"{p.name} has NaN or infinite coordinates")
    weights = None
    if "weights" in pc.point:
        weights = np.ascontiguousarray(pc.point.weights.numpy(), dtype=np.float32).reshape(-1)
        if weights.shape[0] != points.shape[0] or not np.isfinite(weights).all():
            raise InvalidScan(f"{p.name}: weights must be one finite number per point")
    return PointCloud(points_mm=points, weights=weights, point_volume_mm3=point_volume_mm3)


def write_point_cloud(cloud: PointCloud, path: PathLike, *, ascii: bool = False) -> None:
    """Write a cloud as ``.ply`` or ``.pcd``, weights as a ``weights`` attribute.

    Parameters
    ----------
    cloud : PointCloud
        Non-empty; coordinates stored as float32 mm.
    path : str or path-like
        Ending in ``.ply`` or ``.pcd``.
    ascii : bool
        Text records instead of binary (larger, but readable).
    """
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() not in _CLOUD_SUFFIXES:
        raise InvalidScan(f"{p.name}: a point cloud is written as .ply or .pcd")
    if cloud.n_points == 0:
        raise InvalidScan("the point cloud is empty; nothing to write")
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor.from_numpy(
        np.ascontiguousarray(cloud.points_mm, dtype=np.float32).reshape(-1, 3)
    )
    if cloud.weights is not None:
        pc.point.weights = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(cloud.weights, dtype=np.float32).reshape(-1, 1)
        )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        ok = o3d.t.io.write_point_cloud(p, pc, write_ascii=ascii)
    if not ok:
        raise InvalidScan(f"could not write the point cloud to {p.name}")


def load_scan(
    path: PathLike,
    *,
    spacing_mm: SpacingLike | None = None,
    origin_mm: Sequence[float] | None = None,
    point_volume_mm3: float | None = None,
) -> Volume | PointCloud:
    """The one entry for uploads: a :class:`PointCloud` for ``.ply``/``.pcd``, else a Volume.

    ``spacing_mm``/``origin_mm`` apply to volumes (see :func:`load_volume`) and
    ``point_volume_mm3`` to ready clouds (see :func:`load_point_cloud`); the others are
    ignored.
    """
    p = Path(path)
    if p.suffix.lower() in _CLOUD_SUFFIXES:
        return load_point_cloud(p, point_volume_mm3=point_volume_mm3)
    return load_volume(p, spacing_mm=spacing_mm, origin_mm=origin_mm)


# --------------------------------------------------------------------------------------------
# Threshold and reconstruction
# --------------------------------------------------------------------------------------------


def _otsu_split(counts: np.ndarray, sums: np.ndarray) -> int:
    """Index k of the first bin of the upper class maximising the between-class variance."""
    counts = counts.astype(np.float64)
    w0 = np.cumsum(counts)[:-1]
    s0 = np.cumsum(sums)[:-1]
    n, s = counts.sum(), float(np.sum(sums))
    w1 = n - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = w0 * w1 * (s0 / w0 - (s - s0) / w1) ** 2
    between[~((w0 > 0) & (w1 > 0))] = -1.0
    first = int(np.argmax(between))
    # Well-separated classes leave a plateau of equal scores across the empty bins between
    # them; take its middle, so the threshold lies midway in the gap, not at its lower end.
    tied = between[first:] >= between[first] * (1.0 - 1e-12)
    run = int(np.argmin(tied)) if not tied.all() else int(tied.size)
    return first + (run - 1) // 2 + 1


def _int_histogram(
    values: np.ndarray, above: float | None
) -> tuple[np.ndarray, int] | tuple[None, int]:
    """Counts per integer from ``lo`` (returned) upward; ``(None, lo)`` if the span is too big."""
    floor = None if above is None else math.floor(above) + 1
    lo, hi, n = None, None, 0
    for chunk in _flat_chunks(values):
        sel = chunk if floor is None else chunk[chunk >= floor]
        if sel.size:
            n += sel.size
            cmin, cmax = int(sel.min()), int(sel.max())
            lo = cmin if lo is None else min(lo, cmin)
            hi = cmax if hi is None else max(hi, cmax)
    if lo is None or hi is None:
        raise InvalidScan(f"no value above {above:g} to compute an Otsu threshold from")
    if hi - lo + 1 > _MAX_INT_SPAN:
        return None, lo
    hist = np.zeros(hi - lo + 1, dtype=np.int64)
    direct = values.dtype.kind == "u" and hi < _MAX_INT_SPAN
    for chunk in _flat_chunks(values):
        sel = chunk if floor is None else chunk[chunk >= floor]
        if not sel.size:
            continue
        if direct:
            hist += np.bincount(sel, minlength=hi + 1)[lo:]
        else:
            hist += np.bincount(sel.astype(np.int64) - lo, minlength=hi - lo + 1)
    return hist, lo


def otsu_threshold(values: np.ndarray, *, bins: int = 256, above: float | None = None) -> float:
    """Otsu's threshold: the split of the histogram maximising the between-class variance.

    Foreground is ``values >= threshold``. Integer values are binned on whole numbers (one
    bin per value when their span is at most ``bins``, else groups of equal width), so the
    threshold is an integer and class means are exact; float values use ``bins`` equal-width
    bins on ``[min, max]`` and the threshold is a bin edge. Where several splits score the
    same (empty bins between two well-separated classes), the middle one is taken, so the
    threshold lies midway in the gap (scikit-image takes the first, at the gap's lower end).

    Parameters
    ----------
    values : ndarray, any shape
        Intensities (integers or floats, finite).
    bins : int
        Number of histogram bins, >= 2.
    above : float, optional
        Use only the values strictly greater than this (e.g. -200 HU to leave air out).

    Returns
    -------
    float
        The threshold, in the values' units.

    Raises
    ------
    InvalidScan
        No values (above ``above``), NaN, a single intensity level.

    Examples
    --------
    >>> otsu_threshold(np.array([10, 11, 12, 50, 51, 52]))
    31.0
    """
    arr = _numeric_data(np.asarray(values), "values")
    if not (isinstance(bins, int | np.integer) and bins >= 2):
        raise InvalidScan(f"bins must be an integer >= 2, got {bins!r}")
    if arr.size == 0:
        raise InvalidScan("no values to compute an Otsu threshold from")
    if above is not None and not math.isfinite(above):
        raise InvalidScan(f"above must be finite, got {above!r}")
    if arr.dtype.kind in "iu":
        hist, lo = _int_histogram(arr, above)
        if hist is not None:
            span = hist.size
            width = -(-span // bins)
            groups = -(-span // width)
            padded = np.zeros(groups * width, dtype=np.float64)
            padded[:span] = hist
            level = lo + np.arange(groups * width, dtype=np.float64)
            counts = padded.reshape(groups, width).sum(axis=1)
            sums = (padded * level).reshape(groups, width).sum(axis=1)
            if groups < 2:
                raise InvalidScan(
                    f"all values equal {lo}; Otsu needs two intensity levels, give a threshold"
                )
            return float(lo + _otsu_split(counts, sums) * width)
    _check_finite(arr, "values")
    lo_f, hi_f = math.inf, -math.inf
    for chunk in _flat_chunks(arr):
        sel = chunk if above is None else chunk[chunk > above]
        if sel.size:
            lo_f, hi_f = min(lo_f, float(sel.min())), max(hi_f, float(sel.max()))
    if lo_f > hi_f:
        raise InvalidScan(f"no value above {above:g} to compute an Otsu threshold from")
    if lo_f == hi_f:
        raise InvalidScan(
            f"all values equal {lo_f:g}; Otsu needs two intensity levels, give a threshold"
        )
    counts_i = np.zeros(bins, dtype=np.int64)
    edges = np.linspace(lo_f, hi_f, bins + 1)
    for chunk in _flat_chunks(arr):
        sel = chunk if above is None else chunk[chunk > above]
        counts_i += np.histogram(sel, bins=bins, range=(lo_f, hi_f))[0]
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = _otsu_split(counts_i, counts_i * centres)
    return float(edges[k])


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
