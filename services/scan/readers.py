"""The reader registry and the public loaders.

As nibabel dispatches a file to the first of its image classes that claims it, every scan
format here is one :class:`Reader`: the suffixes it owns, a ``sniff`` on the first bytes for
files without a known suffix, and a ``read`` that returns a :class:`~services.scan.sources.
Loaded`. :func:`reader_for` picks the reader by suffix, then by content, in the order of
:data:`READERS`; :func:`load_volume` and :func:`load_scan` are the entries the app uses.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from services.errors import InvalidScan
from services.scan import cloud_io, dicom, nifti, numpy_io, tiff
from services.scan.sources import (
    _ZIP_MAGIC,
    Loaded,
    Member,
    _file_opener,
    _folder_members,
    _ignored,
    _is_tiff_name,
    _natural_key,
    _read_head,
    _zip_members,
)
from services.scan.volume import (
    PathLike,
    PointCloud,
    SpacingLike,
    Volume,
    _as_origin,
    _as_spacing,
    patient_transform,
    volume_from_array,
)


def _load_members(members: list[Member], what: str) -> Loaded:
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
        return tiff._load_tiff_slices(members, what)
    return dicom._load_dicom_series(members, what)


@dataclass(frozen=True)
class Reader:
    """One scan format: the suffixes it owns, a content sniff and a reader.

    Attributes
    ----------
    kind : str
        Short name of the format ("dicom", "tiff", ...).
    suffixes : tuple of str
        Lower-case file-name endings the format owns (``.nii.gz`` included as one).
    sniff : callable ``(path, head) -> bool``
        True when the first bytes ``head`` (up to 512) say the file is of this format.
    read : callable ``(path) -> Loaded``, or None
        None for a format that is not a volume (a point cloud), refused by
        :func:`load_volume`.
    """

    kind: str
    suffixes: tuple[str, ...]
    sniff: Callable[[Path, bytes], bool]
    read: Callable[[Path], Loaded] | None


def _one_member(path: Path) -> Member:
    return Member(name=path.name, open=_file_opener(path))


def _read_tiff_file(path: Path) -> Loaded:
    return tiff._load_tiff_slices([_one_member(path)], path.name)


def _read_dicom_file(path: Path) -> Loaded:
    return dicom._load_dicom_series([_one_member(path)], path.name)


def _sniff_zip(path: Path, head: bytes) -> bool:
    return head.startswith(_ZIP_MAGIC)


def _read_zip(path: Path) -> Loaded:
    what = f"zip {path.name!r}"
    try:
        with zipfile.ZipFile(path) as zf:
            return _load_members(_zip_members(zf, what), what)
    except zipfile.BadZipFile as exc:
        raise InvalidScan(f"{what} is truncated or not a zip ({exc})") from exc


#: Every format, in the order their sniffs are tried on a file without a known suffix (an
#: ``.npz`` is a zip, so it is tried before the plain zip).
READERS: tuple[Reader, ...] = (
    Reader("npy", (".npy",), numpy_io.sniff_npy, numpy_io._load_npy),
    Reader("tiff", (".tif", ".tiff"), tiff.sniff, _read_tiff_file),
    Reader("npz", (".npz",), numpy_io.sniff_npz, numpy_io._load_npz),
    Reader("zip", (".zip",), _sniff_zip, _read_zip),
    Reader("nifti", (".nii", ".nii.gz"), nifti.sniff, nifti._load_nifti),
    Reader("cloud", cloud_io._CLOUD_SUFFIXES, cloud_io.sniff, None),
    Reader("dicom", (".dcm", ".dicom", ".ima"), dicom.sniff, _read_dicom_file),
)


def reader_for(path: Path) -> Reader:
    """The reader of a file: by its suffix, else by its first bytes (see :data:`READERS`)."""
    if path.stat().st_size == 0:
        raise InvalidScan(f"{path.name} is an empty file")
    name = path.name.lower()
    for reader in READERS:
        if name.endswith(reader.suffixes):
            return reader
    head = _read_head(path)
    for reader in READERS:
        if reader.sniff(path, head):
            return reader
    raise InvalidScan(
        f"{path.name}: unrecognised scan format (expected DICOM, TIFF, .npy/.npz, NIfTI, "
        "a zip or folder of slices, or a .ply/.pcd point cloud)"
    )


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
        reader = reader_for(p)
        if reader.read is None:
            raise InvalidScan(f"{p.name} is a point cloud, not a volume; use load_point_cloud")
        loaded = reader.read(p)
    final_spacing = spacing or loaded.spacing_mm
    if final_spacing is None:
        raise InvalidScan(f"{p.name} does not say its voxel size; give spacing_mm (mm)")
    final_origin = origin or loaded.origin_mm or (0.0, 0.0, 0.0)
    patient_T_image = None
    if loaded.directions_lps is not None and loaded.corner_lps_mm is not None:
        patient_T_image = patient_transform(
            loaded.directions_lps, loaded.corner_lps_mm, final_origin
        )
    return volume_from_array(
        loaded.data,
        spacing_mm=final_spacing,
        origin_mm=final_origin,
        units=loaded.units,
        patient_T_image=patient_T_image,
        frame_source=loaded.frame_source if patient_T_image is not None else "assumed",
        warnings=loaded.warnings,
    )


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
    if p.suffix.lower() in cloud_io._CLOUD_SUFFIXES:
        return cloud_io.load_point_cloud(p, point_volume_mm3=point_volume_mm3)
    return load_volume(p, spacing_mm=spacing_mm, origin_mm=origin_mm)
