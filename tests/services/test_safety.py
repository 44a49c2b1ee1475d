"""The safety verdict (issue 11 item 7): when may a plan arm its automatic stop?"""

from __future__ import annotations

import dataclasses

import pytest

from services.errors import InvalidParameters
from services.force import Material, simulate
from services.geometry import ScrewPath
from services.prediction import predict_switch_positions
from services.safety import safety_verdict


@pytest.fixture(scope="module")
def phantom_run(default_phantom, default_index):
    r = simulate(default_index, default_phantom.default_path())
    return r, predict_switch_positions(r)


@pytest.mark.parametrize("stop_at", [3, 4, 5])
def test_clean_phantom_stop_is_feasible_with_depth_and_margin(phantom_run, stop_at):
    r, pred = phantom_run
    b = r.boundaries
    v = safety_verdict(r, pred, stop_at=stop_at)
    assert v.stop_feasible, v.reasons
    assert v.reasons == ()
    # STOP one debounce (0.1 s at 0.5 mm/s) after the predicted switch into the stop state
    assert v.stop_depth_mm == pytest.approx(pred[f"P_s{stop_at}"] + 0.05)
    assert v.margin_to_far_surface_mm == pytest.approx(b.B4 - v.stop_depth_mm)
    layer = {3: (b.B2, b.B3), 4: (b.B3, b.B4), 5: (b.B4, b.B4 + 1.5)}[stop_at]
    assert layer[0] < v.stop_depth_mm < layer[1], "the stop lands in the layer it is named for"
    if stop_at == 4:
        assert 0.5 <= v.margin_to_far_surface_mm <= 1.2  # cortex 2 is 1.5 mm thick
    if stop_at == 5:
        assert v.margin_to_far_surface_mm < 0


def test_issue_case_path_wholly_in_cancellous_bone_is_refused(default_index):
    """Issue 11: (-2, 3.975, 5) -> (10, 3.975, 5) lies in the phantom's cancellous core; it
    used to STOP "reached cortical 2" while still in cancellous bone."""
    r = simulate(default_index, ScrewPath((-2.0, 3.975, 5.0), (10.0, 3.975, 5.0)))
    assert [ly.kind for ly in r.layers] == ["cancellous"]
    assert r.layers[0].start_mm == pytest.approx(2.0, abs=0.1)  # the phantom's x = 0 face
    assert r.layers[0].end_mm == pytest.approx(10.0, abs=0.1)
    assert r.boundaries.found == ()
    for stop_at in (3, 4, 5):
        v = safety_verdict(r, predict_switch_positions(r), stop_at=stop_at)
        assert not v.stop_feasible
        assert v.stop_depth_mm is None
        assert any("No cortex" in s for s in v.reasons)


def test_path_missing_the_bone_is_refused(default_index):
    r = simulate(default_index, ScrewPath((50.0, 50.0, 0.0), (50.0, 50.0, 10.0)))
    v = safety_verdict(r, predict_switch_positions(r), stop_at=4)
    assert not v.stop_feasible
    assert any("does not meet bone" in s for s in v.reasons)
    assert v.margin_to_far_surface_mm is None


def test_path_ending_in_cancellous_bone_cannot_stop_in_cortex_2(default_phantom, default_index):
    p = default_phantom.default_path()
    r = simulate(default_index, ScrewPath(p.entry_mm, tuple(p.point_at(4.0))), overrun_mm=0.5)
    v = safety_verdict(r, predict_switch_positions(r), stop_at=4)
    assert not v.stop_feasible
    assert any("No second cortex" in s for s in v.reasons)


def test_contact_threshold_near_zero_is_refused(default_phantom, default_index):
    """Cancellous bone that cuts at almost no force: f_th1 = f_s ~ 0 N fires on noise."""
    mat = Material(K_s=0.01)
    # the tip rule: no cortex-1 shoulder force averaged into f_s
    r = simulate(default_index, default_phantom.default_path(), material=mat, layer_rule="tip")
    assert r.key.f_s < 0.3
    v = safety_verdict(r, predict_switch_positions(r), stop_at=4)
    assert not v.stop_feasible
    assert any("too close to 0 N" in s for s in v.reasons)


def test_peaks_that_do_not_stand_out_are_refused(default_phantom, default_index):
    """Cortex that cuts no harder than cancellous bone: eq. 6 cannot separate the states."""
    mat = Material(K_p1=0.5, K_s=5.0, K_p2=0.5, E_p1=0.0, E_p2=0.0)
    r = simulate(default_index, default_phantom.default_path(), material=mat)
    assert r.key.f_peak1 < 1.5 * r.key.f_s
    v = safety_verdict(r, predict_switch_positions(r), stop_at=4)
    assert not v.stop_feasible
    assert any("first cortical peak" in s for s in v.reasons)
    assert any("second cortical peak" in s for s in v.reasons)


def test_switches_out_of_order_or_outside_their_layers_are_refused(phantom_run):
    r, pred = phantom_run
    swapped = dict(pred, P_s3=pred["P_s4"], P_s4=pred["P_s3"])
    v = safety_verdict(r, swapped, stop_at=4)
    assert not v.stop_feasible
    assert any("comes before the previous one" in s for s in v.reasons)
    assert any("P_s4" in s and "outside its layer" in s for s in v.reasons)
    missing = dict(pred, P_s4=None)
    v = safety_verdict(r, missing, stop_at=4)
    assert not v.stop_feasible
    assert any("does not reach state 4" in s for s in v.reasons)
    assert v.stop_depth_mm is None
    # a stop at 3 does not depend on the later switches
    assert safety_verdict(r, missing, stop_at=3).stop_feasible


def test_scan_too_coarse_for_the_cortices_is_refused(phantom_run):
    r, pred = phantom_run
    coarse = dataclasses.replace(r, voxel_extent_mm=1.0)  # 1.5 mm cortices < two 1 mm voxels
    v = safety_verdict(coarse, pred, stop_at=4)
    assert not v.stop_feasible
    assert sum("too coarse" in s for s in v.reasons) == 2


def test_small_margin_to_the_far_surface_is_refused(phantom_run):
    r, pred = phantom_run
    v = safety_verdict(r, pred, stop_at=4, min_margin_mm=2.0)
    assert not v.stop_feasible
    assert any("to the far surface" in s for s in v.reasons)


def test_no_stop_planned_is_not_feasible_and_bad_stop_at_raises(phantom_run):
    r, pred = phantom_run
    v = safety_verdict(r, pred, stop_at=None)
    assert not v.stop_feasible
    assert any("stop_at is none" in s for s in v.reasons)
    assert v.as_dict()["stop_feasible"] is False
    with pytest.raises(InvalidParameters, match="stop_at"):
        safety_verdict(r, pred, stop_at=2)
    with pytest.raises(InvalidParameters, match="min_margin_mm"):
        safety_verdict(r, pred, stop_at=4, min_margin_mm=float("nan"))
