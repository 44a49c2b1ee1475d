import numpy as np
import pytest

from services.errors import InvalidParameters
from services.geometry import ScrewPath
from services.phantom import PhantomSpec, make_phantom


def test_phantom_truth_and_structure(default_phantom):
    ph = default_phantom
    path = ph.default_path()
    truth = ph.truth.boundary_depths(path)
    np.testing.assert_allclose(
        [truth["B1"], truth["B2"], truth["B3"], truth["B4"]], [1.0, 2.5, 6.5, 8.0], atol=1e-6
    )
    vol = ph.volume
    assert vol.data.dtype == np.uint16
    assert vol.spacing_mm == (0.05, 0.05, 0.05)
    # Bone volume fraction of the cancellous core, from the truth's layer coordinate.
    nz, ny, nx = vol.data.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    g = ph.truth.g(np.stack([i, j, k], axis=-1) * 0.05)
    core = (g > 1.5 + 0.3) & (g < 5.5 - 0.3)
    cortex = ((g > 0.2) & (g < 1.3)) | ((g > 5.7) & (g < 6.8))
    bone = vol.data > 620
    bv_tv = bone[core].mean()
    print(f"cancellous BV/TV {bv_tv:.3f}, cortical {bone[cortex].mean():.3f}")
    assert 0.15 <= bv_tv <= 0.35
    assert bone[cortex].mean() > 0.9


def test_same_seed_same_bone_at_any_voxel_size():
    a = make_phantom(PhantomSpec(seed=3, voxel_mm=0.05, lateral_mm=4.0))
    b = make_phantom(PhantomSpec(seed=3, voxel_mm=0.1, lateral_mm=4.0, blur_voxels=0, noise=0))
    c = make_phantom(PhantomSpec(seed=3, voxel_mm=0.1, lateral_mm=4.0))
    assert np.array_equal(a.truth.offsets_mm, b.truth.offsets_mm)
    # every other voxel of the fine grid lies on the coarse grid's centres
    fine = a.volume.data[::2, ::2, ::2] > 620
    coarse = b.volume.data[: fine.shape[0], : fine.shape[1], : fine.shape[2]] > 620
    assert (fine == coarse).mean() > 0.9
    assert not np.array_equal(
        c.volume.data, make_phantom(PhantomSpec(seed=4, voxel_mm=0.1, lateral_mm=4.0)).volume.data
    )


def test_tilted_truth_crossings():
    ph = make_phantom(PhantomSpec(tilt_deg=10.0, lateral_mm=4.0, voxel_mm=0.1))
    c = np.asarray(ph.truth.centre_mm)
    path = ScrewPath(tuple(c - [0, 0, 1.0]), tuple(c + [0, 0, 9.0]))
    depths = ph.truth.boundary_depths(path)
    # a vertical path through the centre meets plates tilted by 10 deg: thickness / cos(10 deg)
    np.testing.assert_allclose(depths["B2"] - depths["B1"], 1.5 / np.cos(np.radians(10)), atol=1e-6)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("cortical1_mm", 0.0),
        ("bv_tv", 0.9),
        ("voxel_mm", -0.1),
        ("tilt_deg", 60.0),
        ("noise", float("nan")),
    ],
)
def test_bad_spec_is_refused(field, value):
    with pytest.raises(InvalidParameters, match=field):
        PhantomSpec(**{field: value})
