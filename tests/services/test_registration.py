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


# --- issue 17: checks with reasons, expected TRE, imported transforms, surface ICP ----------

from services.phantom import PhantomSpec, make_phantom  # noqa: E402
from services.registration import (  # noqa: E402
    InvalidTransform,
    bone_surface,
    check_imported,
    check_registration,
    expected_tre,
    fle_from_fre,
    refine_with_surface,
    similarity_scale,
    solid_points,
    tre_sentence,
    validate_rigid,
)
from services.scan import volume_to_cloud  # noqa: E402

NAMES = ("entry", "target")


def _rigid(rot_deg: tuple[float, float, float], t_mm: tuple[float, float, float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("xyz", rot_deg, degrees=True).as_matrix()
    m[:3, 3] = t_mm
    return m


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ m[:3, :3].T + m[:3, 3]


# A known bone_T_image: the phantom carried into a robot frame far from the image origin.
BONE_T_IMAGE = _rigid((20.0, -35.0, 60.0), (100.0, -40.0, 250.0))


@pytest.fixture(scope="module")
def phantom():
    return make_phantom(PhantomSpec(voxel_mm=0.1, seed=0))


@pytest.fixture(scope="module")
def plan_points(phantom) -> np.ndarray:
    """The phantom's default path: entry 1 mm above the bone, target 1.5 mm past it (image)."""
    path = phantom.default_path()
    return np.array([path.entry_mm, path.target_mm])


def _phantom_fiducials(phantom, rng: np.random.Generator, n: int = 6) -> np.ndarray:
    """Bone screws around the 8 x 8 x 7 mm plate, within 15 mm of its centre (image, mm)."""
    centre = np.asarray(phantom.truth.centre_mm) + 0.5 * phantom.spec.total_mm * np.asarray(
        phantom.truth.normal
    )
    return centre + rng.uniform(-15.0, 15.0, (n, 3))


def test_tre_estimate_matches_the_observed_tre_at_the_target(phantom, plan_points):
    """6 fiducials, 0.25 mm localisation noise on each side, 200 draws: Fitzpatrick's TRE,
    with FLE estimated from each draw's FRE, against the TRE observed at the plan's target."""
    rng = np.random.default_rng(0)
    fid = _phantom_fiducials(phantom, rng)
    sigma = 0.25 / math.sqrt(3.0)  # per axis: 0.25 mm RMS per fiducial and side
    target = plan_points[1]
    observed, est_mean, est_p95, est_rms = [], [], [], []
    for _ in range(200):
        img = fid + rng.normal(0.0, sigma, fid.shape)
        bone = _apply(BONE_T_IMAGE, fid) + rng.normal(0.0, sigma, fid.shape)
        check = check_registration(img, bone, targets_image=plan_points, target_names=NAMES)
        assert check.tre is not None
        observed.append(
            np.linalg.norm(check.registration.transform(target) - _apply(BONE_T_IMAGE, target))
        )
        est_mean.append(check.tre.mean_mm[1])
        est_p95.append(check.tre.p95_mm[1])
        est_rms.append(check.tre.rms_mm[1])
    observed = np.array(observed)
    obs_mean, obs_p95 = float(observed.mean()), float(np.percentile(observed, 95))
    print(
        f"observed TRE at the target: mean {obs_mean:.3f} mm, p95 {obs_p95:.3f} mm; "
        f"estimated: mean {np.mean(est_mean):.3f} mm, p95 {np.mean(est_p95):.3f} mm"
    )
    assert np.mean(est_mean) == pytest.approx(obs_mean, rel=0.2)
    assert np.mean(est_p95) == pytest.approx(obs_p95, rel=0.2)
    assert np.sqrt(np.mean(observed**2)) == pytest.approx(np.mean(est_rms), rel=0.2)
    # and the TRE is not the FRE: at this target it is about half of it
    assert np.mean(est_rms) < 0.8 * 0.25 * math.sqrt(2) * math.sqrt(1 - 2 / 6)


def test_expected_tre_is_the_1998_formula_and_its_percentile_is_right():
    rng = np.random.default_rng(4)
    fid = rng.uniform(-30.0, 30.0, (5, 3))
    targets = np.array([fid.mean(0), [40.0, -10.0, 5.0], [0.0, 0.0, 90.0]])
    tre = expected_tre(fid, targets, fle_mm=0.5)
    # Fitzpatrick, West & Maurer 1998 in the fiducials' principal axes
    c = fid - fid.mean(0)
    evals, evecs = np.linalg.eigh(c.T @ c / 5)
    f2 = np.array([evals[1] + evals[2], evals[0] + evals[2], evals[0] + evals[1]])
    sq = ((targets - fid.mean(0)) @ evecs) ** 2
    d2 = sq.sum(axis=1, keepdims=True) - sq
    np.testing.assert_allclose(
        tre.rms_mm, 0.5 * np.sqrt((1 + np.sum(d2 / f2, axis=1) / 3) / 5), rtol=1e-9
    )
    assert tre.rms_mm[0] == pytest.approx(0.5 / math.sqrt(5), rel=1e-9)
    # mean and 95th percentile of |TRE| against a Monte Carlo of the Gaussian error vector
    for k in range(3):
        draws = rng.multivariate_normal(np.zeros(3), tre.covariance_mm2[k], 200_000)
        r = np.linalg.norm(draws, axis=1)
        assert tre.mean_mm[k] == pytest.approx(r.mean(), rel=0.02)
        assert tre.p95_mm[k] == pytest.approx(np.percentile(r, 95), rel=0.03)
    assert fle_from_fre(0.5, 6) == pytest.approx(0.5 * math.sqrt(1.5))
    with pytest.raises(InvalidFiducials, match="at least 3"):
        fle_from_fre(0.5, 2)


def _noisy_pairs(rng: np.random.Generator, fid: np.ndarray, sigma_mm: float = 0.1):
    img = fid + rng.normal(0.0, sigma_mm, fid.shape)
    bone = _apply(BONE_T_IMAGE, fid) + rng.normal(0.0, sigma_mm, fid.shape)
    return img, bone


def _codes(check) -> set[str]:
    return {f.code for f in check.findings}


def test_a_clean_set_has_no_findings_and_is_storable(phantom, plan_points):
    rng = np.random.default_rng(5)
    flagged = 0
    for _ in range(100):
        img, bone = _noisy_pairs(rng, _phantom_fiducials(phantom, rng))
        check = check_registration(img, bone, targets_image=plan_points, target_names=NAMES)
        assert check.refusals() == ()
        flagged += bool(check.flagged)
        assert check.scale == pytest.approx(1.0, abs=0.02)
    assert flagged <= 2, f"{flagged} of 100 noise-only sets had a fiducial named"
    sentence = tre_sentence(check, NAMES)
    assert "at the target" in sentence
    assert "FRE" in sentence


def test_a_swapped_pair_is_named(phantom):
    rng = np.random.default_rng(6)
    img, bone = _noisy_pairs(rng, _phantom_fiducials(phantom, rng))
    bone[[1, 4]] = bone[[4, 1]]
    check = check_registration(img, bone)
    assert check.swapped == (1, 4)
    assert check.flagged == (1, 4)
    assert "Fiducials 2 and 5 look swapped" in " ".join(check.warnings)
    assert check.registration.fre_mm > 2.0
    assert any("FRE" in r for r in check.refusals())
    assert check.refusals(accept_high_fre=True) == ()


def test_one_fiducial_moved_5_mm_is_named(phantom):
    rng = np.random.default_rng(7)
    img, bone = _noisy_pairs(rng, _phantom_fiducials(phantom, rng))
    bone[3] += [0.0, 5.0, 0.0]
    check = check_registration(img, bone)
    assert check.outlier == 3
    assert check.leave_one_out_error_mm[3] == pytest.approx(5.0, abs=0.5)
    assert check.leave_one_out_fre_mm[3] < 0.3
    msg = next(f.message for f in check.findings if f.code == "outlier")
    assert msg.startswith("Fiducial 4 stands out")


@pytest.mark.parametrize(
    ("image_factor", "bone_factor", "words"),
    [
        (1e-3, 1.0, "the image points look like metres"),
        (1.0, 1e-3, "the bone points look like metres"),
        (0.1, 1.0, "the image points look like centimetres"),
        (1.0, 1.07, "differ in size by +7.0 %"),
    ],
)
def test_mixed_units_are_named_and_refused(phantom, image_factor, bone_factor, words):
    rng = np.random.default_rng(8)
    fid = _phantom_fiducials(phantom, rng)
    img = fid * image_factor
    bone = _apply(BONE_T_IMAGE, fid) * bone_factor
    check = check_registration(img, bone)
    assert check.scale == pytest.approx(bone_factor / image_factor, rel=1e-6)
    found = [f for f in check.findings if f.code == "scale"]
    assert found
    assert found[0].severity == "refuse"
    assert words in found[0].message
    # a scale mismatch is not waived by accepting a high FRE
    assert any("Scale mismatch" in r for r in check.refusals(accept_high_fre=True))
    assert similarity_scale(img, bone) == pytest.approx(check.scale)


def test_collinear_sets_are_named(phantom):
    rng = np.random.default_rng(9)
    line = np.outer(np.linspace(-15.0, 15.0, 6), [1.0, 0.5, 0.2])
    with pytest.raises(InvalidFiducials, match="collinear"):
        check_registration(line, _apply(BONE_T_IMAGE, line))
    nearly = line + rng.normal(0.0, 0.3, line.shape)
    check = check_registration(
        nearly, _apply(BONE_T_IMAGE, nearly) + rng.normal(0, 0.05, line.shape)
    )
    assert "near_collinear" in _codes(check)
    assert "nearly collinear" in " ".join(check.warnings)


def test_configuration_far_from_the_target_and_coplanar_sets_are_named(plan_points):
    rng = np.random.default_rng(10)
    far = plan_points[1] + [0.0, 0.0, -40.0] + rng.uniform(-3.0, 3.0, (6, 3))
    img, bone = _noisy_pairs(rng, far, 0.1)
    check = check_registration(img, bone, targets_image=plan_points, target_names=NAMES)
    assert "far_from_target" in _codes(check)
    assert check.tre is not None
    assert check.tre.rms_mm[1] > 3 * check.fle_mm / math.sqrt(6)
    flat = rng.uniform(-20.0, 20.0, (6, 3)) * [1.0, 1.0, 0.02]
    img, bone = _noisy_pairs(rng, flat, 0.05)
    assert "near_coplanar" in _codes(check_registration(img, bone))
    three = check_registration(flat[:3], _apply(BONE_T_IMAGE, flat[:3]))
    assert "few_fiducials" in _codes(three)


@pytest.mark.parametrize(
    ("matrix", "words"),
    [
        (np.diag([2.0, 2.0, 2.0, 1.0]), "not orthonormal"),
        (np.array([[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "not orthonormal"),
        # collapses every point onto one: entry and target become the same point
        (np.array([[0, 0, 0, 5], [0, 0, 0, 5], [0, 0, 0, 5], [0, 0, 0, 1.0]]), "not orthonormal"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "reflection"),
        (np.full((4, 4), np.nan), "NaN"),
        (np.eye(3), "4 x 4"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]), "last row"),
        (np.array([[1, 0, 0, 1e6], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "translation"),
        ([["a"] * 4] * 4, "numbers"),
    ],
)
def test_validate_rigid_refuses_what_is_not_a_rigid_transform(matrix, words):
    with pytest.raises(InvalidTransform, match=words) as info:
        validate_rigid(matrix)
    assert isinstance(info.value, DomainError)


def test_validate_rigid_accepts_a_rigid_transform_and_check_imported_rederives_it(plan_points):
    m = validate_rigid(BONE_T_IMAGE)
    np.testing.assert_array_equal(m, BONE_T_IMAGE)
    rng = np.random.default_rng(11)
    img, bone = _noisy_pairs(rng, rng.uniform(-20.0, 20.0, (5, 3)), 0.1)
    derived = register_rigid(img, bone).bone_T_image
    np.testing.assert_allclose(
        check_imported(derived, image_points=img, bone_points=bone, points_image=plan_points),
        derived,
        atol=1e-12,
    )
    tampered = derived.copy()
    tampered[:3, 3] += [0.0, 0.5, 0.0]
    with pytest.raises(InvalidTransform, match="disagrees with its own fiducials by 0.5"):
        check_imported(tampered, image_points=img, bone_points=bone, points_image=plan_points)
    with pytest.raises(InvalidTransform, match="not both"):
        check_imported(derived, image_points=img)
    np.testing.assert_array_equal(check_imported(derived), derived)


# --- surface refinement on the phantom ----------------------------------------------------


@pytest.fixture(scope="module")
def cloud_points(phantom) -> np.ndarray:
    cloud = volume_to_cloud(phantom.volume)
    return solid_points(np.asarray(cloud.points_mm), cloud.weights)


def _surface_truth(phantom, rng: np.random.Generator, n: int, *, faces: str = "top+sides"):
    """Points on the phantom's true outer surface (image, mm): the near (top) face and, for
    "top+sides", the two cut faces at x = 0 and y = 0 over their cortical bands (a pointer
    touches cortex; the cut cancellous core is a sponge)."""
    half = 0.5 * phantom.spec.voxel_mm
    top_z = phantom.truth.centre_mm[2]
    t1, total = phantom.spec.cortical1_mm, phantom.spec.total_mm
    lat = phantom.spec.lateral_mm - 2 * half
    k = n if faces == "top" else n // 3
    top = np.c_[rng.uniform(0.3, lat - 0.3, (k, 2)), np.full(k, top_z)]
    if faces == "top":
        return top

    def band(m: int) -> np.ndarray:
        near = rng.uniform(top_z + 0.1, top_z + t1 - 0.1, m)
        far = rng.uniform(top_z + total - t1 + 0.1, top_z + total - 0.1, m)
        return np.where(rng.random(m) < 0.5, near, far)

    side_x = np.c_[np.full(k, -half), rng.uniform(0.3, lat - 0.3, k), band(k)]
    side_y = np.c_[rng.uniform(0.3, lat - 0.3, k), np.full(k, -half), band(k)]
    return np.vstack([top, side_x, side_y])


def _start_2mm_2deg(rng: np.random.Generator, centre_bone: np.ndarray) -> np.ndarray:
    """The true transform, off by 2 degrees about a random axis through the bone and 2 mm."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift = rng.normal(size=3)
    shift *= 2.0 / np.linalg.norm(shift)
    rot = Rotation.from_rotvec(math.radians(2.0) * axis).as_matrix()
    pert = np.eye(4)
    pert[:3, :3] = rot
    pert[:3, 3] = centre_bone - rot @ centre_bone + shift
    return pert @ BONE_T_IMAGE


def test_bone_surface_is_the_outer_surface_with_outward_normals(phantom, cloud_points):
    surf, normals = bone_surface(cloud_points, voxel_mm=0.3, point_spacing_mm=0.1)
    top_z = phantom.truth.centre_mm[2]
    bottom_z = top_z + phantom.spec.total_mm
    inner = np.all((surf[:, :2] > 0.6) & (surf[:, :2] < 7.3), axis=1)
    # away from the cut sides only the two plate faces remain: no pore or trabecula inside
    near_top = np.abs(surf[inner, 2] - top_z) < 0.3
    near_bottom = np.abs(surf[inner, 2] - bottom_z) < 0.3
    assert np.all(near_top | near_bottom)
    assert np.median(surf[inner][near_top, 2]) == pytest.approx(top_z, abs=0.05)
    assert np.median(surf[inner][near_bottom, 2]) == pytest.approx(bottom_z, abs=0.05)
    assert np.median(normals[inner][near_top, 2]) < -0.95  # out of the bone: -z on top
    assert np.median(normals[inner][near_bottom, 2]) > 0.95


def test_icp_refinement_from_2mm_2deg_brings_the_target_within_half_a_mm(
    phantom, cloud_points, plan_points
):
    """300 digitized points with 0.1 mm noise per axis; five starts 2 mm / 2 degrees off."""
    rng = np.random.default_rng(12)
    target = plan_points[1]
    centre_bone = _apply(BONE_T_IMAGE, np.asarray(phantom.truth.centre_mm) + [0, 0, 3.5])
    for _ in range(5):
        surface_bone = _apply(BONE_T_IMAGE, _surface_truth(phantom, rng, 300))
        surface_bone += rng.normal(0.0, 0.1, surface_bone.shape)
        start = _start_2mm_2deg(rng, centre_bone)
        before = np.linalg.norm(_apply(start, target) - _apply(BONE_T_IMAGE, target))
        ref = refine_with_surface(
            start,
            surface_bone,
            cloud_points,
            points_image=plan_points,
            point_names=NAMES,
            point_spacing_mm=0.1,
        )
        after = np.linalg.norm(_apply(ref.bone_T_image, target) - _apply(BONE_T_IMAGE, target))
        print(
            f"target error {before:.2f} mm -> {after:.3f} mm; fitness {ref.fitness:.2f}, "
            f"inlier RMSE {ref.inlier_rmse_mm:.3f} mm, point-to-plane {ref.surface_rms_mm:.3f} mm"
        )
        assert ref.accepted, ref.reason
        assert ref.converged
        assert before > 1.5
        assert after <= 0.5
        assert ref.fitness > 0.9
        assert ref.slack < 4.5  # three faces pin all six degrees of freedom
        # what the pointer noise allows: 0.1 mm per axis across the surface
        assert ref.surface_rms_mm == pytest.approx(0.1, abs=0.05)
        np.testing.assert_allclose(
            ref.shift_mm,
            np.linalg.norm(
                _apply(ref.bone_T_image, plan_points) - _apply(start, plan_points), axis=1
            ),
        )
        np.testing.assert_array_equal(ref.initial_bone_T_image, start)


def test_icp_refusals_say_why(phantom, cloud_points, plan_points):
    rng = np.random.default_rng(13)
    centre_bone = _apply(BONE_T_IMAGE, np.asarray(phantom.truth.centre_mm) + [0, 0, 3.5])
    surface_bone = _apply(BONE_T_IMAGE, _surface_truth(phantom, rng, 300))
    start = _start_2mm_2deg(rng, centre_bone)
    kw = {"points_image": plan_points, "point_names": NAMES, "point_spacing_mm": 0.1}
    # the target would move more than the limit
    ref = refine_with_surface(start, surface_bone, cloud_points, max_shift_mm=1.0, **kw)
    assert not ref.accepted
    assert "would move the" in (ref.reason or "")
    assert "limit of 1 mm" in (ref.reason or "")
    np.testing.assert_array_equal(ref.bone_T_image, start)
    # stopped after one iteration: not converged
    ref = refine_with_surface(start, surface_bone, cloud_points, max_iterations=1, **kw)
    assert not ref.accepted
    assert "did not converge" in (ref.reason or "")
    # points of another object, 30 mm away from this bone
    ref = refine_with_surface(start, surface_bone + [30.0, 0.0, 0.0], cloud_points, **kw)
    assert not ref.accepted
    assert "No bone surface" in (ref.reason or "")
    # half the points are off the bone by 5 mm: too few find the surface
    bad = surface_bone.copy()
    bad[::2] += 5.0 * rng.normal(size=(150, 3)) / 1.0
    ref = refine_with_surface(start, bad, cloud_points, **kw)
    assert not ref.accepted
    # top face only: the surface leaves the in-plane directions to the fiducials, and says so
    top_bone = _apply(BONE_T_IMAGE, _surface_truth(phantom, rng, 300, faces="top"))
    ref = refine_with_surface(BONE_T_IMAGE, top_bone, cloud_points, **kw)
    assert not ref.accepted
    assert "nearly flat" in (ref.reason or "")
    assert ref.slack > 5.0
    with pytest.raises(InvalidFiducials, match="at least 6"):
        refine_with_surface(start, surface_bone[:5], cloud_points, **kw)
    with pytest.raises(InvalidTransform):
        refine_with_surface(np.eye(4) * 2, surface_bone, cloud_points, **kw)


def test_icp_on_the_clinical_ct_tibia_shaft_is_refused_as_unpinned():
    """Real scan (0.84 x 0.84 x 3 mm CT of the lower legs): 300 points on two faces of the
    tibia shaft at any height (the 620 HU iso-surface, interpolated between slices and across
    each voxel pair: not the voxel cloud the ICP matches against), 0.2 mm RMS noise, a 2 mm /
    2 degree start. A shaft is nearly a cylinder: the surface cannot pin sliding along it or
    turning about it. Without the slack limit, ICP here mostly did not converge, and of the
    runs it accepted one made the target worse (2.2 mm from 1.9 mm). It must be refused, with
    the reason, and leave the paired-point transform as it was."""
    from scipy import ndimage

    from services.scan import load_scan
    from tests.conftest import shared_data

    vol = load_scan(shared_data("bonelab_clinicalCT_lowerleg"))
    cloud = volume_to_cloud(vol)
    thr = float(cloud.threshold)
    data = np.asarray(vol.data, dtype=np.float64)
    (sx, sy, sz), (ox, oy, oz) = vol.spacing_mm, vol.origin_mm
    lab, n = ndimage.label(data >= thr)
    tibia = 1 + int(np.argmax(ndimage.sum(data >= thr, lab, range(1, n + 1))))
    near_tibia = ndimage.binary_dilation(lab == tibia, iterations=2)
    rng = np.random.default_rng(14)
    truth = []
    while len(truth) < 2000:
        z = rng.uniform(8.0, 37.0)  # slice coordinate
        k, a = int(z), z - int(z)
        hu = (1 - a) * data[k] + a * data[k + 1]
        ys, xs = np.nonzero((near_tibia[k] | near_tibia[k + 1]) & (hu >= thr))
        if rng.random() < 0.5:  # the first crossing from the -x side of a row
            j = rng.choice(np.unique(ys))
            i = xs[ys == j].min()
            f = (thr - hu[j, i - 1]) / (hu[j, i] - hu[j, i - 1])
            truth.append((ox + (i - 1 + f) * sx, oy + j * sy, oz + z * sz))
        else:  # or from the -y side of a column
            i = rng.choice(np.unique(xs))
            j = ys[xs == i].min()
            f = (thr - hu[j - 1, i]) / (hu[j, i] - hu[j - 1, i])
            truth.append((ox + i * sx, oy + (j - 1 + f) * sy, oz + z * sz))
    truth = np.array(truth)
    ys, xs = np.nonzero(lab[23] == tibia)
    col = round(xs.mean())
    rows = ys[xs == col]
    plan = np.array(
        [
            [ox + col * sx, oy + (rows.min() - 1) * sy, oz + 23 * sz],
            [ox + col * sx, oy + (rows.max() + 1) * sy, oz + 23 * sz],
        ]
    )
    centre_bone = _apply(BONE_T_IMAGE, plan.mean(axis=0))
    for _ in range(3):
        pick = rng.choice(len(truth), 300, replace=False)
        surface = _apply(BONE_T_IMAGE, truth[pick]) + rng.normal(0, 0.2 / math.sqrt(3), (300, 3))
        start = _start_2mm_2deg(rng, centre_bone)
        ref = refine_with_surface(
            start,
            surface,
            np.asarray(cloud.points_mm),
            points_image=plan,
            point_names=NAMES,
            voxel_mm=0.84,
            close_mm=2.25,
            point_spacing_mm=(sx, sy, sz),
        )
        print(
            f"fitness {ref.fitness:.2f}, point-to-plane {ref.surface_rms_mm:.3f} mm, "
            f"slack {ref.slack:.1f}: {ref.reason}"
        )
        assert not ref.accepted
        assert ref.fitness > 0.95  # the points do lie on this bone: the surface is matched
        assert ref.surface_rms_mm < 0.6  # 0.2 mm noise and the 3 mm slices' staircase
        assert "cylindrical" in (ref.reason or "")
        np.testing.assert_array_equal(ref.bone_T_image, start)
