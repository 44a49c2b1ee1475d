import dataclasses

import numpy as np
import pytest

from services.errors import InvalidParameters
from services.force import Material, SimulationResult, simulate
from services.geometry import ScrewPath
from services.identify import (
    A_NOT_IDENTIFIABLE,
    PARAMETER_NAMES,
    design_matrix,
    fit_material,
    read_force_csv,
)
from services.path import CloudIndex
from services.phantom import Phantom
from services.wrench_sim import simulate_wrench

PRIOR = Material()
TRUE = Material(*(np.array(PRIOR.as_tuple()) * [0.9, 1.1, 1.05, 0.8, 1.2]))
TRUE_VEC = np.array(TRUE.as_tuple())


def _rel_err(fit_material_: Material) -> np.ndarray:
    return np.array(fit_material_.as_tuple()) / TRUE_VEC - 1.0


def _show(label: str, rel: np.ndarray) -> None:
    cells = ", ".join(f"{n} {100 * e:+.3f} %" for n, e in zip(PARAMETER_NAMES, rel, strict=True))
    print(f"{label}: {cells}")


def _samples(
    result: SimulationResult, **kwargs: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (s), depths (mm) and wrenches (n, 6) of a simulated sensor stream at 1 kHz."""
    s = list(simulate_wrench(result, **kwargs))  # type: ignore[arg-type]
    return (
        np.array([q.t_s for q in s]),
        np.array([q.depth_mm for q in s]),
        np.array([q.wrench for q in s]),
    )


def _measured(result: SimulationResult, *, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy thrust as a sensor gives it (0.05 N noise, 0.2 N at 133 Hz, 1.3 N bias), tared
    over the first 0.2 s in air as the recognizer does."""
    t, depth, wrench = _samples(result, seed=seed)
    thrust = wrench[:, 2]
    return depth, thrust - thrust[t <= t[0] + 0.2].mean()


def _clean_1khz(result: SimulationResult) -> tuple[np.ndarray, np.ndarray]:
    """The noise-free thrust sampled at 1 kHz while the tip advances at the feed speed."""
    _, depth, wrench = _samples(
        result, noise_n=0.0, vibration_n=0.0, bias_n=0.0, lateral_n=0.0, torque_nm=0.0
    )
    return depth, wrench[:, 2]


def _found(v: float | None) -> float:
    assert v is not None, "boundary not found"
    return v


def _shifted(path: ScrewPath, offset_mm: tuple[float, float, float]) -> ScrewPath:
    return ScrewPath(tuple(path.entry + offset_mm), tuple(path.target + offset_mm))


@pytest.fixture(scope="module")
def paths(default_phantom: Phantom) -> list[ScrewPath]:
    """Three parallel paths through one phantom, 2 mm apart."""
    p0 = default_phantom.default_path()
    return [_shifted(p0, off) for off in ((0, 0, 0), (2.0, 0, 0), (0, -2.0, 0))]


@pytest.fixture(scope="module")
def planned(default_index: CloudIndex, paths: list[ScrewPath]) -> list[SimulationResult]:
    """The plans' simulations, with the prior material (only their design columns matter)."""
    return [simulate(default_index, p) for p in paths]


@pytest.fixture(scope="module")
def truth(default_index: CloudIndex, paths: list[ScrewPath]) -> list[SimulationResult]:
    """What the bone really does: the same paths with the true material."""
    return [simulate(default_index, p, material=TRUE) for p in paths]


@pytest.mark.parametrize("rule", ["point", "tip"])
def test_design_matrix_times_material_is_the_simulated_force(default_index, paths, rule):
    r = simulate(default_index, paths[0], material=TRUE, layer_rule=rule, a=0.4)
    a = design_matrix(r, r.depth_mm)
    assert a.shape == (r.depth_mm.size, 5)
    np.testing.assert_allclose(a @ TRUE_VEC, r.force_n, rtol=1e-12, atol=1e-12)
    # between steps the columns interpolate linearly, as the force does
    x = np.array([1.2345, 3.3333, 7.777])
    np.testing.assert_allclose(
        a_x := design_matrix(r, x) @ TRUE_VEC, np.interp(x, r.depth_mm, r.force_n)
    )
    assert np.all(a_x > 0)
    with pytest.raises(InvalidParameters, match="simulated range"):
        design_matrix(r, np.array([r.depth_mm[-1] + 1.0]))


@pytest.mark.parametrize("sampling", ["simulation steps", "1 kHz"])
def test_noise_free_curve_gives_back_all_five_parameters(planned, truth, sampling):
    r_true = truth[0]
    curve = (
        (r_true.depth_mm, r_true.force_n) if sampling == "simulation steps" else _clean_1khz(r_true)
    )
    fit = fit_material(planned[0], curve)
    rel = _rel_err(fit.material)
    _show(f"noise-free, {sampling}", rel)
    np.testing.assert_allclose(rel, 0.0, atol=1e-6)  # the model is exactly linear: ~1e-14
    assert fit.converged
    assert fit.rmse_n < 1e-9
    assert fit.a_fixed == 0.5
    assert fit.layer_rule == "point"
    assert fit.note == A_NOT_IDENTIFIABLE
    for name, layer in fit.layers.items():
        assert layer.fitted, name
        assert layer.reason is None
        assert layer.r2 == pytest.approx(1.0, abs=1e-12)
    if sampling == "1 kHz":
        # 0.5 mm/s at 1 kHz: 2000 samples per mm of tip travel
        assert fit.layers["cancellous"].n == pytest.approx(2000 * 3.96, rel=0.02)
        assert fit.n_samples == curve[0].size


def test_noisy_curve_of_one_path(planned, truth):
    """One path: K within 1 %, E within 5 % (E's columns are ~2000x smaller than K's and the
    elastic force is ~0.1 N against 0.15 N of noise: E_p1 is the weakest, ~2.3 % RMS over seeds)."""
    fit = fit_material(planned[0], _measured(truth[0], seed=0))
    rel = _rel_err(fit.material)
    _show("noisy, one path", rel)
    assert fit.converged
    np.testing.assert_allclose(rel[:3], 0.0, atol=0.01)
    np.testing.assert_allclose(rel[3:], 0.0, atol=0.05)
    for name in ("E_p1", "E_p2"):
        se = fit.stderr[name]
        assert se is not None
        assert abs(getattr(fit.material, name) - getattr(TRUE, name)) < 3 * se
    assert fit.stderr["E_p1"] < 0.1 * TRUE.E_p1  # type: ignore[operator]
    # the residual is the sensor's noise: 0.05 N Gaussian and the 0.2 N sinusoid (0.141 N RMS)
    assert fit.rmse_n == pytest.approx(np.hypot(0.05, 0.2 / np.sqrt(2)), rel=0.05)
    for name in ("cortical1", "cancellous", "cortical2"):
        layer = fit.layers[name]
        assert layer.fitted, name
        assert layer.rmse_n == pytest.approx(0.15, rel=0.1), name
        assert layer.r2 is not None
        assert layer.r2 > 0.9, name


def test_three_paths_of_one_phantom_fitted_at_once(planned, truth):
    curves = [_measured(r, seed=10 + k) for k, r in enumerate(truth)]
    fit = fit_material(planned, curves)
    rel = _rel_err(fit.material)
    _show("noisy, three paths", rel)
    assert fit.converged
    assert fit.n_samples == sum(c[0].size for c in curves)
    np.testing.assert_allclose(rel[:3], 0.0, atol=0.005)
    np.testing.assert_allclose(rel[3:], 0.0, atol=0.05)
    # noise-free, the three paths together are exact too
    clean = fit_material(planned, [(r.depth_mm, r.force_n) for r in truth])
    np.testing.assert_allclose(_rel_err(clean.material), 0.0, atol=1e-6)


def test_tip_rule_is_fitted_layer_by_layer(default_index, paths):
    plan = simulate(default_index, paths[0], layer_rule="tip")
    r_true = simulate(default_index, paths[0], material=TRUE, layer_rule="tip")
    depth, force = _clean_1khz(r_true)
    fit = fit_material(plan, (depth, force))
    _show("tip rule, noise-free 1 kHz", _rel_err(fit.material))
    np.testing.assert_allclose(_rel_err(fit.material), 0.0, atol=1e-6)
    assert fit.layer_rule == "tip"
    assert fit.converged
    assert "cortical1:" in fit.message
    assert "cortical2:" in fit.message
    # each layer used only samples with the tip inside it, away from the steps at its ends
    b1, b2, b3 = (
        _found(v) for v in (r_true.boundaries.B1, r_true.boundaries.B2, r_true.boundaries.B3)
    )
    n_c1 = fit.layers["cortical1"].n
    assert n_c1 == pytest.approx(2000 * (b2 - b1), abs=2 * 100)
    # a layer's fit does not see the others: a wrong cancellous force leaves cortex 1 alone
    spoiled = force.copy()
    spoiled[(depth > b2 + 0.1) & (depth < b3 - 0.1)] *= 1.3
    fit2 = fit_material(plan, (depth, spoiled))
    assert fit2.material.K_p1 == pytest.approx(TRUE.K_p1, rel=1e-9)
    assert fit2.material.E_p2 == pytest.approx(TRUE.E_p2, rel=1e-9)
    assert 1.2 * TRUE.K_s < fit2.material.K_s < 1.3 * TRUE.K_s
    # the point rule on the same samples is a different model: not exact
    point = fit_material(plan, (depth, force), layer_rule="point")
    assert point.rmse_n > 1e-3


def test_noisy_tip_rule_on_three_paths(default_index, paths):
    """Eq. 4 layer by layer: K and E_p2 are found; E_p1 is not, and its standard error says so.

    Inside cortex 1 the tip rule's K column (the cone's growing cross-section) and the E column
    (d^2) are nearly collinear (cosine 0.9995 here), so E_p1 is ~100 % uncertain from one path
    and ~60 % from three; the point rule (other tests) separates them.
    """
    plans = [simulate(default_index, p, layer_rule="tip") for p in paths]
    curves = [
        _measured(simulate(default_index, p, material=TRUE, layer_rule="tip"), seed=20 + k)
        for k, p in enumerate(paths)
    ]
    fit = fit_material(plans, curves)
    rel = _rel_err(fit.material)
    _show("tip rule, noisy, three paths", rel)
    assert fit.converged
    np.testing.assert_allclose(rel[:3], 0.0, atol=0.02)
    assert abs(rel[4]) < 0.05, "E_p2"
    se_e1 = fit.stderr["E_p1"]
    assert se_e1 is not None
    assert se_e1 > 0.2 * TRUE.E_p1, "E_p1 is flagged as poorly determined"
    assert abs(fit.material.E_p1 - TRUE.E_p1) < 3 * se_e1
    print(f"tip rule E_p1 standard error {100 * se_e1 / TRUE.E_p1:.0f} %")


def test_a_is_not_identifiable_it_is_absorbed_into_k_and_e(default_index, paths):
    """Data made with a = 0.3, fitted with a design at a = 0.5: as good a fit, scaled K and E."""
    r_true = simulate(default_index, paths[0], material=TRUE, a=0.3)
    fit = fit_material(simulate(default_index, paths[0], a=0.5), (r_true.depth_mm, r_true.force_n))
    assert fit.a_fixed == 0.5
    assert fit.rmse_n < 1e-9
    expected = TRUE_VEC * np.array([0.3 / 0.5] * 3 + [0.7 / 0.5] * 2)
    np.testing.assert_allclose(fit.material.as_tuple(), expected, rtol=1e-9)


def test_layer_without_samples_keeps_the_prior(default_index, paths):
    """A path that stops in the cancellous layer never meets cortex 2."""
    p0 = paths[0]
    short = ScrewPath(p0.entry_mm, tuple(p0.entry + 3.0 * p0.axis))
    r_true = simulate(default_index, short, material=TRUE)
    prior = Material(K_p2=0.001, E_p2=0.5)
    fit = fit_material(
        simulate(default_index, short), (r_true.depth_mm, r_true.force_n), prior=prior
    )
    c2 = fit.layers["cortical2"]
    assert not c2.fitted
    assert c2.n == 0
    assert c2.reason is not None
    assert "0 samples" in c2.reason
    assert c2.rmse_n is None
    assert c2.r2 is None
    assert (fit.material.K_p2, fit.material.E_p2) == (0.001, 0.5)
    assert fit.converged, "the layers that could be fitted were"
    for name, value in (("K_p1", TRUE.K_p1), ("K_s", TRUE.K_s), ("E_p1", TRUE.E_p1)):
        assert getattr(fit.material, name) == pytest.approx(value, rel=1e-9), name


def test_too_few_samples_in_a_layer(planned, truth):
    r_true = truth[0]  # 30 simulation steps with the tip in each cortex, 79 in the cancellous
    fit = fit_material(planned[0], (r_true.depth_mm, r_true.force_n), min_samples=40)
    for name in ("cortical1", "cortical2"):
        layer = fit.layers[name]
        assert not layer.fitted
        assert layer.n == 30
        assert layer.reason == f"30 samples with the tip in {name}, fewer than min_samples=40"
        assert layer.rmse_n is not None, "statistics are still reported, with the prior"
    assert fit.material == dataclasses.replace(PRIOR, K_s=fit.material.K_s)
    assert fit.stderr["K_p1"] is None
    assert fit.stderr["K_s"] is not None
    assert fit.layers["cancellous"].fitted
    assert fit.converged
    # nothing fittable at all: reported, not raised
    none = fit_material(planned[0], (r_true.depth_mm, r_true.force_n), min_samples=10_000)
    assert not none.converged
    assert "no layer" in none.message
    assert none.material == PRIOR


def test_degenerate_columns_are_reported_not_raised(planned, truth):
    plan, r_true = planned[0], truth[0]
    curve = (r_true.depth_mm, r_true.force_n)
    no_canc = dataclasses.replace(plan, area_removed_mm2=plan.area_removed_mm2 * [1.0, 0.0, 1.0])
    fit = fit_material(no_canc, curve)
    canc = fit.layers["cancellous"]
    assert not canc.fitted
    assert canc.reason is not None
    assert "K_s" in canc.reason
    assert "all zero" in canc.reason
    assert fit.material.K_s == PRIOR.K_s
    # two layers with identical columns cannot be told apart
    n = plan.area_removed_mm2
    twin = dataclasses.replace(plan, area_removed_mm2=np.stack([n[:, 0], n[:, 1], n[:, 0]], axis=1))
    fit = fit_material(twin, curve)
    assert not fit.converged
    assert "linearly dependent" in fit.message
    assert fit.material == PRIOR
    assert all(not layer.fitted for layer in fit.layers.values())


def test_samples_outside_the_simulated_range_are_dropped(planned, truth):
    r_true = truth[0]
    x = np.concatenate([[-5.0, -3.0], r_true.depth_mm])
    f = np.concatenate([[0.0, 0.0], r_true.force_n])
    fit = fit_material(planned[0], (x, f))
    assert "2 samples outside" in fit.message
    assert fit.n_samples == r_true.depth_mm.size
    np.testing.assert_allclose(_rel_err(fit.material), 0.0, atol=1e-6)


def test_unsorted_depths_are_fine(planned, truth):
    r_true = truth[0]
    order = np.random.default_rng(0).permutation(r_true.depth_mm.size)
    fit = fit_material(planned[0], (r_true.depth_mm[order], r_true.force_n[order]))
    np.testing.assert_allclose(_rel_err(fit.material), 0.0, atol=1e-6)


def test_invalid_inputs(default_index, planned, truth):
    plan = planned[0]
    x, f = truth[0].depth_mm, truth[0].force_n
    cases = [
        ((plan, (x, f[:-1])), {}, "equal length"),
        ((plan, (x[:1], f[:1])), {}, "at least 2"),
        ((plan, (x, np.where(x > 3, np.nan, f))), {}, "force_n sample .* not finite"),
        ((plan, (np.where(x > 3, np.inf, x), f)), {}, "depth_mm sample .* not finite"),
        ((plan, (x, f, f)), {}, "pair"),
        ((plan, "abc"), {}, "pair"),
        ((planned, [(x, f)]), {}, "3 results but 1 curves"),
        (([], []), {}, "non-empty"),
        ((plan, (x + 100.0, f)), {}, "within the simulated depth range"),
        ((plan, (x, f)), {"min_samples": 0}, "min_samples"),
        ((plan, (x, f)), {"layer_rule": "both"}, "layer_rule"),
    ]
    for args, kwargs, match in cases:
        assert isinstance(kwargs, dict)
        with pytest.raises(InvalidParameters, match=match):
            fit_material(*args, **kwargs)
    # K_area carries across steps (spec section 11): curves simulated at two steps fit together
    coarse = simulate(default_index, plan.path, step_mm=0.1)
    assert fit_material([plan, coarse], [(x, f), (x, f)]).converged
    tip = simulate(default_index, plan.path, layer_rule="tip")
    with pytest.raises(InvalidParameters, match="mix layer rules"):
        fit_material([plan, tip], [(x, f), (x, f)])
    other_a = simulate(default_index, plan.path, a=0.3)
    with pytest.raises(InvalidParameters, match="a=0.3"):
        fit_material([plan, other_a], [(x, f), (x, f)])


# --- CSV -----------------------------------------------------------------------------------


def test_csv_thrust_layout():
    text = "depth_mm,force_n\n0.0,0.0\n0.5,1.25\n# a comment\n\n1.0,2.5e0\n"
    depth, force = read_force_csv(text)
    np.testing.assert_array_equal(depth, [0.0, 0.5, 1.0])
    np.testing.assert_array_equal(force, [0.0, 1.25, 2.5])
    d2, f2 = read_force_csv(b" Depth_mm , Force_N \r\n1,2\r\n3,4\r\n")
    np.testing.assert_array_equal(d2, [1.0, 3.0])
    np.testing.assert_array_equal(f2, [2.0, 4.0])


def test_csv_wrench_layout_from_the_simulated_sensor(planned, truth, tmp_path):
    """A logged stream on a tilted sensor axis: thrust = F . n, tared, then fitted."""
    axis = np.array([0.0, 0.6, 0.8])
    t, depth, wrench = _samples(truth[0], seed=5, axis_sensor=tuple(axis))
    rows = np.column_stack([t, depth, wrench])
    path = tmp_path / "run.csv"
    np.savetxt(path, rows, delimiter=",", header="t_s,depth_mm,fx,fy,fz,tx,ty,tz", comments="")
    d_csv, f_csv = read_force_csv(path, axis_sensor=(0.0, 3.0, 4.0), tare_s=0.2)
    np.testing.assert_allclose(d_csv, depth, rtol=1e-15)
    thrust = wrench[:, :3] @ axis
    in_tare = t - t[0] < 0.2 - 1e-9  # the recognizer's rule: the sample at 0.2 s is not in it
    assert np.count_nonzero(in_tare) == 200
    np.testing.assert_allclose(f_csv, thrust - thrust[in_tare].mean(), rtol=1e-12, atol=1e-12)
    assert abs(f_csv[depth < 0].mean()) < 0.02, "tared: no bias left in air"
    fit = fit_material(planned[0], (d_csv, f_csv))
    rel = _rel_err(fit.material)
    _show("from CSV, tilted sensor", rel)
    np.testing.assert_allclose(rel[:3], 0.0, atol=0.01)
    np.testing.assert_allclose(rel[3:], 0.0, atol=0.05)
    # the path given as a str works too, and no tare keeps the bias
    _, raw = read_force_csv(str(path), axis_sensor=tuple(axis))
    assert raw[depth < -0.5].mean() == pytest.approx(1.3 * 0.8, abs=0.02)  # bias along n


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("\n\n# only a comment\n", "empty"),
        ("depth_mm,force_n\n", "no data rows"),
        ("depth,force\n1,2\n", "unknown CSV header 'depth,force'.*expected 'depth_mm,force_n'"),
        ("t_s,depth_mm,fx,fy,fz\n0,0,0,0,0\n", "unknown CSV header"),
        ("depth_mm,force_n\n0,1\n0.5,abc\n", "line 3, column force_n: 'abc' is not a number"),
        ("depth_mm,force_n\n0,1\n0.5,\n", "line 3, column force_n: '' is not a number"),
        ("depth_mm,force_n\n0,1\nnan,2\n", "line 3, column depth_mm: 'nan' is not finite"),
        ("depth_mm,force_n\n0,1\n1,inf\n", "line 3, column force_n: 'inf' is not finite"),
        ("depth_mm,force_n\n0,1,2\n", "line 2 has 3 cells, expected 2"),
        ("depth_mm,force_n\n0,1\n", "tare_s needs"),
    ],
)
def test_bad_csv_is_refused_with_a_message(text, match):
    tare = 0.2 if "tare" in match else 0.0
    with pytest.raises(InvalidParameters, match=match):
        read_force_csv(text, tare_s=tare)


def test_bad_csv_files_and_options(tmp_path):
    with pytest.raises(InvalidParameters, match="cannot read the CSV file 'missing.csv'"):
        read_force_csv(tmp_path / "missing.csv")
    latin = tmp_path / "latin.csv"
    latin.write_bytes("depth_mm,force_n\n0,1\n# \xe9\n".encode("latin-1"))
    with pytest.raises(InvalidParameters, match="not UTF-8"):
        read_force_csv(latin)
    wrench = "t_s,depth_mm,fx,fy,fz,tx,ty,tz\n0,0,1,2,3,0,0,0\n"
    with pytest.raises(InvalidParameters, match="axis_sensor"):
        read_force_csv(wrench, axis_sensor=(0.0, 0.0, 0.0))
    with pytest.raises(InvalidParameters, match="tare_s"):
        read_force_csv(wrench, tare_s=-1.0)
    _, f = read_force_csv(wrench, axis_sensor=(1.0, 0.0, 0.0))
    np.testing.assert_array_equal(f, [1.0])
