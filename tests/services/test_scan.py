"""Scan ingest (spec section 2): loaders, Otsu threshold, volume -> point cloud."""

from __future__ import annotations

import io
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np
import pydicom
import pytest
import tifffile
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian

from services import scan
from services.scan import (
    InvalidScan,
    PointCloud,
    Volume,
    load_point_cloud,
    load_scan,
    load_volume,
    otsu_threshold,
    volume_from_array,
    volume_to_cloud,
    write_point_cloud,
)

DATA = Path(__file__).resolve().parents[1] / "data"
SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
CLINICAL_CT = SHARED / "bonelab_clinicalCT_lowerleg"
CICLOPE = SHARED / "ciclope_LHDL_3155_D_4_bc" / "cropped"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared scan {path.name} not found in ../shared/data next to the repo")
    return path


# --------------------------------------------------------------------------------------------
# Synthetic DICOM
# --------------------------------------------------------------------------------------------


def write_slice(
    path: Path,
    pixels: np.ndarray,
    *,
    position: tuple[float, float, float] | None,
    instance: int | None = None,
    orientation: tuple[float, ...] = (1, 0, 0, 0, 1, 0),
    pixel_spacing: tuple[float, float] = (0.5, 0.25),
    slope: float = 1.0,
    intercept: float = -1024.0,
    modality: str = "CT",
    series: str = "1.2.826.0.1.3680043.8.498.1",
    preamble: bool = True,
) -> Path:
    """One single-frame uint16 slice; PixelSpacing is (row spacing, column spacing)."""
    uid = pydicom.uid.UID(f"1.2.826.0.1.3680043.8.498.2.{sum(path.name.encode())}")
    ds = Dataset()
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = uid
    ds.Modality = modality
    ds.SeriesInstanceUID = series
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.PixelSpacing = list(pixel_spacing)
    if position is not None:
        ds.ImagePositionPatient = list(position)
        ds.ImageOrientationPatient = list(orientation)
    if instance is not None:
        ds.InstanceNumber = instance
    ds.RescaleSlope = slope
    ds.RescaleIntercept = intercept
    ds.PixelData = np.ascontiguousarray(pixels, dtype=np.uint16).tobytes()
    if preamble:
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = uid
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds.file_meta = meta
        ds.save_as(path, enforce_file_format=True)
    else:
        pydicom.dcmwrite(path, ds, implicit_vr=True, little_endian=True)
    return path


def slice_pixels(k: int, shape: tuple[int, int] = (6, 8)) -> np.ndarray:
    """Pixels that say which slice they are (k * 100 + column)."""
    return np.tile(np.arange(shape[1], dtype=np.uint16), (shape[0], 1)) + 100 * k + 1000


@pytest.fixture
def dicom_series(tmp_path: Path) -> Path:
    """Five axial slices at z = 10, 12.5, ..., 20 mm, written in shuffled order, with
    file names and InstanceNumbers that disagree with the positions."""
    folder = tmp_path / "series"
    folder.mkdir()
    order = [3, 0, 4, 1, 2]
    for n, k in enumerate(order):
        write_slice(
            folder / f"IM{n:03d}.dcm",
            slice_pixels(k),
            position=(-5.0, 7.0, 10.0 + 2.5 * k),
            instance=10 - k,
            preamble=n % 2 == 0,
        )
    return folder


# --------------------------------------------------------------------------------------------
# DICOM
# --------------------------------------------------------------------------------------------


def test_dicom_series_orders_slices_by_position_and_applies_rescale(dicom_series: Path) -> None:
    vol = load_volume(dicom_series)
    assert vol.shape == (5, 6, 8)
    assert vol.units == "HU"
    np.testing.assert_allclose(vol.spacing_mm, (0.25, 0.5, 2.5), rtol=1e-12)
    np.testing.assert_allclose(vol.origin_mm, (-5.0, 7.0, 10.0), rtol=1e-12)
    for k in range(5):
        np.testing.assert_array_equal(vol.data[k], slice_pixels(k).astype(np.int32) - 1024)
    assert vol.data.dtype == np.int16


def test_dicom_zip_loads_like_the_folder(dicom_series: Path, tmp_path: Path) -> None:
    archive = tmp_path / "series.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(dicom_series.iterdir()):
            zf.write(f, f"study/{f.name}")
        zf.writestr("study/README.txt", "ignored")
        zf.writestr("__MACOSX/study/._IM000.dcm", b"junk")
    a, b = load_volume(dicom_series), load_volume(archive)
    np.testing.assert_array_equal(a.data, b.data)
    assert a.spacing_mm == b.spacing_mm
    assert a.origin_mm == b.origin_mm


def test_dicom_oblique_series_orders_along_the_normal(tmp_path: Path) -> None:
    # Sagittal: rows along +y, columns along -z, so the normal is row x col = (-1, 0, 0).
    for n, k in enumerate([2, 0, 1]):
        write_slice(
            tmp_path / f"s{n}.dcm",
            slice_pixels(k),
            position=(30.0 - 1.5 * k, 4.0, 9.0),
            orientation=(0, 1, 0, 0, 0, -1),
        )
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.spacing_mm[2], 1.5, rtol=1e-12)
    for k in range(3):
        assert vol.data[k, 0, 0] == 100 * k + 1000 - 1024
    # Origin is the first slice's position in the (row, col, normal) frame.
    np.testing.assert_allclose(vol.origin_mm, (4.0, -9.0, -30.0), atol=1e-12)


def test_dicom_without_positions_falls_back_to_instance_number(tmp_path: Path) -> None:
    for n, k in enumerate([1, 2, 0]):
        write_slice(tmp_path / f"x{n}.dcm", slice_pixels(k), position=None, instance=k + 1)
    with pytest.raises(InvalidScan, match="spacing_mm"):
        load_volume(tmp_path)
    vol = load_volume(tmp_path, spacing_mm=(0.25, 0.5, 2.0))
    assert [int(vol.data[k, 0, 0]) for k in range(3)] == [1000 - 1024, 1100 - 1024, 1200 - 1024]


def test_dicom_fractional_rescale_gives_float_and_non_ct_stays_raw(tmp_path: Path) -> None:
    for k in range(2):
        write_slice(
            tmp_path / f"m{k}.dcm",
            slice_pixels(k),
            position=(0.0, 0.0, 1.0 * k),
            slope=0.5,
            intercept=0.25,
            modality="MR",
        )
    vol = load_volume(tmp_path)
    assert vol.units == "raw"
    assert vol.data.dtype == np.float32
    np.testing.assert_allclose(vol.data[1], slice_pixels(1) * 0.5 + 0.25)


def test_real_ct_slices_from_fixture() -> None:
    vol = load_volume(DATA / "clinicalct_3slices")
    assert vol.shape == (3, 512, 512)
    assert vol.units == "HU"
    np.testing.assert_allclose(vol.spacing_mm, (0.84, 0.84, 3.0), rtol=1e-9)
    np.testing.assert_allclose(vol.origin_mm, (-215.0, -195.1, -1387.9), atol=1e-9)
    assert vol.data.min() >= -1024
    assert 1000 < vol.data.max() <= 3100


def test_clinical_ct_series_spacing_threshold_and_cloud_bounds() -> None:
    vol = load_volume(need(CLINICAL_CT))
    assert vol.shape == (46, 512, 512)
    assert vol.units == "HU"
    np.testing.assert_allclose(vol.spacing_mm, (0.84, 0.84, 3.0), rtol=1e-9)
    nz, ny, nx = vol.shape
    fov_x, fov_y, fov_z = vol.extent_mm()
    assert fov_x == pytest.approx(429.24)
    assert fov_z == pytest.approx(135.0)
    cloud = volume_to_cloud(vol, weighting="unit")
    assert cloud.threshold is not None
    assert 150 <= cloud.threshold <= 700
    lo, hi = cloud.bounds_mm()
    origin = np.array(vol.origin_mm)
    assert (lo >= origin - 1e-3).all()
    assert (hi <= origin + vol.extent_mm() + 1e-3).all()
    # Tibia and fibula of both legs: bone spread over most of the field, in every slice.
    assert hi[0] - lo[0] > 200
    assert hi[1] - lo[1] > 100
    assert hi[2] - lo[2] == pytest.approx(135.0, abs=1e-3)
    bone_fraction = cloud.n_points / vol.data.size
    assert 0.002 < bone_fraction < 0.1
    assert cloud.point_volume_mm3 == pytest.approx(0.84 * 0.84 * 3.0)


@pytest.mark.parametrize(
    ("mutate", "word"),
    [
        ("size", "different sizes"),
        ("gap", "non-uniform"),
        ("duplicate", "same position"),
        ("series", "series"),
        ("orientation", "orientations"),
        ("pixel", "PixelSpacing"),
    ],
)
def test_dicom_inconsistent_series_is_refused(tmp_path: Path, mutate: str, word: str) -> None:
    zs = [0.0, 1.0, 2.0, 3.0]
    if mutate == "gap":
        zs[3] = 4.0
    if mutate == "duplicate":
        zs[3] = 2.0
    tilted = (1, 0, 0, 0, 0.8, 0.6)
    for k, z in enumerate(zs):
        odd = k == 3
        write_slice(
            tmp_path / f"s{k}.dcm",
            slice_pixels(k, (7, 8) if odd and mutate == "size" else (6, 8)),
            position=(0.0, 0.0, z),
            series="1.2.3.9" if odd and mutate == "series" else "1.2.3.1",
            orientation=tilted if odd and mutate == "orientation" else (1, 0, 0, 0, 1, 0),
            pixel_spacing=(0.5, 0.3) if odd and mutate == "pixel" else (0.5, 0.25),
        )
    with pytest.raises(InvalidScan, match=word):
        load_volume(tmp_path)


def test_dicom_bad_files_are_refused(tmp_path: Path) -> None:
    good = write_slice(tmp_path / "a.dcm", slice_pixels(0), position=(0.0, 0.0, 0.0))
    (tmp_path / "notes.bin").write_bytes(b"hello, this is not a DICOM file at all" * 10)
    with pytest.raises(InvalidScan, match="not a DICOM"):
        load_volume(tmp_path)
    blob = good.read_bytes()
    truncated = tmp_path / "cut.dcm"
    truncated.write_bytes(blob[: len(blob) - 40])
    with pytest.raises(InvalidScan, match="truncated"):
        load_volume(truncated, spacing_mm=1.0)
    nodata = tmp_path / "junk.dcm"
    nodata.write_bytes(b"\x00" * 7)
    with pytest.raises(InvalidScan, match="not a DICOM"):
        load_volume(nodata)


# --------------------------------------------------------------------------------------------
# TIFF
# --------------------------------------------------------------------------------------------


def test_qim3d_tiff_needs_spacing_and_keeps_page_order() -> None:
    path = DATA / "bone_128x128x128.tif"
    with pytest.raises(InvalidScan, match="spacing_mm"):
        load_volume(path)  # the ImageJ spacing tag has no unit: not a voxel size
    vol = load_volume(path, spacing_mm=0.05)
    assert vol.shape == (128, 128, 128)
    assert vol.data.dtype == np.uint8
    assert vol.spacing_mm == (0.05, 0.05, 0.05)
    with tifffile.TiffFile(path) as tif:
        for k in (0, 57, 127):
            np.testing.assert_array_equal(vol.data[k], tif.pages[k].asarray())
    cloud = volume_to_cloud(vol, weighting="unit")
    fraction = cloud.n_points / vol.data.size
    assert 0.2 < fraction < 0.7  # a crop with cortical shell and trabeculae
    assert 60 <= (cloud.threshold or 0) <= 200


def test_ciclope_slice_folder_natural_order_and_bone_fraction() -> None:
    folder = need(CICLOPE)
    vol = load_volume(folder, spacing_mm=0.0195)
    assert vol.shape == (200, 200, 200)
    np.testing.assert_array_equal(vol.data[123], tifffile.imread(folder / "3155_D_4_bc_0123.tif"))
    cloud = volume_to_cloud(vol, weighting="unit")
    fraction = cloud.n_points / vol.data.size
    assert 0.05 < fraction < 0.4  # human trabecular bone, no cortex
    lo, hi = cloud.bounds_mm()
    np.testing.assert_allclose(hi - lo, 199 * 0.0195, atol=0.1)


def test_tiff_imagej_spacing_with_unit_is_used_unless_caller_gives_one(tmp_path: Path) -> None:
    data = np.arange(4 * 5 * 6, dtype=np.uint16).reshape(4, 5, 6)
    path = tmp_path / "stack.tif"
    tifffile.imwrite(
        path,
        data,
        imagej=True,
        resolution=(1 / 0.02, 1 / 0.03),
        metadata={"spacing": 0.05, "unit": "mm", "axes": "ZYX"},
    )
    vol = load_volume(path)
    np.testing.assert_array_equal(vol.data, data)
    np.testing.assert_allclose(vol.spacing_mm, (0.02, 0.03, 0.05), rtol=1e-4)
    assert load_volume(path, spacing_mm=(1, 2, 3)).spacing_mm == (1.0, 2.0, 3.0)
    micron = tmp_path / "um.tif"
    tifffile.imwrite(
        micron,
        data,
        imagej=True,
        resolution=(1 / 19.5, 1 / 19.5),
        metadata={"spacing": 19.5, "unit": "micron", "axes": "ZYX"},
    )
    np.testing.assert_allclose(load_volume(micron).spacing_mm, (0.0195,) * 3, rtol=1e-4)


def test_tiff_slice_folder_and_zip_sort_naturally(tmp_path: Path) -> None:
    folder = tmp_path / "slices"
    folder.mkdir()
    archive = tmp_path / "slices.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for k in range(12):
            img = np.full((3, 4), k, dtype=np.uint8)
            tifffile.imwrite(folder / f"img{k + 1}.tif", img)
            buf = io.BytesIO()
            tifffile.imwrite(buf, img)
            zf.writestr(f"stack/img{k + 1}.tiff", buf.getvalue())
    for source in (folder, archive):
        vol = load_volume(source, spacing_mm=0.5)
        assert vol.shape == (12, 3, 4)
        np.testing.assert_array_equal(vol.data[:, 0, 0], np.arange(12))


def test_tiff_bad_inputs_are_refused(tmp_path: Path) -> None:
    folder = tmp_path / "mixed"
    folder.mkdir()
    tifffile.imwrite(folder / "a1.tif", np.zeros((3, 4), np.uint8))
    tifffile.imwrite(folder / "a2.tif", np.zeros((3, 5), np.uint8))
    with pytest.raises(InvalidScan, match="different sizes"):
        load_volume(folder, spacing_mm=1)
    fake = tmp_path / "fake.tif"
    fake.write_bytes(b"this is text, not a tiff")
    with pytest.raises(InvalidScan, match="not a TIFF"):
        load_volume(fake, spacing_mm=1)
    whole = tmp_path / "whole.tif"
    tifffile.imwrite(whole, np.zeros((4, 50, 60), np.uint16), photometric="minisblack")
    cut = tmp_path / "cut.tif"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(InvalidScan, match="truncated"):
        load_volume(cut, spacing_mm=1)
    colour = tmp_path / "rgb.tif"
    tifffile.imwrite(colour, np.zeros((10, 10, 3), np.uint8), photometric="rgb")
    with pytest.raises(InvalidScan, match="colour"):
        load_volume(colour, spacing_mm=1)


# --------------------------------------------------------------------------------------------
# NumPy and NIfTI
# --------------------------------------------------------------------------------------------


def test_npy_and_npz(tmp_path: Path) -> None:
    data = np.random.default_rng(0).integers(0, 1000, size=(3, 4, 5), dtype=np.int16)
    np.save(tmp_path / "v.npy", data)
    with pytest.raises(InvalidScan, match="spacing_mm"):
        load_volume(tmp_path / "v.npy")
    vol = load_volume(tmp_path / "v.npy", spacing_mm=[0.1, 0.2, 0.3], origin_mm=(1, 2, 3))
    np.testing.assert_array_equal(vol.data, data)
    assert vol.spacing_mm == (0.1, 0.2, 0.3)
    assert vol.origin_mm == (1.0, 2.0, 3.0)

    np.savez(tmp_path / "a.npz", volume=data, spacing_mm=0.7, origin_mm=[4, 5, 6], units="HU")
    vol = load_volume(tmp_path / "a.npz")
    assert vol.spacing_mm == (0.7, 0.7, 0.7)
    assert vol.origin_mm == (4.0, 5.0, 6.0)
    assert vol.units == "HU"
    assert load_volume(tmp_path / "a.npz", spacing_mm=2).spacing_mm == (2.0, 2.0, 2.0)
    np.savez_compressed(tmp_path / "only.npz", scan=data)
    np.testing.assert_array_equal(load_volume(tmp_path / "only.npz", spacing_mm=1).data, data)
    # Without a suffix the content decides (as for an upload saved under a bare name).
    (tmp_path / "only.npz").rename(tmp_path / "upload")
    np.testing.assert_array_equal(load_volume(tmp_path / "upload", spacing_mm=1).data, data)
    (tmp_path / "v.npy").rename(tmp_path / "upload2")
    np.testing.assert_array_equal(load_volume(tmp_path / "upload2", spacing_mm=1).data, data)


def test_two_d_array_is_one_slice_and_bool_becomes_uint8(tmp_path: Path) -> None:
    np.save(tmp_path / "s.npy", np.eye(4, dtype=bool))
    vol = load_volume(tmp_path / "s.npy", spacing_mm=1)
    assert vol.shape == (1, 4, 4)
    assert vol.data.dtype == np.uint8


def test_a_list_of_points_saved_as_npy_is_refused_not_taken_for_a_slice(tmp_path: Path) -> None:
    """An (N, 3) array of coordinates is not an image of N x 3 pixels: reconstructing it as
    one slice would make a bone of nonsense (an upload of 23 M points gave 41 M "voxels")."""
    pts = np.random.default_rng(0).uniform(0, 10, (5000, 3)).astype(np.float32)
    np.save(tmp_path / "cloud.npy", pts)
    with pytest.raises(InvalidScan, match=r"shape \(5000, 3\) is a list of 5000 points.*\.ply"):
        load_volume(tmp_path / "cloud.npy", spacing_mm=0.05)
    # a narrow real image (a 64-row strip of 3 pixels) and a 3-D volume are still images
    strip = _saved(tmp_path / "strip.npy", np.ones((64, 3)))
    assert load_volume(strip, spacing_mm=1).shape == (1, 64, 3)
    stack = _saved(tmp_path / "stack.npy", np.ones((2, 5000, 3)))
    assert load_volume(stack, spacing_mm=1).shape == (2, 5000, 3)


def test_nifti_transposed_to_zyx_with_header_spacing(tmp_path: Path) -> None:
    xyz = np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4)  # (x, y, z)
    affine = np.diag([0.1, 0.2, 0.3, 1.0])
    affine[:3, 3] = (5.0, -6.0, 7.5)
    path = tmp_path / "v.nii.gz"
    nib.save(nib.Nifti1Image(xyz, affine), path)
    vol = load_volume(path)
    assert vol.shape == (4, 3, 2)
    assert vol.data[3, 2, 1] == xyz[1, 2, 3]
    np.testing.assert_allclose(vol.spacing_mm, (0.1, 0.2, 0.3), rtol=1e-7)
    np.testing.assert_allclose(vol.origin_mm, (5.0, -6.0, 7.5), rtol=1e-7)
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(path.read_bytes()[:60])
    with pytest.raises(InvalidScan, match="NIfTI"):
        load_volume(cut)


def test_bonelab_nifti_fixture() -> None:
    vol = load_volume(DATA / "test25a.nii")
    assert vol.shape == (25, 25, 25)
    assert vol.spacing_mm == (0.034, 0.034, 0.034)
    raw = np.asarray(nib.load(DATA / "test25a.nii").dataobj)  # type: ignore[attr-defined]
    np.testing.assert_array_equal(vol.data, raw.transpose(2, 1, 0))
    cloud = volume_to_cloud(vol, weighting="unit")
    assert cloud.threshold == 64.0  # values {0, 127}: midway, every non-zero voxel is bone
    assert cloud.n_points == int(np.count_nonzero(raw))


# --------------------------------------------------------------------------------------------
# Bad input of every kind
# --------------------------------------------------------------------------------------------


def _object_npy(path: Path) -> Path:
    np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    return path


def _huge_header_npy(path: Path) -> Path:
    with path.open("wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "|u1", "fortran_order": False, "shape": (2000, 2000, 1000)}
        )
    return path


def _truncated_npy(path: Path) -> Path:
    np.save(path, np.zeros((10, 10, 10), np.float32))
    path.write_bytes(path.read_bytes()[:-100])
    return path


def _write(path: Path, blob: bytes) -> Path:
    path.write_bytes(blob)
    return path


def _saved(path: Path, array: np.ndarray) -> Path:
    np.save(path, array)
    return path


def _zip_with(path: Path, name: str) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(name, b"x")
    return path


@pytest.mark.parametrize(
    ("make", "word"),
    [
        (lambda d: d / "missing.npy", "does not exist"),
        (lambda d: _write(d / "empty.npy", b""), "empty"),
        (lambda d: _truncated_npy(d / "t.npy"), "truncated"),
        (lambda d: _object_npy(d / "o.npy"), "pickled"),
        (lambda d: _huge_header_npy(d / "huge.npy"), "voxels"),
        (lambda d: _saved(d / "s.npy", np.array(["a", "b"])), "non-numeric"),
        (lambda d: _saved(d / "c.npy", np.ones((2, 2), complex)), "non-numeric"),
        (lambda d: _saved(d / "n.npy", np.full((2, 2, 2), np.nan)), "NaN"),
        (lambda d: _saved(d / "i.npy", np.array([0, np.inf, 1])), "1-D"),
        (lambda d: _saved(d / "4.npy", np.zeros((2, 2, 2, 2))), "4-D"),
        (lambda d: _saved(d / "z.npy", np.zeros((0, 3, 3))), "empty"),
        (lambda d: _write(d / "e.zip", b"PK\x05\x06" + b"\0" * 18), "empty"),
        (lambda d: _write(d / "bad.zip", b"PK\x03\x04garbage"), "zip"),
        (lambda d: _zip_with(d / "up.zip", "../../etc/evil.dcm"), "unsafe"),
        (lambda d: _zip_with(d / "abs.zip", "/abs/slice.tif"), "unsafe"),
        (lambda d: _write(d / "what.bin", b"\xff" * 600), "unrecognised"),
        (lambda d: _write(d / "c.ply", b"ply\n"), "point cloud"),
    ],
)
def test_bad_volume_inputs_raise_invalid_scan(
    tmp_path: Path, make: Callable[[Path], Path], word: str
) -> None:
    path = make(tmp_path)
    with pytest.raises(InvalidScan, match=word):
        load_volume(path, spacing_mm=1.0)


def test_npz_with_several_arrays_or_bad_spacing_is_refused(tmp_path: Path) -> None:
    np.savez(tmp_path / "two.npz", a=np.zeros((2, 2, 2)), b=np.zeros((2, 2, 2)))
    with pytest.raises(InvalidScan, match="several arrays"):
        load_volume(tmp_path / "two.npz", spacing_mm=1)
    np.savez(tmp_path / "sp.npz", volume=np.zeros((2, 2, 2)), spacing_mm=[1.0, -1.0, 1.0])
    with pytest.raises(InvalidScan, match="> 0"):
        load_volume(tmp_path / "sp.npz")
    np.savez(tmp_path / "none.npz", spacing_mm=1.0)
    with pytest.raises(InvalidScan, match="no array"):
        load_volume(tmp_path / "none.npz")


@pytest.mark.parametrize(
    ("spacing", "word"),
    [
        (0.0, "> 0"),
        ((1.0, -0.5, 1.0), "> 0"),
        (float("nan"), "finite"),
        ((1.0, float("inf"), 1.0), "finite"),
        ((1.0, 2.0), "three numbers"),
        ("1.0", "number"),
    ],
)
def test_bad_spacing_is_refused(tmp_path: Path, spacing: object, word: str) -> None:
    np.save(tmp_path / "v.npy", np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(InvalidScan, match=word):
        load_volume(tmp_path / "v.npy", spacing_mm=spacing)  # type: ignore[arg-type]
    with pytest.raises(InvalidScan, match=word):
        volume_from_array(np.zeros((2, 2, 2)), spacing_mm=spacing)  # type: ignore[arg-type]


def test_too_many_voxels_refused_before_allocation(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(scan.volume, "MAX_VOXELS", 100)
    with pytest.raises(InvalidScan, match="voxels"):
        volume_from_array(np.zeros((5, 5, 5)), spacing_mm=1)
    with pytest.raises(InvalidScan, match="voxels"):
        load_volume(DATA / "bone_128x128x128.tif", spacing_mm=1)


# --------------------------------------------------------------------------------------------
# Otsu
# --------------------------------------------------------------------------------------------


def brute_force_otsu(values: np.ndarray, candidates: np.ndarray) -> float:
    """The candidate t maximising w0 w1 (m0 - m1)^2 for classes < t and >= t; on a plateau
    of equal scores (a gap without values) the middle candidate of the plateau."""
    v = values.astype(np.float64).ravel()
    scores = []
    for t in candidates:
        low, high = v[v < t], v[v >= t]
        ok = low.size and high.size
        scores.append(low.size * high.size * (low.mean() - high.mean()) ** 2 if ok else -1.0)
    score = np.array(scores)
    first = int(np.argmax(score))
    last = first
    while last + 1 < len(score) and score[last + 1] >= score[first] * (1 - 1e-12):
        last += 1
    return float(candidates[(first + last) // 2])


def test_otsu_integer_values_match_brute_force_exactly() -> None:
    rng = np.random.default_rng(0)
    values = (
        np.concatenate([rng.normal(60, 12, 700), rng.normal(170, 20, 300)])
        .clip(0, 255)
        .astype(np.uint8)
    )
    t = otsu_threshold(values)
    assert t == brute_force_otsu(values, np.arange(1, 256))
    assert t.is_integer()


def test_otsu_float_values_match_brute_force_on_bin_edges() -> None:
    rng = np.random.default_rng(1)
    values = np.concatenate([rng.normal(-1.0, 0.3, 500), rng.normal(2.0, 0.5, 500)])
    t = otsu_threshold(values, bins=64)
    edges = np.linspace(values.min(), values.max(), 65)
    centres = np.searchsorted(edges, values, side="right").clip(1, 64) - 1
    binned = 0.5 * (edges[centres] + edges[centres + 1])  # the values Otsu sees
    assert t == pytest.approx(brute_force_otsu(binned, edges[1:-1]), abs=1e-12)


def test_otsu_symmetric_bimodal_lands_midway() -> None:
    rng = np.random.default_rng(2)
    values = np.concatenate([rng.normal(1000, 50, 50_000), rng.normal(3000, 50, 50_000)])
    assert otsu_threshold(values.astype(np.uint16)) == pytest.approx(2000, abs=60)
    assert otsu_threshold(values) == pytest.approx(2000, abs=60)


def test_otsu_wide_integer_range_groups_bins_and_stays_integer() -> None:
    values = np.array([0] * 10 + [1] * 10 + [60000] * 10 + [60001] * 10, dtype=np.uint16)
    t = otsu_threshold(values)
    assert t.is_integer()
    assert 2 <= t <= 60000
    assert np.count_nonzero(values >= t) == 20


def test_otsu_above_and_degenerate_cases() -> None:
    values = np.array([-1000] * 50 + [40] * 30 + [45] * 5 + [900] * 10 + [1000] * 5, np.int16)
    assert otsu_threshold(values) < -200
    assert 45 < otsu_threshold(values, above=-200) <= 900
    with pytest.raises(InvalidScan, match="two intensity levels"):
        otsu_threshold(np.full(10, 7, np.uint8))
    with pytest.raises(InvalidScan, match="no value above"):
        otsu_threshold(np.zeros(10), above=5.0)
    with pytest.raises(InvalidScan, match="no values"):
        otsu_threshold(np.array([], np.float32))


# --------------------------------------------------------------------------------------------
# Volume -> point cloud
# --------------------------------------------------------------------------------------------


def test_voxel_centres_are_exact() -> None:
    data = np.zeros((3, 4, 5), dtype=np.uint16)
    voxels = [(0, 0, 0), (1, 2, 3), (2, 3, 4), (2, 0, 1)]  # (k, j, i)
    for n, (k, j, i) in enumerate(voxels):
        data[k, j, i] = 100 + n
    vol = volume_from_array(data, spacing_mm=(0.5, 0.25, 2.0), origin_mm=(-10.0, 3.0, 100.0))
    cloud = volume_to_cloud(vol, threshold=100, weighting="unit")
    assert cloud.points_mm.dtype == np.float32
    assert cloud.points_mm.shape == (4, 3)
    expected = np.array(
        [(-10.0 + i * 0.5, 3.0 + j * 0.25, 100.0 + k * 2.0) for k, j, i in sorted(voxels)]
    )
    np.testing.assert_allclose(cloud.points_mm, expected, rtol=0, atol=1e-5)
    assert cloud.weights is None
    assert cloud.threshold == 100.0
    assert cloud.point_volume_mm3 == pytest.approx(0.25)
    # "at or above": 101 keeps three voxels, 100.5 on an integer volume is the same as 101.
    assert volume_to_cloud(vol, threshold=101, weighting="unit").n_points == 3
    assert volume_to_cloud(vol, threshold=100.5, weighting="unit").n_points == 3


def test_intensity_weights_are_value_over_threshold() -> None:
    data = np.array([[[0.0, 2.0], [3.0, 9.0]]], dtype=np.float32)
    cloud = volume_to_cloud(
        volume_from_array(data, spacing_mm=1), threshold=2.0, weighting="intensity"
    )
    assert cloud.weights is not None
    assert cloud.weights.dtype == np.float32
    np.testing.assert_allclose(cloud.weights, [1.0, 1.5, 4.5])
    with pytest.raises(InvalidScan, match="threshold > 0"):
        volume_to_cloud(volume_from_array(data, spacing_mm=1), threshold=0.0, weighting="intensity")


def test_slabbed_reconstruction_matches_argwhere(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(scan.reconstruct, "_SLAB_VOXELS", 700)  # many slabs, some empty
    rng = np.random.default_rng(3)
    data = rng.integers(0, 1000, size=(23, 17, 19)).astype(np.int32)
    data[5:9] = 0
    vol = volume_from_array(data, spacing_mm=(0.3, 0.4, 0.5), origin_mm=(1, 2, 3))
    cloud = volume_to_cloud(vol, threshold=850.0, weighting="intensity")
    kji = np.argwhere(data >= 850)
    expected = np.array([1, 2, 3]) + kji[:, ::-1] * np.array([0.3, 0.4, 0.5])
    np.testing.assert_allclose(cloud.points_mm, expected, atol=1e-5)
    assert cloud.weights is not None
    np.testing.assert_allclose(cloud.weights, data[data >= 850] / 850.0, rtol=1e-6)


def test_hu_volume_default_threshold_separates_bone_from_soft_tissue() -> None:
    rng = np.random.default_rng(4)
    shape = (20, 40, 40)
    tissue = rng.choice([-1000, 40, 1100], size=shape, p=[0.6, 0.3, 0.1])
    data = (tissue + rng.normal(0, 30, shape)).astype(np.int16)
    raw = volume_to_cloud(volume_from_array(data, spacing_mm=1), weighting="unit")
    assert raw.threshold is not None
    assert raw.threshold < -200
    hu = volume_to_cloud(volume_from_array(data, spacing_mm=1, units="HU"), weighting="unit")
    assert hu.threshold is not None
    assert 200 < hu.threshold < 900
    assert hu.n_points == pytest.approx(0.1 * data.size, rel=0.05)


@pytest.mark.parametrize(
    ("volume", "kwargs", "word"),
    [
        (
            Volume(np.zeros((2, 2, 2), np.uint8), (1.0, 1.0, 1.0)),
            {"threshold": 1, "weighting": "unit"},
            "no voxel",
        ),
        (Volume(np.full((2, 2, 2), np.nan), (1.0, 1.0, 1.0)), {"threshold": 1}, "NaN"),
        (Volume(np.ones((2, 2, 2)), (1.0, 0.0, 1.0)), {"threshold": 1}, "> 0"),
        (Volume(np.ones((2, 2)), (1.0, 1.0, 1.0)), {"threshold": 1}, "3-D"),
        (Volume(np.ones((2, 2, 2)), (1.0, 1.0, 1.0)), {"threshold": float("nan")}, "finite"),
        (Volume(np.ones((2, 2, 2)), (1.0, 1.0, 1.0)), {}, "two intensity levels"),
        (
            Volume(np.ones((2, 2, 2)), (1.0, 1.0, 1.0)),
            {"threshold": 1, "weighting": "x"},
            "weighting",
        ),
    ],
)
def test_bad_reconstruction_inputs_raise(volume: Volume, kwargs: dict[str, Any], word: str) -> None:
    with pytest.raises(InvalidScan, match=word):
        volume_to_cloud(volume, **kwargs)


def test_reconstruction_memory_stays_lean() -> None:
    rng = np.random.default_rng(5)
    data = rng.integers(0, 1000, size=(128, 256, 256), dtype=np.uint16)
    vol = volume_from_array(data, spacing_mm=0.1)
    tracemalloc.start()
    try:
        cloud = volume_to_cloud(vol, threshold=850, weighting="unit")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    output = cloud.points_mm.nbytes
    assert cloud.n_points == pytest.approx(0.15 * data.size, rel=0.02)
    # The output plus temporaries bounded by the slab size (~1 M voxels), not the volume's.
    assert peak - output < 16e6
    assert peak < 2 * data.nbytes


# --------------------------------------------------------------------------------------------
# Point clouds
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_point_cloud_round_trip(tmp_path: Path, suffix: str) -> None:
    rng = np.random.default_rng(6)
    pts = rng.uniform(-50, 50, (500, 3)).astype(np.float32)
    w = rng.uniform(1, 3, 500).astype(np.float32)
    path = tmp_path / f"c{suffix}"
    write_point_cloud(PointCloud(pts, w), path)
    back = load_point_cloud(path, point_volume_mm3=0.001)
    np.testing.assert_array_equal(back.points_mm, pts)
    assert back.points_mm.dtype == np.float32
    assert back.weights is not None
    np.testing.assert_array_equal(back.weights, w)
    assert back.point_volume_mm3 == 0.001
    assert back.threshold is None
    scan_cloud = load_scan(path)
    assert isinstance(scan_cloud, PointCloud)
    assert scan_cloud.weights is not None


def test_load_scan_dispatches(tmp_path: Path) -> None:
    np.save(tmp_path / "v.npy", np.zeros((2, 3, 4), np.uint8))
    assert isinstance(load_scan(tmp_path / "v.npy", spacing_mm=1.0), Volume)
    write_point_cloud(PointCloud(np.zeros((3, 3), np.float32)), tmp_path / "p.ply")
    cloud = load_scan(tmp_path / "p.ply", spacing_mm=1.0)
    assert isinstance(cloud, PointCloud)
    assert cloud.n_points == 3
    assert cloud.weights is None


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
@pytest.mark.parametrize("ascii", [False, True])
def test_truncated_point_cloud_is_refused(tmp_path: Path, suffix: str, ascii: bool) -> None:
    # open3d itself fills the missing records with zeros or leftovers and only prints a warning
    pts = np.random.default_rng(7).random((100, 3)).astype(np.float32)
    good = tmp_path / f"g{suffix}"
    write_point_cloud(PointCloud(pts), good, ascii=ascii)
    np.testing.assert_allclose(load_point_cloud(good).points_mm, pts, atol=1e-6)
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size * 2 // 3])
    with pytest.raises(InvalidScan, match="truncated"):
        load_point_cloud(cut)


def test_bad_point_cloud_files_are_refused(tmp_path: Path) -> None:
    good = tmp_path / "g.ply"
    write_point_cloud(PointCloud(np.zeros((4, 3), np.float32)), good)
    (tmp_path / "e.ply").write_bytes(b"")
    with pytest.raises(InvalidScan, match="empty"):
        load_point_cloud(tmp_path / "e.ply")
    (tmp_path / "t.ply").write_bytes(b"not a ply file\n")
    with pytest.raises(InvalidScan, match="not a PLY"):
        load_point_cloud(tmp_path / "t.ply")
    (tmp_path / "t.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(InvalidScan, match="not a PCD"):
        load_point_cloud(tmp_path / "t.pcd")
    with pytest.raises(InvalidScan, match="does not exist"):
        load_point_cloud(tmp_path / "nope.ply")
    with pytest.raises(InvalidScan, match="point_volume_mm3"):
        load_point_cloud(good, point_volume_mm3=-1.0)
    with pytest.raises(InvalidScan, match="empty"):
        write_point_cloud(PointCloud(np.zeros((0, 3), np.float32)), tmp_path / "z.ply")


@pytest.mark.parametrize("ascii", [False, True])
def test_ply_written_by_open3d_reads_back(tmp_path: Path, ascii: bool) -> None:
    """Clouds stored before PLY moved to plyfile were written by open3d: they still load."""
    import open3d as o3d

    pts = np.random.default_rng(8).uniform(-20, 20, (300, 3)).astype(np.float32)
    w = np.linspace(0.1, 1.0, 300, dtype=np.float32)
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor.from_numpy(pts)
    pc.point.weights = o3d.core.Tensor.from_numpy(w.reshape(-1, 1))
    assert o3d.t.io.write_point_cloud(str(tmp_path / "o.ply"), pc, write_ascii=ascii)
    back = load_point_cloud(tmp_path / "o.ply")
    # open3d writes ASCII coordinates with 4 decimals (<= 5e-5 mm off); binary is exact
    np.testing.assert_allclose(back.points_mm, pts, atol=6e-5 if ascii else 0)
    assert back.weights is not None
    np.testing.assert_allclose(back.weights, w, atol=6e-5 if ascii else 0)
