"""Slice geometry, sampling and window/level (services/slices.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services import slices
from services.scan import load_volume
from services.slices import (
    ImageGrid,
    ImageStats,
    InvalidSlice,
    Window,
    apply_window,
    downsample2,
    halved_grid,
    image_stats,
    inline_plane,
    orthogonal_plane,
    path_frame,
    probe_plane,
    sample_plane,
    window_preset,
)
from tests.conftest import shared_data

GRID = ImageGrid(shape=(40, 50, 60), spacing_mm=(0.5, 0.4, 0.8), origin_mm=(-3.0, 2.0, 10.0))
COEF = np.array([1.5, -2.0, 0.75])  # intensity = COEF . p_mm + 7 (linear: exact under order 1)


def _voxel_mm(grid: ImageGrid) -> np.ndarray:
    """(nz, ny, nx, 3) image-frame positions of the voxel centres."""
    nz, ny, nx = grid.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    idx = np.stack([i, j, k], axis=-1).astype(float)
    return np.asarray(grid.origin_mm) + idx * np.asarray(grid.spacing_mm)


@pytest.fixture(scope="module")
def linear_volume() -> np.ndarray:
    return (_voxel_mm(GRID) @ COEF + 7.0).astype(np.float32)


def _pixels_mm(plane: slices.PlaneGeometry) -> np.ndarray:
    rows, cols = np.mgrid[0 : plane.height_px, 0 : plane.width_px]
    return plane.origin_mm + cols[..., None] * plane.u_mm + rows[..., None] * plane.v_mm


def _inside(grid: ImageGrid, p_mm: np.ndarray) -> np.ndarray:
    lo, hi = grid.bounds_mm()
    return np.all((p_mm >= lo) & (p_mm <= hi), axis=-1)


ENTRY = np.array([2.0, 8.0, 18.0])
TARGET = np.array([20.0, 16.0, 34.0])


@pytest.mark.parametrize(
    "make",
    [
        lambda: orthogonal_plane(GRID, "axial", position_mm=23.3, width_px=64, height_px=48),
        lambda: orthogonal_plane(GRID, "coronal", position_mm=9.1, width_px=64, height_px=64),
        lambda: orthogonal_plane(GRID, "sagittal", position_mm=5.0, width_px=40, height_px=70),
        lambda: inline_plane(GRID, ENTRY, TARGET, angle_deg=0, width_px=80, height_px=40),
        lambda: inline_plane(GRID, ENTRY, TARGET, angle_deg=37, width_px=80, height_px=40),
        lambda: probe_plane(GRID, ENTRY, TARGET, depth_mm=6.0, angle_deg=-20, field_mm=12),
    ],
    ids=["axial", "coronal", "sagittal", "inline0", "inline37", "probe"],
)
def test_sampled_values_are_the_volume_at_each_pixel_position(linear_volume, make):
    plane = make()
    before = linear_volume.copy()
    values = sample_plane(linear_volume, GRID, plane)
    np.testing.assert_array_equal(linear_volume, before)  # the volume is read, never written
    p = _pixels_mm(plane)
    truth = p @ COEF + 7.0
    inside = _inside(GRID, p)
    assert inside.mean() > 0.2, "the test plane should cross the volume"
    np.testing.assert_allclose(values[inside], truth[inside], atol=2e-3)
    lo, hi = GRID.bounds_mm()
    far = np.any(
        (p < lo - np.asarray(GRID.spacing_mm)) | (p > hi + np.asarray(GRID.spacing_mm)), axis=-1
    )
    assert np.isnan(values[far]).all()


def test_axial_slice_at_voxel_resolution_is_the_stored_slice():
    rng = np.random.default_rng(0)
    data = rng.integers(-1000, 3000, size=GRID.shape).astype(np.int16)
    nz, ny, nx = GRID.shape
    k = 17
    z = GRID.origin_mm[2] + k * GRID.spacing_mm[2]
    plane = orthogonal_plane(
        GRID, "axial", position_mm=z, width_px=nx, height_px=ny, pixel_mm=GRID.spacing_mm[0]
    )
    # pixel_mm is sx, the rows step sx too: compare on the rows that land on voxel rows
    values = sample_plane(data, GRID, plane, order=0)
    p = _pixels_mm(plane)
    j = np.rint((p[..., 1] - GRID.origin_mm[1]) / GRID.spacing_mm[1]).astype(int)
    i = np.rint((p[..., 0] - GRID.origin_mm[0]) / GRID.spacing_mm[0]).astype(int)
    ok = (j >= 0) & (j < ny) & (i >= 0) & (i < nx)
    np.testing.assert_array_equal(values[ok], data[k][j[ok], i[ok]])
    assert ok.mean() > 0.75


def test_default_orthogonal_plane_shows_the_whole_volume_centred():
    plane = orthogonal_plane(GRID, "coronal", width_px=100, height_px=100)
    lo, hi = GRID.bounds_mm()
    corners = np.array([[lo[0], 0, lo[2]], [hi[0], 0, hi[2]]])
    px, _ = plane.to_pixel(corners)
    assert np.all(px >= -0.5)
    assert np.all(px <= 99.5)
    np.testing.assert_allclose(plane.to_mm(49.5, 49.5), GRID.centre_mm(), atol=1e-9)


def test_inline_plane_puts_the_path_on_the_middle_row_left_to_right():
    plane = inline_plane(GRID, ENTRY, TARGET, width_px=301, height_px=101, margin_mm=5)
    length = np.linalg.norm(TARGET - ENTRY)
    px, dist = plane.to_pixel(np.array([ENTRY, TARGET]))
    np.testing.assert_allclose(dist, 0, atol=1e-9)
    np.testing.assert_allclose(px[:, 1], 50, atol=1e-9)
    np.testing.assert_allclose(px[0, 0], 5 / plane.pixel_mm, atol=1e-9)
    np.testing.assert_allclose((px[1, 0] - px[0, 0]) * plane.pixel_mm, length, rtol=1e-12)
    np.testing.assert_allclose((length + 10) / plane.pixel_mm, 300, rtol=1e-12)
    np.testing.assert_allclose(plane.u_mm @ plane.v_mm, 0, atol=1e-12)


def test_inline_views_rotate_about_the_path():
    d, e1, e2 = path_frame(ENTRY, TARGET)
    np.testing.assert_allclose(np.cross(e1, e2), d, atol=1e-12)
    a = inline_plane(GRID, ENTRY, TARGET, angle_deg=0)
    b = inline_plane(GRID, ENTRY, TARGET, angle_deg=90)
    c = inline_plane(GRID, ENTRY, TARGET, angle_deg=180)
    np.testing.assert_allclose(a.normal @ b.normal, 0, atol=1e-12)
    np.testing.assert_allclose(a.v_mm, -c.v_mm, atol=1e-12)
    for p in (a, b, c):
        np.testing.assert_allclose(p.u_mm / p.pixel_mm, d, atol=1e-12)


def test_probe_plane_is_normal_to_the_path_and_centred_on_it():
    depth = 7.5
    plane = probe_plane(GRID, ENTRY, TARGET, depth_mm=depth, width_px=65, height_px=65, field_mm=16)
    d, _, _ = path_frame(ENTRY, TARGET)
    np.testing.assert_allclose(abs(plane.normal @ d), 1, atol=1e-12)
    np.testing.assert_allclose(plane.to_mm(32, 32), ENTRY + depth * d, atol=1e-9)
    np.testing.assert_allclose(plane.pixel_mm, 16 / 64)


def test_a_bright_rod_along_the_path_shows_on_the_inline_row_and_the_probe_centre():
    """Truth: a 1 mm radius rod of 1000 on a noisy background of 0 along an oblique path."""
    rng = np.random.default_rng(0)
    p = _voxel_mm(GRID)
    d = (TARGET - ENTRY) / np.linalg.norm(TARGET - ENTRY)
    rel = p - ENTRY
    t = rel @ d
    radial = np.linalg.norm(rel - t[..., None] * d, axis=-1)
    data = np.where((radial < 1.0) & (t > 0) & (t < np.linalg.norm(TARGET - ENTRY)), 1000.0, 0.0)
    data = (data + rng.normal(0, 50, data.shape)).astype(np.float32)
    for angle in (0.0, 60.0, 90.0):
        plane = inline_plane(
            GRID, ENTRY, TARGET, angle_deg=angle, width_px=200, height_px=81, pixel_mm=0.2
        )
        img = sample_plane(data, GRID, plane)
        c0 = int(round(10 / 0.2)) + 5  # from just past the entry
        c1 = c0 + int(np.linalg.norm(TARGET - ENTRY) / 0.2) - 10
        profile = np.nanmean(img[:, c0:c1], axis=1)
        assert abs(int(np.nanargmax(profile)) - 40) <= 1
        assert profile[40] > 700
        assert profile[40 - 15] < 150
        assert profile[40 + 15] < 150
    probe = probe_plane(GRID, ENTRY, TARGET, depth_mm=10, width_px=41, height_px=41, pixel_mm=0.2)
    img = sample_plane(data, GRID, probe)
    assert img[20, 20] > 700
    assert np.nanmean(img[:, :5]) < 150  # 4 mm off the axis: background


def test_orientation_letters_with_and_without_a_patient_frame():
    lps = ImageGrid(GRID.shape, GRID.spacing_mm, GRID.origin_mm, patient_T_image=np.eye(4))
    assert orthogonal_plane(lps, "axial").letters == {
        "left": "R",
        "right": "L",
        "top": "A",
        "bottom": "P",
    }
    assert orthogonal_plane(lps, "coronal").letters == {
        "left": "R",
        "right": "L",
        "top": "S",
        "bottom": "I",
    }
    assert orthogonal_plane(lps, "sagittal").letters == {
        "left": "A",
        "right": "P",
        "top": "S",
        "bottom": "I",
    }
    flipped = ImageGrid(
        GRID.shape, GRID.spacing_mm, GRID.origin_mm, patient_T_image=np.diag([-1.0, -1.0, 1.0, 1.0])
    )
    assert orthogonal_plane(flipped, "axial").letters == {
        "left": "L",
        "right": "R",
        "top": "P",
        "bottom": "A",
    }
    assert orthogonal_plane(GRID, "axial").letters == {
        "left": "-x",
        "right": "+x",
        "top": "-y",
        "bottom": "+y",
    }
    along_x = inline_plane(lps, np.array([0.0, 10, 20]), np.array([10.0, 10, 20]))
    assert (along_x.letters["left"], along_x.letters["right"]) == ("R", "L")
    assert (along_x.letters["top"], along_x.letters["bottom"]) == ("S", "I")


def test_window_maps_its_ends_to_black_and_white_and_nan_to_black():
    w = Window(level=400, width=1800)
    out = apply_window(np.array([-500.0, -1000.0, 400.0, 1300.0, 3000.0, np.nan], np.float32), w)
    np.testing.assert_array_equal(out, [0, 0, 128, 255, 255, 0])
    with pytest.raises(InvalidSlice, match="width"):
        apply_window(np.zeros(3, np.float32), Window(0, 0))


def test_presets_for_ct_and_for_raw_micro_ct():
    ct = ImageStats(min=-1024, max=3071, p01=-1000, p999=1800, threshold=250)
    assert window_preset("bone", units="HU", stats=ct) == Window(400, 1800)
    assert window_preset("soft_tissue", units="HU", stats=ct) == Window(40, 400)
    full = window_preset("full", units="HU", stats=ct)
    assert (full.level - full.width / 2, full.level + full.width / 2) == (-1024, 3071)
    raw = ImageStats(min=0, max=255, p01=10, p999=240, threshold=120)
    bone = window_preset("bone", units="raw", stats=raw)
    assert bone.level - bone.width / 2 == pytest.approx(60)
    assert bone.level + bone.width / 2 == 240
    soft = window_preset("soft_tissue", units="raw", stats=raw)
    assert soft.level + soft.width / 2 == 120
    no_t = window_preset("bone", units="raw", stats=ImageStats(0, 255, 10, 240, None))
    assert no_t == Window.from_range(0, 255)
    with pytest.raises(InvalidSlice, match="preset"):
        window_preset("lung", units="HU", stats=ct)


def test_image_stats_on_a_known_distribution():
    rng = np.random.default_rng(0)
    data = rng.uniform(0, 1000, size=(50, 60, 70))
    s = image_stats(data, threshold=300, max_samples=50_000)
    assert s.min == data.min()
    assert s.max == data.max()
    assert s.p01 == pytest.approx(10, abs=5)
    assert s.p999 == pytest.approx(999, abs=2)
    assert s.threshold == 300


def test_halved_volume_sits_on_its_halved_grid(linear_volume):
    half = downsample2(linear_volume)
    g2 = halved_grid(GRID)
    assert half.shape == g2.shape == (20, 25, 30)
    np.testing.assert_allclose(half, _voxel_mm(g2) @ COEF + 7.0, atol=1e-3)
    ints = downsample2(np.arange(2 * 4 * 4, dtype=np.int16).reshape(2, 4, 4))
    assert ints.dtype == np.int16
    assert ints[0, 0, 0] == round((0 + 1 + 4 + 5 + 16 + 17 + 20 + 21) / 8)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: orthogonal_plane(GRID, "axial", position_mm=100.0), "outside the volume"),
        (lambda: orthogonal_plane(GRID, "oblique"), "plane must be"),
        (lambda: orthogonal_plane(GRID, "axial", width_px=4), "width_px"),
        (lambda: orthogonal_plane(GRID, "axial", pixel_mm=0.0), "pixel_mm"),
        (lambda: inline_plane(GRID, ENTRY, ENTRY), "coincide"),
        (lambda: inline_plane(GRID, ENTRY, np.array([1.0, np.nan, 2.0])), "finite"),
        (lambda: probe_plane(GRID, ENTRY, TARGET, depth_mm=float("inf")), "finite"),
        (lambda: sample_plane(np.zeros((2, 2, 2)), GRID, orthogonal_plane(GRID, "axial")), "shape"),
    ],
)
def test_bad_requests_name_the_problem(call, match):
    with pytest.raises(InvalidSlice, match=match):
        call()


def test_clinical_ct_coronal_slice_matches_interpolation_along_z():
    """On the real lower-leg CT (3 mm slices): a coronal column is the linear z-profile."""
    vol = load_volume(shared_data("bonelab_clinicalCT_lowerleg"))
    grid = ImageGrid(vol.shape, vol.spacing_mm, vol.origin_mm)
    nz, ny, nx = vol.shape
    j = int(round((74.0 - vol.origin_mm[1]) / vol.spacing_mm[1]))  # through both tibiae
    y = vol.origin_mm[1] + j * vol.spacing_mm[1]
    plane = orthogonal_plane(
        grid, "coronal", position_mm=y, width_px=nx, height_px=256, pixel_mm=vol.spacing_mm[0]
    )
    img = sample_plane(vol.data, grid, plane)
    p = _pixels_mm(plane)
    zs = vol.origin_mm[2] + np.arange(nz) * vol.spacing_mm[2]
    order = np.argsort(zs)
    checked = 0
    for col in range(0, nx, 37):
        i = int(round((p[0, col, 0] - vol.origin_mm[0]) / vol.spacing_mm[0]))
        if not 0 <= i < nx:
            continue
        rows = np.nonzero(~np.isnan(img[:, col]))[0]
        truth = np.interp(p[rows, col, 2], zs[order], vol.data[order, j, i].astype(float))
        np.testing.assert_allclose(img[rows, col], truth, atol=0.05)
        checked += len(rows)
    assert checked > 1000
    # The bone window shows cortex (HU > 1300) white and fat/muscle (< -500) black.
    gray = apply_window(img, window_preset("bone", units="HU", stats=image_stats(vol.data)))
    assert (gray[img > 1300] == 255).all()
    assert (gray[img < -500] == 0).all()
    assert (img > 1000).sum() > 200, "the tibiae's cortices cross the coronal plane at y = 74 mm"


def test_saving_an_image_adds_little_memory_and_reads_back_identical(tmp_path):
    import tracemalloc

    rng = np.random.default_rng(0)
    data = rng.integers(-1000, 3000, size=(96, 128, 128)).astype(np.int16)
    grid = ImageGrid(data.shape, (0.2, 0.2, 0.4), (1.0, 2.0, 3.0), patient_T_image=np.eye(4))
    tracemalloc.start()
    try:
        slices.save_image(
            tmp_path / "im", data, grid, units="HU", threshold=300, pyramid_above_voxels=64**3
        )
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # a few slices of temporaries plus the statistics' fixed-size subsample (<= 0.8 MB)
    assert peak < 0.05 * data.nbytes + 0.8e6, f"saving took {peak / data.nbytes:.2f} x the volume"
    image = slices.load_image(tmp_path / "im")
    np.testing.assert_array_equal(image.levels[0][0], data)
    assert [g.shape for _, g in image.levels] == [(96, 128, 128), (48, 64, 64)]
    assert image.units == "HU"
    assert image.stats.threshold == 300
    np.testing.assert_array_equal(image.grid.patient_T_image, np.eye(4))
    assert image.grid.spacing_mm == (0.2, 0.2, 0.4)
