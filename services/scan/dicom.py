"""DICOM series (a folder, a zip or one file) -> voxels, spacing and origin.

Slices are ordered by ``ImagePositionPatient`` projected on the slice normal
``n = row x column`` of ``ImageOrientationPatient`` (falling back to ``InstanceNumber`` when
positions are missing); ``sz`` is the mean gap between those positions (never
``SliceThickness``, which may differ from the gap), and gaps that differ by more than
``SLICE_SPACING_RTOL`` are refused. The image frame has its axes along the row direction, the
column direction and ``n`` (the patient frame itself for an axial series), and the origin is
the first slice's ``ImagePositionPatient`` in that frame. Rescale slope and intercept are
applied; CT gives units ``"HU"``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import Loaded, Member
from services.scan.volume import _as_spacing, _check_expansion, _check_voxel_count

#: Largest relative difference between DICOM slice gaps before a series is refused.
SLICE_SPACING_RTOL = 0.01


_SLICE_SPACING_ATOL_MM = 1e-3


_DICOM_FIRST_GROUPS = frozenset({0x0000, 0x0002, 0x0004, 0x0008, 0x0010, 0x0018, 0x0020, 0x0028})


def _plausible_raw_dicom(head: bytes) -> bool:
    """A DICOM stream without the 128-byte preamble starts with a low, even tag group."""
    if len(head) < 8:
        return False
    little = int.from_bytes(head[0:2], "little")
    big = int.from_bytes(head[0:2], "big")
    return little in _DICOM_FIRST_GROUPS or big in _DICOM_FIRST_GROUPS


def _read_dicom(member: Member, *, stop_before_pixels: bool) -> Any:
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
    member: Member
    rows: int
    cols: int
    position: np.ndarray | None
    orientation: np.ndarray | None
    instance: int | None
    slope: float
    intercept: float


def _dicom_slices(members: list[Member], what: str) -> tuple[list[_Slice], Any]:
    slices: list[_Slice] = []
    first_ds = None
    series: set[str] = set()
    headers: list[tuple[Member, Any]] = []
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


def _dicom_pixels(member: Member, rows: int, cols: int) -> np.ndarray:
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


def _load_dicom_series(members: list[Member], what: str) -> Loaded:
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
    return Loaded(out, spacing, origin, units)


def sniff(path: object, head: bytes) -> bool:
    """The ``DICM`` marker after the preamble, or a raw stream without it."""
    return head[128:132] == b"DICM" or _plausible_raw_dicom(head)
