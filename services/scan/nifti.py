"""NIfTI ``.nii`` / ``.nii.gz`` via nibabel.

nibabel indexes ``(x, y, z)``; the array is transposed to ``(z, y, x)``. Spacing is the
header's ``pixdim`` (an ``unknown`` spatial unit is read as mm, as most tools do); the image
frame has its axes along the affine's columns, so a header whose affine has a negative
determinant (radiological storage) gives an image frame mirrored with respect to the
scanner's.
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import Loaded
from services.scan.volume import _as_spacing, _check_expansion, _check_voxel_count

_NIFTI_UNITS_MM = {"mm": 1.0, "unknown": 1.0, "micron": 1e-3, "meter": 1000.0}


_LPS_FROM_RAS = np.array([-1.0, -1.0, 1.0])


def _short_floats(values: np.ndarray) -> np.ndarray:
    """Header values stored as float32, as their shortest decimal (0.034, not 0.0340000018)."""
    return np.array([float(str(np.float32(v))) for v in values], dtype=np.float64)


def _load_nifti(path: Path) -> Loaded:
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
        coded = int(header["sform_code"]) > 0 or int(header["qform_code"]) > 0
    except InvalidScan:
        raise
    except (nib.filebasedimages.ImageFileError, ValueError, EOFError, OSError, zlib.error) as exc:
        reason = str(exc).replace(str(path), what)  # nibabel names the full path
        raise InvalidScan(f"{what} is not a readable NIfTI file ({reason})") from exc
    scale = _NIFTI_UNITS_MM.get(unit)
    notes: list[str] = []
    spacing = None
    # Image frame axes along the affine's columns (the voxel i, j, k directions). nibabel's
    # affine is the sform, else the qform when the sform code is 0, else pixdim alone.
    cols = affine[:3, :3]
    norms = np.linalg.norm(cols, axis=0)
    usable = bool((norms > 0).all() and np.isfinite(affine).all())
    if scale is not None and np.isfinite(pixdim).all() and (pixdim > 0).all():
        spacing = _as_spacing(_short_floats(pixdim) * scale, what=f"{what}: pixdim")
        if coded and usable and not np.allclose(norms, pixdim, rtol=1e-3, atol=0.0):
            notes.append(
                f"the header's pixdim {tuple(_short_floats(pixdim).tolist())} disagrees with "
                f"the voxel size of its affine {tuple(np.round(norms, 6).tolist())}; the "
                "affine (sform/qform) is used"
            )
            spacing = _as_spacing(norms * scale, what=f"{what}: sform voxel size")
    origin = None
    directions = corner = None
    if usable:
        origin_v = (cols / norms).T @ _short_floats(affine[:3, 3]) * (scale or 1.0)
        origin = (float(origin_v[0]), float(origin_v[1]), float(origin_v[2]))
        if coded:
            # NIfTI world coordinates are RAS+; the patient frame here is LPS (x, y negated).
            directions = _LPS_FROM_RAS[:, None] * (cols / norms)
            corner = _LPS_FROM_RAS * affine[:3, 3] * (scale or 1.0)
    # nibabel indexes (x, y, z); the project indexes (z, y, x).
    data = np.ascontiguousarray(data.T)
    return Loaded(
        data,
        spacing,
        origin,
        directions_lps=directions,
        corner_lps_mm=corner,
        frame_source="nifti" if directions is not None else "assumed",
        warnings=tuple(notes)
        + (
            ()
            if directions is not None
            else ("the NIfTI header has no sform or qform: the patient frame is taken as LPS",)
        ),
    )


def sniff(path: Path, head: bytes) -> bool:
    return head[344:348] == b"n+1\x00"
