"""NumPy ``.npy`` and ``.npz`` scans, read without unpickling.

An ``.npz`` holds the array ``volume`` (or its only array) and optional ``spacing_mm``,
``origin_mm`` and ``units`` entries.
"""

from __future__ import annotations

import math
import tokenize
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import IO, Any

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import _ZIP_MAGIC, Loaded
from services.scan.volume import _as_origin, _as_spacing, _check_expansion, _check_voxel_count

_NPY_MAGIC = b"\x93NUMPY"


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


def _load_npy(path: Path) -> Loaded:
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
    return Loaded(np.asarray(data))


_NPZ_META = ("spacing_mm", "origin_mm", "units")


def _load_npz(path: Path) -> Loaded:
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
    return Loaded(data, spacing, origin, units)  # type: ignore[arg-type]


def sniff_npy(path: Path, head: bytes) -> bool:
    return head.startswith(_NPY_MAGIC)


def sniff_npz(path: Path, head: bytes) -> bool:
    """A zip whose members are all ``.npy`` arrays."""
    if not head.startswith(_ZIP_MAGIC):
        return False
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except zipfile.BadZipFile:
        return False  # refused, with its message, by the zip reader
    return bool(names) and all(n.endswith(".npy") for n in names)
