"""TIFF: a multi-page file, or a folder/zip of single-page slices, -> voxels and spacing.

A folder or zip of slices is stacked in natural file-name order (``img2`` before ``img10``).
When the caller gives no spacing, the ImageJ tags are used if they carry a length unit
(``XResolution``/``YResolution`` for x, y and ``spacing`` for z, with ``unit`` ``mm``,
``micron``/``um``, ``nm``, ``cm`` or ``m``); without a unit they are ignored (a bare
``spacing`` is often a resampling factor, not a size).
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import Loaded, Member
from services.scan.volume import _as_spacing, _check_expansion, _check_voxel_count

_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")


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


def _ome_spacing(tif: Any) -> tuple[float, float, float] | None:
    """``(sx, sy, sz)`` in mm from OME-XML ``Pixels`` PhysicalSize{X,Y,Z} (default unit um)."""
    if not getattr(tif, "is_ome", False):
        return None
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(tif.ome_metadata or "")
    except ET.ParseError:
        return None
    pixels = next((el for el in root.iter() if el.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return None
    sizes = []
    for axis in "XYZ":
        value = pixels.get(f"PhysicalSize{axis}")
        scale = _LENGTH_UNITS_MM.get(pixels.get(f"PhysicalSize{axis}Unit", "µm").lower())
        if value is None or scale is None:
            return None
        try:
            sizes.append(float(value) * scale)
        except ValueError:
            return None
    try:
        return _as_spacing(sizes)
    except InvalidScan:
        return None


def _compression_name(page: Any) -> str:
    comp = getattr(page, "compression", None)
    return str(getattr(comp, "name", comp))


def _no_decoder(name: str, compression: str, exc: Exception) -> InvalidScan:
    return InvalidScan(
        f"TIFF {name!r}: the server lacks a decoder for {compression} compression ({exc}); "
        "ask the administrator to install imagecodecs, or send the scan uncompressed"
    )


def _read_tiff(member: Member) -> tuple[np.ndarray, tuple[float, float, float] | None]:
    """A 2-D or 3-D greyscale array from one TIFF file, and its ImageJ or OME spacing if any."""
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
                compression = _compression_name(tif.pages[0])
                try:
                    data = np.asarray(series.asarray())
                except ImportError as exc:  # tifffile imports its codecs (imagecodecs) lazily
                    raise _no_decoder(member.name, compression, exc) from exc
                except ValueError as exc:
                    if "imagecodecs" in str(exc) or "requires" in str(exc):
                        raise _no_decoder(member.name, compression, exc) from exc
                    raise
                spacing = _imagej_spacing(tif) or _ome_spacing(tif)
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


def _load_tiff_slices(members: list[Member], what: str) -> Loaded:
    if len(members) == 1:
        data, spacing = _read_tiff(members[0])
        return Loaded(data, spacing)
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
    return Loaded(out, spacing)


def sniff(path: object, head: bytes) -> bool:
    return head.startswith(_TIFF_MAGIC)
