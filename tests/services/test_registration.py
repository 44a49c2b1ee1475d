import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.errors import DomainError
from services.registration import InvalidFiducials, register_rigid


def _random_rigid(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    rot = Rotation.random(random_state=rng).as_matrix()
    return rot, rng.uniform(-100.0, 100.0, 3)


def _fiducials(rng: np.random.Generator, n: int) -> np.ndarray:
    """n fiducials spread over a bone-sized box (mm)."""
    return rng.uniform(-40.0, 40.0, (n, 3))


def test_known_rigid_transform_is_recovered_exactly():
    rng = np.random.default_rng(0)
    rot, t = _random_rigid(rng)
    img = _fiducials(rng, 6)
    reg = register_rigid(img, img @ rot.T + t)
    np.testing.assert_allclose(reg.rotation, rot, atol=1e-9)
    np.testing.assert_allclose(reg.translation_mm, t, atol=1e-9)
    assert reg.fre_mm < 1e-9
    np.testing.assert_allclose(reg.residuals_mm, 0.0, atol=1e-9)
    np.testing.assert_allclose(reg.bone_T_image[3], [0, 0, 0, 1])
    # transform maps single points and sets alike
    np.testing.assert_allclose(reg.transform(img[0]), img[0] @ rot.T + t, atol=1e-9)
    assert reg.transform(img).shape == (6, 3)


def test_three_coplanar_fiducials_give_a_proper_rotation():
    """Three points are always coplanar: svd alone may return the mirror; the sign fix must not."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        rot, t = _random_rigid(rng)
        img = _fiducials(rng, 3)
        reg = register_rigid(img, img @ rot.T + t)
        assert np.linalg.det(reg.rotation) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(reg.rotation, rot, atol=1e-9)
        assert reg.fre_mm < 1e-9


def test_mirrored_set_gets_the_best_proper_rotation_not_the_reflection():
    rng = np.random.default_rng(2)
    rot, t = _random_rigid(rng)
    img = _fiducials(rng, 8)
    mirrored = img * np.array([1.0, 1.0, -1.0])  # det -1: no rotation can match it
    bone = mirrored @ rot.T + t
    reg = register_rigid(img, bone)
    r = reg.rotation
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    assert reg.fre_mm > 1.0, "a mirror image cannot be matched by a rigid motion"
    # the same optimum as an independent solver of the orthogonal Procrustes problem
    ref, _ = Rotation.align_vectors(bone - bone.mean(0), img - img.mean(0))
    np.testing.assert_allclose(r, ref.as_matrix(), atol=1e-9)
    t_ref = bone.mean(0) - ref.as_matrix() @ img.mean(0)
    fre_ref = math.sqrt(np.mean(np.sum((img @ ref.as_matrix().T + t_ref - bone) ** 2, axis=1)))
    assert reg.fre_mm == pytest.approx(fre_ref, rel=1e-9)


def test_fre_and_tre_with_fiducial_noise_match_fitzpatrick():
    """0.2 mm RMS fiducial localisation error: <FRE^2> = (1 - 2/N) FLE^2 and
    <TRE^2(r)> = FLE^2 / N (1 + 1/3 sum_k d_k^2 / f_k^2) (Fitzpatrick, West & Maurer 1998)."""
    rng = np.random.default_rng(3)
    fle_mm, n, trials = 0.2, 8, 400
    img = _fiducials(rng, n)
    targets = np.array([[0.0, 0.0, 0.0], [30.0, -20.0, 10.0], [60.0, 60.0, -60.0]])
    fre2, tre2 = [], []
    for _ in range(trials):
        rot, t = _random_rigid(rng)
        noise = rng.normal(0.0, fle_mm / math.sqrt(3.0), (n, 3))
        reg = register_rigid(img, img @ rot.T + t + noise)
        assert reg.fre_mm == pytest.approx(math.sqrt(np.mean(reg.residuals_mm**2)))
        fre2.append(reg.fre_mm**2)
        tre2.append(reg.tre_mm(targets, targets @ rot.T + t) ** 2)
    fre_rms = math.sqrt(np.mean(fre2))
    expected_fre = fle_mm * math.sqrt(1 - 2 / n)
    print(f"FRE rms {fre_rms:.4f} mm, expected {expected_fre:.4f} mm")
    assert fre_rms == pytest.approx(expected_fre, rel=0.05)

    centred = img - img.mean(0)
    evals, evecs = np.linalg.eigh(centred.T @ centred / n)
    f2 = np.array([evals[1] + evals[2], evals[0] + evals[2], evals[0] + evals[1]])
    d = (targets - img.mean(0)) @ evecs
    # squared distance of each target from each principal axis
    sq = d**2
    d2 = sq.sum(axis=1, keepdims=True) - sq
    expected_tre = fle_mm * np.sqrt((1 + np.sum(d2 / f2, axis=1) / 3) / n)
    tre_rms = np.sqrt(np.mean(tre2, axis=0))
    print("TRE rms", np.round(tre_rms, 4), "expected", np.round(expected_tre, 4))
    np.testing.assert_allclose(tre_rms, expected_tre, rtol=0.1)
    assert tre_rms[2] > tre_rms[0], "TRE grows away from the fiducials' centroid"


def test_tre_of_a_known_offset():
    img = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    reg = register_rigid(img, img + 5.0)
    targets = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    # targets "measured" 0.3 mm off along x in the bone frame
    np.testing.assert_allclose(reg.tre_mm(targets, targets + 5.0 + [0.3, 0, 0]), [0.3, 0.3])
    with pytest.raises(InvalidFiducials, match="same shape"):
        reg.tre_mm(targets, targets[:1])


@pytest.mark.parametrize(
    ("image", "bone", "match"),
    [
        ([[0, 0, 0], [1, 0, 0]], [[0, 0, 0], [1, 0, 0]], "at least 3"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0]], "same shape"),
        ([[0, 0], [1, 0], [0, 1]], [[0, 0], [1, 0], [0, 1]], r"shape \(N, 3\)"),
        ([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "row 1"),
        ([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 0, 0], [1, 0, 0], [0, np.inf, 0]], "not finite"),
        ([[0, 0, 0], [10, 0, 0], [20, 0, 0], [5, 0, 0]], None, "collinear"),
        ([[0, 0, 0], [10, 1e-5, 0], [20, 0, 1e-5]], None, "collinear"),
        ([[1, 1, 1], [1, 1, 1], [1, 1, 1 + 1e-9]], None, "coincide"),
        ([["a", 0, 0], [1, 0, 0], [0, 1, 0]], None, "numbers"),
    ],
)
def test_degenerate_fiducials_are_refused(image, bone, match):
    bone = image if bone is None else bone
    with pytest.raises(InvalidFiducials, match=match) as info:
        register_rigid(image, bone)
    assert isinstance(info.value, DomainError)


def test_collinear_bone_points_are_refused_too():
    img = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    with pytest.raises(InvalidFiducials, match="bone_points are collinear"):
        register_rigid(img, np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0]]))


def test_result_is_immutable():
    img = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    reg = register_rigid(img, img)
    with pytest.raises(ValueError, match="read-only"):
        reg.bone_T_image[0, 0] = 2.0
