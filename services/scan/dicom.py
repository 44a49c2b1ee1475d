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
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import Loaded, Member, _file_opener, _ignored, _zip_members
from services.scan.volume import _as_spacing, _check_expansion, _check_voxel_count

_T = TypeVar("_T")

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


def _dicom_floats_unchecked(ds: Any, keyword: str, n: int, name: str) -> np.ndarray | None:
    if keyword not in ds or ds[keyword].value is None or ds[keyword].value == "":
        return None
    try:
        arr = np.asarray([float(v) for v in ds[keyword].value], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(f"{name!r}: {keyword} is not a list of numbers") from exc
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise InvalidScan(f"{name!r}: {keyword} must hold {n} finite numbers")
    return arr


def _dicom_float_unchecked(ds: Any, keyword: str, name: str) -> float | None:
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


def _dicom_int_unchecked(ds: Any, keyword: str, name: str, default: int) -> int:
    value = ds.get(keyword)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except (TypeError, ValueError) as exc:
        raise InvalidScan(f"{name!r}: {keyword} is not a whole number ({value!r})") from exc


def _quiet(fn: Callable[..., _T]) -> Callable[..., _T]:
    """pydicom warns while it converts a malformed value (``IS '1A'``); the value is checked
    here and refused with a message, so the warning is noise (and an error under pytest)."""

    def call(*args: Any) -> _T:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fn(*args)

    return call


_dicom_floats = _quiet(_dicom_floats_unchecked)
_dicom_float = _quiet(_dicom_float_unchecked)
_dicom_int = _quiet(_dicom_int_unchecked)


#: Largest in-plane drift of the slice positions, per mm along the normal, before a series is
#: refused as tilted (gantry tilt) or sheared: about 0.06 degrees.
GANTRY_TILT_TOL = 1e-3
_TILT_ATOL_MM = 0.02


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
    pixel_spacing: tuple[float, ...] | None = None
    frame: int | None = None  # index in a multi-frame file; None for a single-frame file


def _group(ds: Any, keyword: str) -> Any:
    """The first item of a functional-group sequence ``keyword`` of ``ds``, or None."""
    seq = ds.get(keyword) if ds is not None else None
    if not seq:
        return None
    return seq[0]


def _frames_of(m: Member, ds: Any, n_frames: int) -> list[_Slice]:
    """The frames of an enhanced multi-frame image, each with its own position."""
    per = ds.get("PerFrameFunctionalGroupsSequence")
    if per is None or len(per) != n_frames:
        raise InvalidScan(
            f"{m.name!r} is a multi-frame DICOM ({n_frames} frames) without per-frame "
            "positions (PerFrameFunctionalGroupsSequence); give the series as single slices"
        )
    shared = _group(ds, "SharedFunctionalGroupsSequence")
    out = []
    for f, fg in enumerate(per):
        where = f"{m.name} frame {f + 1}"

        def item(keyword: str, fg: Any = fg) -> Any:
            own = _group(fg, keyword)
            return own if own is not None else _group(shared, keyword)

        pos = item("PlanePositionSequence")
        ori = item("PlaneOrientationSequence")
        meas = item("PixelMeasuresSequence")
        trans = item("PixelValueTransformationSequence")
        slope = _dicom_float(trans, "RescaleSlope", where) if trans is not None else None
        intercept = _dicom_float(trans, "RescaleIntercept", where) if trans is not None else None
        ps = None if meas is None else _dicom_floats(meas, "PixelSpacing", 2, where)
        out.append(
            _Slice(
                member=m,
                rows=int(ds.Rows),
                cols=int(ds.Columns),
                position=None
                if pos is None
                else _dicom_floats(pos, "ImagePositionPatient", 3, where),
                orientation=None
                if ori is None
                else _dicom_floats(ori, "ImageOrientationPatient", 6, where),
                instance=f + 1,
                slope=1.0 if slope is None else slope,
                intercept=0.0 if intercept is None else intercept,
                pixel_spacing=None if ps is None else tuple(float(v) for v in ps),
                frame=f,
            )
        )
    return out


def _dicom_slices(members: list[Member], what: str) -> tuple[list[_Slice], Any]:
    slices: list[_Slice] = []
    first_ds = None
    series: set[str] = set()
    for m in members:
        ds = _read_dicom(m, stop_before_pixels=True)
        if first_ds is None:
            first_ds = ds
        n_frames = _dicom_int(ds, "NumberOfFrames", m.name, 1)
        if _dicom_int(ds, "SamplesPerPixel", m.name, 1) != 1:
            raise InvalidScan(f"{m.name!r} is a colour DICOM image; a greyscale scan is needed")
        if "SeriesInstanceUID" in ds:
            series.add(str(ds.SeriesInstanceUID))
        if n_frames > 1:
            if len(members) > 1:
                raise InvalidScan(
                    f"{what}: {m.name!r} is a multi-frame DICOM among other files; give it alone"
                )
            slices.extend(_frames_of(m, ds, n_frames))
            continue
        instance = _dicom_int(ds, "InstanceNumber", m.name, -1)
        slope = _dicom_float(ds, "RescaleSlope", m.name)
        intercept = _dicom_float(ds, "RescaleIntercept", m.name)
        ps = _dicom_floats(ds, "PixelSpacing", 2, m.name)
        slices.append(
            _Slice(
                member=m,
                rows=int(ds.Rows),
                cols=int(ds.Columns),
                position=_dicom_floats(ds, "ImagePositionPatient", 3, m.name),
                orientation=_dicom_floats(ds, "ImageOrientationPatient", 6, m.name),
                instance=None if instance == -1 else instance,
                slope=1.0 if slope is None else slope,
                intercept=0.0 if intercept is None else intercept,
                pixel_spacing=None if ps is None else tuple(float(v) for v in ps),
            )
        )
    if len(series) > 1:
        raise InvalidScan(f"{what} holds {len(series)} DICOM series; give one series at a time")
    pixel_spacings = {s.pixel_spacing for s in slices}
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


def _slice_name(s: _Slice) -> str:
    return s.member.name if s.frame is None else f"{s.member.name} frame {s.frame + 1}"


def _names(slices: list[_Slice]) -> str:
    names = [repr(_slice_name(s)) for s in slices[:5]]
    more = f" and {len(slices) - 5} more" if len(slices) > 5 else ""
    return ", ".join(names) + more


@dataclass(frozen=True)
class _Ordered:
    slices: list[_Slice]
    gap_mm: float | None
    origin_mm: tuple[float, float, float] | None
    directions_lps: np.ndarray | None  # columns: row, column, normal
    corner_lps_mm: np.ndarray | None
    warnings: tuple[str, ...] = ()


def _order_dicom_slices(slices: list[_Slice], what: str) -> _Ordered:
    """Slices in order along the normal, their gap, the origin and the patient geometry."""
    origin: tuple[float, float, float] | None
    with_pos = [s for s in slices if s.position is not None]
    with_ori = [s for s in slices if s.orientation is not None]
    if with_pos and len(with_pos) != len(slices):
        lacking = [s for s in slices if s.position is None]
        raise InvalidScan(
            f"{what}: {len(lacking)} of {len(slices)} slices lack ImagePositionPatient "
            f"({_names(lacking)}); their place in the volume is unknown, so the series is refused"
        )
    if with_ori and len(with_ori) != len(slices):
        lacking = [s for s in slices if s.orientation is None]
        raise InvalidScan(
            f"{what}: {len(lacking)} of {len(slices)} slices lack ImageOrientationPatient "
            f"({_names(lacking)}); the series is refused"
        )
    if with_pos and with_ori:
        iops = [s.orientation for s in slices if s.orientation is not None]
        positions = [s.position for s in slices if s.position is not None]
        iop = iops[0]
        for s, other in zip(slices[1:], iops[1:], strict=True):
            if not np.allclose(other, iop, atol=1e-4):
                raise InvalidScan(
                    f"{what}: slices of different orientations ({_slice_name(s)!r}); "
                    "give one series at a time"
                )
        row, col = iop[:3], iop[3:]
        nr, nc = float(np.linalg.norm(row)), float(np.linalg.norm(col))
        if not (nr > 0.5 and nc > 0.5):
            raise InvalidScan(f"{what}: ImageOrientationPatient is degenerate {iop.tolist()}")
        row, col = row / nr, col / nc
        if abs(float(row @ col)) > 1e-3:
            raise InvalidScan(
                f"{what}: ImageOrientationPatient rows and columns are not perpendicular "
                f"{iop.tolist()}"
            )
        normal = np.cross(row, col)
        normal /= float(np.linalg.norm(normal))
        proj = np.array([float(p @ normal) for p in positions])
        order = np.argsort(proj, kind="stable")
        ordered = [slices[i] for i in order]
        p0 = positions[int(order[0])]
        origin = (float(p0 @ row), float(p0 @ col), float(p0 @ normal))
        directions = np.column_stack([row, col, normal])
        if len(ordered) == 1:
            return _Ordered(ordered, None, origin, directions, p0)
        offsets = np.array([positions[int(i)] - p0 for i in order])
        along = offsets @ normal
        lateral = float(np.max(np.linalg.norm(offsets - np.outer(along, normal), axis=1)))
        span = float(along[-1])
        if lateral > max(_TILT_ATOL_MM, GANTRY_TILT_TOL * span):
            angle = math.degrees(math.atan2(lateral, span))
            raise InvalidScan(
                f"{what}: the slice positions drift {lateral:.3g} mm sideways over "
                f"{span:.4g} mm ({angle:.2f} degrees off the slice normal): a gantry-tilted or "
                "sheared series, which is not supported; resample it to an orthogonal grid "
                "first"
            )
        gaps = np.diff(proj[order])
        dup = int(np.argmin(gaps))
        if gaps[dup] <= _SLICE_SPACING_ATOL_MM:
            raise InvalidScan(
                f"{what}: two slices at the same position ({_slice_name(ordered[dup])!r} and "
                f"{_slice_name(ordered[dup + 1])!r})"
            )
        gap = float((proj[order][-1] - proj[order][0]) / (len(ordered) - 1))
        worst = float(np.max(np.abs(gaps - gap)))
        if worst > max(_SLICE_SPACING_ATOL_MM, SLICE_SPACING_RTOL * gap):
            raise InvalidScan(
                f"{what}: non-uniform slice spacing (gaps from {gaps.min():.4g} to "
                f"{gaps.max():.4g} mm; missing slices?)"
            )
        return _Ordered(ordered, gap, origin, directions, p0)
    unknown = (
        "the slices carry no ImagePositionPatient/ImageOrientationPatient: the patient frame "
        "is unknown and taken as LPS, and the slice order comes from InstanceNumber"
    )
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
        return _Ordered(ordered, None, origin, None, None, (unknown,))
    if len(slices) == 1:
        return _Ordered(slices, None, None, None, None, (unknown,))
    raise InvalidScan(
        f"{what}: slices have neither ImagePositionPatient/ImageOrientationPatient nor "
        "InstanceNumber; cannot order them"
    )


def _check_decoder(ds: Any, name: str) -> None:
    """Refuse, naming it, a compressed transfer syntax this server cannot decode."""
    from pydicom.pixels import get_decoder

    ts = ds.file_meta.get("TransferSyntaxUID")
    if ts is None or not ts.is_compressed:
        return
    try:
        available = get_decoder(ts).is_available
    except NotImplementedError:
        available = False
    if not available:
        raise InvalidScan(
            f"{name!r}: the server lacks a decoder for {ts.name} ({ts}); ask the administrator "
            "to install pylibjpeg with its libjpeg, openjpeg and rle plugins, or send the series "
            "uncompressed"
        )


def _syntax_name(ds: Any) -> str:
    ts = ds.file_meta.get("TransferSyntaxUID")
    return "its transfer syntax" if ts is None else str(ts.name)


def _dicom_pixels(member: Member, rows: int, cols: int, n_frames: int = 1) -> np.ndarray:
    ds = _read_dicom(member, stop_before_pixels=False)
    if "PixelData" not in ds:
        raise InvalidScan(f"{member.name!r} has no pixel data")
    bits = _dicom_int(ds, "BitsAllocated", member.name, 16)
    _check_expansion(
        rows * cols * max(1, bits // 8) * n_frames,
        len(ds.PixelData),
        f"{member.name!r}: pixel data",
    )
    _check_decoder(ds, member.name)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.asarray(ds.pixel_array)
    except (ValueError, RuntimeError, NotImplementedError, AttributeError, TypeError) as exc:
        raise InvalidScan(
            f"{member.name!r}: pixel data cannot be decoded: truncated, corrupt, or a variant "
            f"of {_syntax_name(ds)} the installed decoders do not handle ({exc})"
        ) from exc
    expected = (rows, cols) if n_frames == 1 else (n_frames, rows, cols)
    if arr.shape != expected:
        shape = "x".join(map(str, expected))
        raise InvalidScan(f"{member.name!r}: pixel data has shape {arr.shape}, not {shape}")
    return arr


def _load_dicom_series(members: list[Member], what: str) -> Loaded:
    slices, first = _dicom_slices(members, what)
    geo = _order_dicom_slices(slices, what)
    ordered, gap, origin = geo.slices, geo.gap_mm, geo.origin_mm
    rows, cols = ordered[0].rows, ordered[0].cols
    _check_voxel_count((len(ordered), rows, cols), what)
    name = ordered[0].member.name
    ps = ordered[0].pixel_spacing
    multi = ordered[0].frame is not None
    notes = list(geo.warnings)
    if gap is None:
        # No positions to measure the gap: SpacingBetweenSlices, or for a lone slice its
        # thickness, is the best the file offers.
        gap = _dicom_float(first, "SpacingBetweenSlices", name)
        if gap is None and len(ordered) == 1:
            gap = _dicom_float(first, "SliceThickness", name)
    if len(ordered) == 1:
        notes.append(
            f"a single DICOM slice: loaded as a one-slice slab ({gap:g} mm thick); a drilling "
            "plan needs the whole series"
            if gap is not None
            else "a single DICOM slice: loaded as a one-slice slab; a drilling plan needs the "
            "whole series"
        )
    spacing = None
    if ps is not None and gap is not None:
        # PixelSpacing is (row spacing = along y, column spacing = along x).
        spacing = _as_spacing((ps[1], ps[0], gap), what=f"{what}: DICOM spacing")
    units: Literal["raw", "HU"] = "HU" if str(first.get("Modality", "")).upper() == "CT" else "raw"
    slopes = np.array([s.slope for s in ordered])
    intercepts = np.array([s.intercept for s in ordered])
    rescale = bool((slopes != 1).any() or (intercepts != 0).any())
    integral = bool(
        (slopes == np.round(slopes)).all() and (intercepts == np.round(intercepts)).all()
    )
    frames = _dicom_pixels(ordered[0].member, rows, cols, len(ordered)) if multi else None
    first_arr = frames[ordered[0].frame or 0] if frames is not None else None
    if first_arr is None:
        first_arr = _dicom_pixels(ordered[0].member, rows, cols)
    dtype = first_arr.dtype if not rescale else (np.int32 if integral else np.float32)
    out = np.empty((len(ordered), rows, cols), dtype=dtype)
    for k, s in enumerate(ordered):
        if frames is not None:
            arr = frames[s.frame or 0]
        else:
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
    return Loaded(
        out,
        spacing,
        origin,
        units,
        directions_lps=geo.directions_lps,
        corner_lps_mm=geo.corner_lps_mm,
        frame_source="dicom" if geo.directions_lps is not None else "assumed",
        warnings=tuple(notes),
    )


def sniff(path: object, head: bytes) -> bool:
    """The ``DICM`` marker after the preamble, or a raw stream without it."""
    return head[128:132] == b"DICM" or _plausible_raw_dicom(head)


# --- study information (issue 15: shown on the scan, read at upload) ------------------------


@dataclass(frozen=True)
class StudyInfo:
    """What a DICOM series says of its study, for the surgeon to recognise the scan.

    Attributes
    ----------
    modality : str or None
        ``Modality`` (0008,0060), e.g. ``"CT"``.
    series_description : str or None
        ``SeriesDescription`` (0008,103E).
    study_date : str or None
        ``StudyDate`` (0008,0020) as ``YYYY-MM-DD`` (the raw text when it is not a date).
    laterality : str or None
        ``Laterality`` (0020,0060), else ``ImageLaterality`` (0020,0062): ``"R"``, ``"L"``,
        ``"B"`` (both) or ``"U"`` (unpaired); None when the file does not say.
    body_part : str or None
        ``BodyPartExamined`` (0018,0015).
    patient_name : str or None
        ``PatientName`` (0010,0010). Kept with the scan (its original file holds it anyway);
        the application shows it only when its settings allow.
    """

    modality: str | None = None
    series_description: str | None = None
    study_date: str | None = None
    laterality: str | None = None
    body_part: str | None = None
    patient_name: str | None = None

    def as_dict(self) -> dict[str, str | None]:
        return {
            "modality": self.modality,
            "series_description": self.series_description,
            "study_date": self.study_date,
            "laterality": self.laterality,
            "body_part": self.body_part,
            "patient_name": self.patient_name,
        }


def _text(ds: Any, keyword: str) -> str | None:
    value = ds.get(keyword)
    text = "" if value is None else str(value).strip().replace("^", " ").strip()
    return text[:200] or None


def _iso_date(text: str | None) -> str | None:
    if text is not None and len(text) == 8 and text.isdigit():
        return f"{text[:4]}-{text[4:6]}-{text[6:]}"
    return text


def study_info_of(ds: Any) -> StudyInfo:
    """The study information of one DICOM data set (header only)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return StudyInfo(
            modality=_text(ds, "Modality"),
            series_description=_text(ds, "SeriesDescription"),
            study_date=_iso_date(_text(ds, "StudyDate")),
            laterality=_text(ds, "Laterality") or _text(ds, "ImageLaterality"),
            body_part=_text(ds, "BodyPartExamined"),
            patient_name=_text(ds, "PatientName"),
        )


def read_study_info(path: Path) -> StudyInfo | None:
    """The study information of a DICOM file or of the first DICOM slice in a zip.

    None for a file that is neither (a TIFF, a NIfTI, a cloud...) or whose header cannot be
    read: the information is a help for recognising the scan, never a reason to refuse it.
    """
    try:
        with path.open("rb") as fh:
            head = fh.read(512)
        if head.startswith(b"PK"):
            with zipfile.ZipFile(path) as zf:
                members = [m for m in _zip_members(zf, path.name) if not _ignored(m.name)]
                for m in sorted(members, key=lambda m: m.name)[:8]:
                    try:
                        return study_info_of(_read_dicom(m, stop_before_pixels=True))
                    except InvalidScan:
                        continue
            return None
        if not sniff(path, head):
            return None
        member = Member(name=path.name, open=_file_opener(path))
        return study_info_of(_read_dicom(member, stop_before_pixels=True))
    except (InvalidScan, OSError, zipfile.BadZipFile, ValueError, TypeError, KeyError):
        return None
