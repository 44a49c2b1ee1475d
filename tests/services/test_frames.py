"""Patient frames (issue 13): every variant of one real scan lands on the same anatomy.

The shared clinical CT (and pydicom's own small CT series) is re-written here by the test
itself, voxel for voxel, as an axial, prone, coronal, sagittal and oblique DICOM series and
as LPS- and RAS-stored NIfTI (sform, and qform only). Every voxel keeps its patient position
(the oblique variant moves the whole patient by a known rotation Q). One anatomical line,
given in patient LPS, is imported as a Slicer markup on each variant; the intensities along
it, read through the loader's ``patient_T_image`` and the image-frame path, must equal those
of the original stack sampled by textbook arithmetic (the DICOM IOP/IPP formula, nibabel's
affine), bone must start and end at the same depths within a voxel, and the export must give
the same LPS points back within 0.01 mm.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import nibabel as nib
import numpy as np
import pydicom
import pytest
from pydicom.dataset import FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian, generate_uid
from scipy import ndimage

from services import slicer
from services.errors import InvalidScan
from services.scan import load_volume
from tests.conftest import shared_data

STEP_MM = 0.25
BONE_HU = 400.0
_F = np.array([-1.0, -1.0, 1.0])  # LPS <-> RAS


@dataclass(frozen=True)
class Stack:
    """A reference volume as read by hand: ``hu[k, j, i]`` at ``p0 + D @ (s * (i, j, k))``."""

    hu: np.ndarray
    p0: np.ndarray
    directions: np.ndarray  # columns r, c, n
    spacing: np.ndarray  # (sx, sy, sz)
    template: pydicom.Dataset
    slope: float
    intercept: float

    def sample(self, points_lps: np.ndarray) -> np.ndarray:
        """Nearest-voxel HU at LPS points (NaN outside)."""
        ijk = np.linalg.solve(self.directions * self.spacing, (points_lps - self.p0).T).T
        return _nearest(self.hu, ijk)


def _nearest(data_kji: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    idx = np.rint(ijk).astype(int)
    shape = np.array(data_kji.shape[::-1])
    inside = np.all((idx >= 0) & (idx < shape), axis=1)
    out = np.full(len(idx), np.nan)
    i, j, k = idx[inside].T
    out[inside] = data_kji[k, j, i]
    return out


def _read_series(files: list[Path]) -> Stack:
    """The series by hand: sorted along the IOP normal, raw values rescaled to HU."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        dss = [pydicom.dcmread(f, force=True) for f in files]
    for d in dss:  # the clinical CT has no meta header: implicit VR little endian
        if "TransferSyntaxUID" not in d.file_meta:
            d.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
    iop = np.array(dss[0].ImageOrientationPatient, dtype=float)
    r, c = iop[:3], iop[3:]
    n = np.cross(r, c)
    dss.sort(key=lambda d: float(np.dot(np.array(d.ImagePositionPatient, dtype=float), n)))
    ipps = np.array([d.ImagePositionPatient for d in dss], dtype=float)
    gap = float(np.mean(np.diff(ipps @ n)))
    ps = [float(v) for v in dss[0].PixelSpacing]
    slope, intercept = float(dss[0].RescaleSlope), float(dss[0].RescaleIntercept)
    raw = np.stack([d.pixel_array for d in dss])
    template = copy.deepcopy(dss[0])
    del template.PixelData
    return Stack(
        hu=raw * slope + intercept,
        p0=ipps[0],
        directions=np.column_stack([r, c, n]),
        spacing=np.array([ps[1], ps[0], gap]),
        template=template,
        slope=slope,
        intercept=intercept,
    )


def _crop(st: Stack, j0: int, j1: int, i0: int, i1: int) -> Stack:
    p0 = st.p0 + st.directions @ (st.spacing * np.array([i0, j0, 0]))
    return Stack(
        st.hu[:, j0:j1, i0:i1], p0, st.directions, st.spacing, st.template, st.slope, st.intercept
    )


def _ds(v: float) -> str:
    return f"{v:.10g}"


def _save(ds: pydicom.Dataset, stored: np.ndarray, path: Path) -> None:
    """Write ``ds`` with ``stored`` as its 16-bit pixel data, explicit VR little endian."""
    ds.PixelData = stored.tobytes()
    ds["PixelData"].VR = "OW"
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = ds.SOPClassUID
    meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta = meta
    ds.save_as(path, enforce_file_format=True)


def _write_dicom(
    folder: Path,
    st: Stack,
    slices_hu: list[np.ndarray],
    row: np.ndarray,
    col: np.ndarray,
    ipps: list[np.ndarray],
    pixel_spacing: tuple[float, float],
) -> Path:
    """One single-frame file per slice, stored values = (HU - intercept) / slope."""
    folder.mkdir(parents=True)
    series = generate_uid()
    for k, (img, ipp) in enumerate(zip(slices_hu, ipps, strict=True)):
        ds = copy.deepcopy(st.template)
        stored = np.rint((img - st.intercept) / st.slope)
        ds.Rows, ds.Columns = img.shape
        ds.PixelRepresentation, ds.BitsAllocated, ds.BitsStored, ds.HighBit = 1, 16, 16, 15
        ds.PixelSpacing = [_ds(pixel_spacing[0]), _ds(pixel_spacing[1])]
        ds.ImageOrientationPatient = [_ds(v) for v in (*row, *col)]
        ds.ImagePositionPatient = [_ds(v) for v in ipp]
        ds.InstanceNumber = k + 1
        ds.SeriesInstanceUID = series
        ds.SOPInstanceUID = generate_uid()
        for kw in ("SliceLocation", "SmallestImagePixelValue", "LargestImagePixelValue"):
            if kw in ds:
                delattr(ds, kw)
        _save(ds, stored.astype("<i2"), folder / f"slice{k:04d}.dcm")
    return folder


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    t = math.radians(deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


@dataclass(frozen=True)
class Variant:
    path: Path
    patient_from_original: np.ndarray  # 4x4: where the variant's patient put the anatomy
    expect_source: str


def _variants(st: Stack, root: Path) -> dict[str, Variant]:
    """The stack re-written in every orientation and format; all voxels keep their place."""
    a = st.hu
    nz, ny, nx = a.shape
    r, c, n = st.directions.T
    sx, sy, sz = st.spacing
    p = st.p0
    eye = np.eye(4)
    out: dict[str, Variant] = {}
    out["axial"] = Variant(
        _write_dicom(
            root / "axial", st, list(a), r, c, [p + k * sz * n for k in range(nz)], (sy, sx)
        ),
        eye,
        "dicom",
    )
    far = p + (nx - 1) * sx * r + (ny - 1) * sy * c
    out["prone"] = Variant(
        _write_dicom(
            root / "prone",
            st,
            [s[::-1, ::-1] for s in a],
            -r,
            -c,
            [far + k * sz * n for k in range(nz)],
            (sy, sx),
        ),
        eye,
        "dicom",
    )
    top = p + (nz - 1) * sz * n
    out["coronal"] = Variant(
        _write_dicom(
            root / "coronal",
            st,
            [a[::-1, j, :] for j in range(ny)],
            r,
            -n,
            [top + j * sy * c for j in range(ny)],
            (sz, sx),
        ),
        eye,
        "dicom",
    )
    out["sagittal"] = Variant(
        _write_dicom(
            root / "sagittal",
            st,
            [a[::-1, :, i] for i in range(nx)],
            c,
            -n,
            [top + i * sx * r for i in range(nx)],
            (sz, sy),
        ),
        eye,
        "dicom",
    )
    q = _rotation(np.array([1.0, 2.0, 0.5]), 35.0)
    centre = p + st.directions @ (st.spacing * (np.array([nx, ny, nz]) - 1) / 2)
    moved = np.eye(4)
    moved[:3, :3], moved[:3, 3] = q, centre - q @ centre
    out["oblique"] = Variant(
        _write_dicom(
            root / "oblique",
            st,
            list(a),
            q @ r,
            q @ c,
            [q @ (p + k * sz * n - centre) + centre for k in range(nz)],
            (sy, sx),
        ),
        moved,
        "dicom",
    )
    lps_affine = np.eye(4)
    lps_affine[:3, :3], lps_affine[:3, 3] = st.directions * st.spacing, p
    data_ijk = a.transpose(2, 1, 0).astype(np.int16)
    img = nib.Nifti1Image(data_ijk, np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps_affine)
    img.set_sform(img.affine, code=1)
    nib.save(img, root / "stored_lps.nii.gz")
    out["nifti LPS-stored"] = Variant(root / "stored_lps.nii.gz", eye, "nifti")
    flipped = lps_affine.copy()
    flipped[:3, 0], flipped[:3, 1] = -sx * r, -sy * c
    flipped[:3, 3] = far
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ flipped
    img = nib.Nifti1Image(np.ascontiguousarray(data_ijk[::-1, ::-1, :]), ras)
    img.set_sform(ras, code=1)
    nib.save(img, root / "stored_ras.nii")
    out["nifti RAS-stored"] = Variant(root / "stored_ras.nii", eye, "nifti")
    img = nib.Nifti1Image(np.ascontiguousarray(data_ijk[::-1, ::-1, :]), None)
    img.set_qform(ras, code=1)
    img.set_sform(None, code=0)
    nib.save(img, root / "qform_only.nii")
    out["nifti qform only"] = Variant(root / "qform_only.nii", eye, "nifti")
    return out


def _markup(entry_lps: np.ndarray, target_lps: np.ndarray, system: str) -> dict:
    """A Slicer Line markup written by hand (not by the code under test)."""
    flip = _F if system == "RAS" else np.ones(3)
    return {
        "markups": [
            {
                "type": "Line",
                "coordinateSystem": system,
                "coordinateUnits": "mm",
                "controlPoints": [
                    {"label": "entry", "position": list(entry_lps * flip)},
                    {"label": "target", "position": list(target_lps * flip)},
                ],
            }
        ]
    }


def _bone_span(values: np.ndarray) -> tuple[float, float]:
    bone = np.flatnonzero(values >= BONE_HU)
    assert bone.size, "the line meets no bone"
    return bone[0] * STEP_MM, bone[-1] * STEP_MM


def _transform(m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ m[:3, :3].T + m[:3, 3]


def _check_variants(
    st: Stack, variants: dict[str, Variant], entry: np.ndarray, target: np.ndarray
) -> dict[str, tuple[float, float]]:
    """The checks of the module docstring on every variant; the export errors before/after."""
    length = float(np.linalg.norm(target - entry))
    depths = np.arange(0.0, length, STEP_MM)
    u = (target - entry) / length
    ref = st.sample(entry + depths[:, None] * u)
    has_bone = bool(np.nanmax(ref) >= BONE_HU)
    ref_span = _bone_span(ref) if has_bone else None
    errors = {}
    for name, v in variants.items():
        vol = load_volume(v.path)
        assert vol.frame_source == v.expect_source, name
        e_v, t_v = _transform(v.patient_from_original, np.stack([entry, target]))
        system = "RAS" if "RAS" in name else "LPS"
        line = slicer.path_from_markups(
            _markup(e_v, t_v, system), patient_T_image=vol.patient_T_image
        )
        pts = line.path.entry + depths[:, None] * line.path.axis
        got = _nearest(vol.data, (pts - np.array(vol.origin_mm)) / np.array(vol.spacing_mm))
        same = np.isclose(got, ref, atol=0.5) | (np.isnan(got) & np.isnan(ref))
        assert same.mean() > 0.99, f"{name}: {100 * (1 - same.mean()):.1f}% samples differ"
        if ref_span is not None:
            span = _bone_span(got)
            voxel = float(max(vol.spacing_mm))
            assert span == pytest.approx(ref_span, abs=voxel), name
        doc = slicer.path_to_markups(line.path, patient_T_image=vol.patient_T_image)
        written = np.array([cp["position"] for cp in doc["markups"][0]["controlPoints"]])
        np.testing.assert_allclose(written, np.stack([e_v, t_v]), atol=0.01, err_msg=name)
        ras = slicer.path_to_markups(
            line.path, patient_T_image=vol.patient_T_image, coordinate_system="RAS"
        )
        ras_pts = np.array([cp["position"] for cp in ras["markups"][0]["controlPoints"]])
        np.testing.assert_allclose(ras_pts * _F, np.stack([e_v, t_v]), atol=0.01, err_msg=name)
        before = slicer.path_to_markups(line.path)  # the old assumption: image frame = LPS
        old = np.array([cp["position"] for cp in before["markups"][0]["controlPoints"]])
        errors[name] = (
            float(np.max(np.linalg.norm(old - np.stack([e_v, t_v]), axis=1))),
            float(np.max(np.linalg.norm(written - np.stack([e_v, t_v]), axis=1))),
        )
    return errors


@pytest.fixture(scope="module")
def clinical_stack() -> Stack:
    files = sorted(shared_data("bonelab_clinicalCT_lowerleg").iterdir())
    st = _read_series([f for f in files if f.is_file()])
    mid = st.hu[st.hu.shape[0] // 2] >= BONE_HU
    labels, _ = ndimage.label(mid)
    biggest = np.argmax(np.bincount(labels.ravel())[1:]) + 1  # the tibia
    jc, ic = (int(v) for v in ndimage.center_of_mass(labels == biggest))
    half = 64
    return _crop(st, jc - half, jc + half, ic - half, ic + half)


def test_clinical_ct_variants_meet_the_same_bone(
    clinical_stack: Stack, tmp_path: Path, record_property: Callable[[str, object], None]
) -> None:
    st = clinical_stack
    nz, ny, nx = st.hu.shape
    centre = st.p0 + st.directions @ (st.spacing * (np.array([nx, ny, nz]) - 1) / 2)
    # across the tibia, a little oblique: near cortex, medullary canal, far cortex
    entry = centre + np.array([-45.0, -8.0, -10.0])
    target = centre + np.array([45.0, 8.0, 10.0])
    errors = _check_variants(st, _variants(st, tmp_path), entry, target)
    record_property("export_error_mm_before_after", errors)
    for name, (_before, after) in errors.items():
        assert after < 0.01, name
    # the old identity assumption is wrong by centimetres on every non-axial DICOM
    for name in ("prone", "coronal", "sagittal", "oblique", "nifti RAS-stored"):
        assert errors[name][0] > 10.0, (name, errors[name])


def test_pydicom_series_variants_round_trip(tmp_path: Path) -> None:
    from pydicom.data import get_testdata_file

    folder = Path(str(get_testdata_file("CT_small.dcm"))).parent / "dicomdirtests/98892001/CT5N"
    st = _read_series(sorted(folder.iterdir()))
    nz, ny, nx = st.hu.shape
    centre = st.p0 + st.directions @ (st.spacing * (np.array([nx, ny, nz]) - 1) / 2)
    entry = centre + np.array([-3.0, -2.0, -4.0])
    target = centre + np.array([3.0, 2.5, 4.0])
    errors = _check_variants(st, _variants(st, tmp_path), entry, target)
    assert all(after < 0.01 for _, after in errors.values())


def test_patient_T_image_matches_the_textbook_affines(
    clinical_stack: Stack, tmp_path: Path
) -> None:
    """Voxel (i, j, k) of each loaded variant sits where pydicom/nibabel arithmetic puts it."""
    variants = _variants(clinical_stack, tmp_path)
    rng = np.random.default_rng(0)
    for name, v in variants.items():
        vol = load_volume(v.path)
        nz, ny, nx = vol.shape
        ijk = rng.integers(0, [nx, ny, nz], size=(20, 3))
        image = np.array(vol.origin_mm) + ijk * np.array(vol.spacing_mm)
        got = _transform(vol.patient_T_image, image)
        if name.startswith("nifti"):
            aff = np.asarray(nib.load(v.path).affine)  # type: ignore[attr-defined]
            want = _transform(aff, ijk.astype(float)) * _F
        else:
            files = sorted(v.path.iterdir())
            dss = [pydicom.dcmread(f) for f in files]
            iop = np.array(dss[0].ImageOrientationPatient, dtype=float)
            n = np.cross(iop[:3], iop[3:])
            dss.sort(key=lambda d: float(np.dot(np.array(d.ImagePositionPatient, float), n)))
            ps = np.array(dss[0].PixelSpacing, dtype=float)
            want = np.array(
                [
                    np.array(dss[k].ImagePositionPatient, float)
                    + i * ps[1] * iop[:3]
                    + j * ps[0] * iop[3:]
                    for i, j, k in ijk
                ]
            )
        np.testing.assert_allclose(got, want, atol=1e-3, err_msg=name)
        # a rotation for DICOM; det < 0 where the stored NIfTI mirrors the patient
        det = float(np.linalg.det(vol.patient_T_image[:3, :3]))
        assert abs(abs(det) - 1.0) < 1e-6, name


def test_gantry_tilt_is_refused(clinical_stack: Stack, tmp_path: Path) -> None:
    st = _crop(clinical_stack, 0, 32, 0, 32)
    r, c, n = st.directions.T
    tilt = math.tan(math.radians(5.0))
    ipps = [st.p0 + k * st.spacing[2] * (n + tilt * c) for k in range(st.hu.shape[0])]
    folder = _write_dicom(tmp_path / "tilt", st, list(st.hu), r, c, ipps, (1.0, 1.0))
    with pytest.raises(InvalidScan, match=r"5\.00 degrees.*gantry-tilted"):
        load_volume(folder)


def test_slices_lacking_position_are_refused_by_name(clinical_stack: Stack, tmp_path: Path) -> None:
    st = _crop(clinical_stack, 0, 16, 0, 16)
    r, c, n = st.directions.T
    ipps = [st.p0 + k * st.spacing[2] * n for k in range(st.hu.shape[0])]
    folder = _write_dicom(tmp_path / "s", st, list(st.hu), r, c, ipps, (1.0, 1.0))
    for name in ("slice0003.dcm", "slice0010.dcm"):
        ds = pydicom.dcmread(folder / name)
        del ds.ImagePositionPatient
        ds.save_as(folder / name)
    with pytest.raises(InvalidScan, match=r"2 of 46 slices lack ImagePositionPatient.*slice0003"):
        load_volume(folder)


def test_nifti_pixdim_disagreeing_with_sform_warns_and_uses_sform(tmp_path: Path) -> None:
    aff = np.diag([0.5, 0.5, 2.0, 1.0])
    img = nib.Nifti1Image(np.zeros((4, 5, 6), np.int16), aff)
    img.set_sform(aff, code=2)
    img.header["pixdim"][1:4] = [1.0, 1.0, 1.0]
    nib.save(img, tmp_path / "x.nii")
    vol = load_volume(tmp_path / "x.nii")
    assert vol.spacing_mm == pytest.approx((0.5, 0.5, 2.0))
    assert any("pixdim" in w and "affine" in w for w in vol.warnings)


def test_single_slice_is_a_slab_with_a_warning(clinical_stack: Stack, tmp_path: Path) -> None:
    st = _crop(clinical_stack, 0, 16, 0, 16)
    r, c, n = st.directions.T
    folder = _write_dicom(tmp_path / "one", st, [st.hu[5]], r, c, [st.p0], (0.8, 0.8))
    vol = load_volume(folder)
    assert vol.shape == (1, 16, 16)
    assert vol.frame_source == "dicom"
    assert any("single DICOM slice" in w for w in vol.warnings)


def test_enhanced_multiframe_ct_loads_like_its_series(
    clinical_stack: Stack, tmp_path: Path
) -> None:
    """One enhanced CT file (per-frame positions) gives the same voxels and frame as the series."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    st = _crop(clinical_stack, 0, 24, 0, 20)
    r, c, n = st.directions.T
    nz = st.hu.shape[0]
    ipps = [st.p0 + k * st.spacing[2] * n for k in range(nz)]
    series = load_volume(_write_dicom(tmp_path / "series", st, list(st.hu), r, c, ipps, (0.9, 0.7)))
    ds = copy.deepcopy(st.template)
    for kw in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "SliceLocation"):
        if kw in ds:
            delattr(ds, kw)
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.2.1"  # Enhanced CT Image Storage
    ds.SOPInstanceUID = generate_uid()
    ds.Rows, ds.Columns = st.hu.shape[1:]
    ds.NumberOfFrames = nz
    ds.PixelRepresentation, ds.BitsAllocated, ds.BitsStored, ds.HighBit = 1, 16, 16, 15
    shared = Dataset()
    ori, meas, trans = Dataset(), Dataset(), Dataset()
    ori.ImageOrientationPatient = [_ds(v) for v in (*r, *c)]
    meas.PixelSpacing = ["0.9", "0.7"]
    meas.SliceThickness = _ds(st.spacing[2])
    trans.RescaleSlope, trans.RescaleIntercept, trans.RescaleType = (
        _ds(st.slope),
        _ds(st.intercept),
        "HU",
    )
    shared.PlaneOrientationSequence = Sequence([ori])
    shared.PixelMeasuresSequence = Sequence([meas])
    shared.PixelValueTransformationSequence = Sequence([trans])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    frames = []
    order = np.random.default_rng(1).permutation(nz)  # frames stored out of order
    for k in order:
        fg, pos = Dataset(), Dataset()
        pos.ImagePositionPatient = [_ds(v) for v in ipps[k]]
        fg.PlanePositionSequence = Sequence([pos])
        frames.append(fg)
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    stored = np.rint((st.hu[order] - st.intercept) / st.slope).astype("<i2")
    _save(ds, stored, tmp_path / "enhanced.dcm")
    vol = load_volume(tmp_path / "enhanced.dcm")
    np.testing.assert_array_equal(vol.data, series.data)
    assert vol.spacing_mm == pytest.approx(series.spacing_mm)
    np.testing.assert_allclose(vol.patient_T_image, series.patient_T_image, atol=1e-9)
    assert vol.origin_mm == pytest.approx(series.origin_mm)


def test_an_origin_override_keeps_the_voxels_where_the_patient_is() -> None:
    """A caller's origin_mm moves the image frame, not the anatomy: voxel (i, j, k) still maps
    to IPP_k + i sx row + j sy col (pydicom's CT5N series, read by hand)."""
    from pydicom.data import get_testdata_file

    folder = Path(str(get_testdata_file("CT_small.dcm"))).parent / "dicomdirtests/98892001/CT5N"
    st = _read_series(sorted(folder.iterdir()))
    vol = load_volume(folder, origin_mm=(1.0, 2.0, 3.0))
    assert vol.origin_mm == (1.0, 2.0, 3.0)
    ijk = np.array([[0, 0, 0], [15, 0, 2], [3, 9, 4]], dtype=float)
    got = _transform(vol.patient_T_image, np.array(vol.origin_mm) + ijk * vol.spacing_mm)
    want = st.p0 + (ijk * st.spacing) @ st.directions.T
    np.testing.assert_allclose(got, want, atol=1e-6)
