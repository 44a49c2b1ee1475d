"""Every file of pydicom's and nibabel's own test data: loaded, or refused with a message.

No exception other than :class:`InvalidScan` (the app's 4xx) may escape the loader, and the
compressed transfer syntaxes clinical archives use decode to the same voxels as their
uncompressed twin.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import nibabel
import numpy as np
import pydicom
import pytest
import tifffile

from services.scan import InvalidScan, Volume, load_scan, load_volume

PYDICOM_DATA = Path(pydicom.__file__).parent / "data" / "test_files"
NIBABEL_DATA = Path(nibabel.__file__).parent / "tests" / "data"


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


@pytest.mark.parametrize("root", [PYDICOM_DATA, NIBABEL_DATA], ids=["pydicom", "nibabel"])
def test_every_test_file_loads_or_is_refused_with_a_message(root: Path) -> None:
    files = _files(root)
    assert len(files) > 50, f"{root.name}: test data not installed"
    loaded, refused = [], []
    for f in files:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pydicom/nibabel warn about odd headers
            try:
                v = load_scan(f, spacing_mm=1.0)
            except InvalidScan as exc:
                msg = str(exc)
                assert len(msg) > 15, (f, msg)
                assert "Traceback" not in msg, (f, msg)
                refused.append(f.name)
                continue
        if isinstance(v, Volume):
            assert v.data.ndim == 3, f
            assert v.data.size > 0, f
            assert np.isfinite(v.patient_T_image).all(), f
        loaded.append(f.name)
    # what must load: the single-frame greyscale images in every encoding pydicom ships
    if root == PYDICOM_DATA:
        for name in (
            "CT_small.dcm",
            "MR_small.dcm",
            "MR_small_RLE.dcm",
            "MR_small_jp2klossless.dcm",
            "MR_small_jpeg_ls_lossless.dcm",
            "MR_small_bigendian.dcm",
            "JPGExtended.dcm",
            "693_J2KI.dcm",
            "image_dfl.dcm",
        ):
            assert name in loaded, name
    else:
        for name in ("anatomical.nii", "standard.nii.gz", "reoriented_anat_moved.nii"):
            assert name in loaded, name


def test_lossless_syntaxes_decode_to_the_uncompressed_voxels() -> None:
    plain = load_volume(PYDICOM_DATA / "MR_small.dcm")
    for name in ("MR_small_RLE.dcm", "MR_small_jp2klossless.dcm", "MR_small_jpeg_ls_lossless.dcm"):
        v = load_volume(PYDICOM_DATA / name)
        np.testing.assert_array_equal(v.data, plain.data, err_msg=name)
        np.testing.assert_allclose(v.patient_T_image, plain.patient_T_image)


def test_bad_number_of_frames_is_named() -> None:
    with pytest.raises(InvalidScan, match=r"NumberOfFrames is not a whole number \('1A'\)"):
        load_volume(PYDICOM_DATA / "badVR.dcm")


def test_a_missing_decoder_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    from pydicom.pixels import get_decoder
    from pydicom.uid import JPEG2000Lossless

    decoder = get_decoder(JPEG2000Lossless)
    monkeypatch.setattr(type(decoder), "is_available", property(lambda self: False))
    with pytest.raises(InvalidScan, match="the server lacks a decoder for JPEG 2000"):
        load_volume(PYDICOM_DATA / "MR_small_jp2klossless.dcm")


def test_multiframe_without_positions_is_refused() -> None:
    with pytest.raises(InvalidScan, match="multi-frame DICOM .15 frames. without per-frame"):
        load_volume(PYDICOM_DATA / "rtdose.dcm")


def test_cifti_is_refused_not_crashed() -> None:
    with pytest.raises(InvalidScan, match="not a NIfTI-1/2 volume"):
        load_volume(NIBABEL_DATA / "row_major.dconn.nii")


@pytest.mark.parametrize("compression", ["zstd", "lzw", "deflate", "jpeg"])
def test_compressed_tiff_decodes(tmp_path: Path, compression: str) -> None:
    rng = np.random.default_rng(0)
    data = (rng.random((3, 24, 24)) * 200).astype(np.uint8)
    tifffile.imwrite(tmp_path / "s.tif", data, compression=compression, photometric="minisblack")
    v = load_volume(tmp_path / "s.tif", spacing_mm=0.5)
    tol = 8 if compression == "jpeg" else 0  # lossy
    assert np.abs(v.data.astype(int) - data).max() <= tol


def test_ome_tiff_physical_size_gives_the_spacing(tmp_path: Path) -> None:
    data = np.zeros((4, 8, 8), np.uint16)
    meta = {"axes": "ZYX", "PhysicalSizeX": 19.5, "PhysicalSizeY": 20.0, "PhysicalSizeZ": 39.0}
    tifffile.imwrite(tmp_path / "x.ome.tif", data, ome=True, metadata=meta)
    v = load_volume(tmp_path / "x.ome.tif")
    assert v.spacing_mm == pytest.approx((0.0195, 0.020, 0.039))
    assert v.frame_source == "assumed"


@pytest.mark.parametrize("syntax", ["JPEG2000Lossless", "RLELossless"])
def test_a_real_ct_series_compressed_loads_voxel_for_voxel(tmp_path: Path, syntax: str) -> None:
    """The clinical CT slices re-encoded by pydicom (openjpeg / rle plugins) load identically."""
    import pydicom.uid

    src = Path(__file__).parents[1] / "data" / "clinicalct_3slices"
    for f in sorted(src.iterdir()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = pydicom.dcmread(f, force=True)
        if "TransferSyntaxUID" not in ds.file_meta:  # these files have no meta header
            ds.file_meta.TransferSyntaxUID = pydicom.uid.ImplicitVRLittleEndian
        ds.compress(getattr(pydicom.uid, syntax))
        ds.save_as(tmp_path / f.name, enforce_file_format=True)
    plain, packed = load_volume(src), load_volume(tmp_path)
    np.testing.assert_array_equal(packed.data, plain.data)
    np.testing.assert_allclose(packed.patient_T_image, plain.patient_T_image)
    assert packed.spacing_mm == plain.spacing_mm
