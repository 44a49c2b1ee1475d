"""Plan parameters (the HTTP models) to the core's value types, and results back."""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from typing import Any

from app import schemas
from services import force, prediction, recognizer
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex

UNITS = {
    "depth_mm": "mm of tip depth along the path, 0 at the entry",
    "force_N": "N",
    "density": "points per mm^3",
    "K": "N per point per simulation step (tied to point density and step)",
    "K_area": "N per mm^2 of bone cross-section removed (resolution independent)",
    "E": "N per mm^2",
}


def drill_of(p: schemas.PlanParams) -> Drill:
    d = p.drill
    return Drill(
        diameter_mm=d.diameter_mm,
        vertex_angle_deg=d.vertex_angle_deg,
        feed_mm_s=d.feed_mm_s,
        spindle_rpm=d.spindle_rpm,
    )


def material_of(m: schemas.MaterialIn) -> force.Material:
    return force.Material(K_p1=m.K_p1, K_s=m.K_s, K_p2=m.K_p2, E_p1=m.E_p1, E_p2=m.E_p2)


def path_of(p: schemas.PlanParams) -> ScrewPath:
    e, t = p.entry_mm, p.target_mm
    return ScrewPath((e[0], e[1], e[2]), (t[0], t[1], t[2]))


def recognizer_settings_of(p: schemas.PlanParams) -> recognizer.RecognizerSettings:
    r = p.recognition
    ax = r.axis_sensor
    return recognizer.RecognizerSettings(
        debounce_s=r.debounce_s,
        tare_s=r.tare_s,
        filter_window_s=r.filter_window_s,
        axis_sensor=(ax[0], ax[1], ax[2]),
        stop_at=r.stop_at,
        depth_margin_mm=r.depth_margin_mm,
        ceiling_factor=r.ceiling_factor,
        stall_timeout_s=r.stall_timeout_s,
        feed_mm_s=p.drill.feed_mm_s,
        start_depth_mm=p.simulation.x_start_mm,
    )


def with_overrides(p: schemas.PlanParams, o: schemas.SimulateIn | None) -> schemas.PlanParams:
    if o is None:
        return p
    update = {k: v for k, v in o.model_dump(exclude_none=True).items()}
    return schemas.PlanParams.model_validate(p.model_dump() | update)


def simulate_plan(index: CloudIndex, p: schemas.PlanParams) -> force.SimulationResult:
    """The plan's thrust simulation with its predicted switch positions (spec sections 5, 6)."""
    s = p.simulation
    result = force.simulate(
        index,
        path_of(p),
        drill=drill_of(p),
        material=material_of(p.material),
        step_mm=s.step_mm,
        a=s.a,
        layer_rule=s.layer_rule,
        k1=p.recognition.k1,
        k2=p.recognition.k2,
        x_start_mm=s.x_start_mm,
        overrun_mm=s.overrun_mm,
        w_seg_mm=s.w_seg_mm,
    )
    return prediction.with_predictions(result, settings=recognizer_settings_of(p))


class SimulationCache:
    """Recent simulations by (scan, parameters): a plan's page, plot and export share one."""

    def __init__(self, size: int = 32) -> None:
        self._items: OrderedDict[str, force.SimulationResult] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()

    def get(self, index: CloudIndex, scan_id: str, p: schemas.PlanParams) -> force.SimulationResult:
        key = scan_id + p.model_dump_json()
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                return hit
        result = simulate_plan(index, p)
        with self._lock:
            self._items[key] = result
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return result


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def summary_of(r: force.SimulationResult) -> dict[str, Any]:
    """The simulation's key numbers (stored on the plan and exported with it)."""
    k, th = r.key, r.thresholds
    pv = r.point_volume_mm3
    return {
        "boundaries_mm": {n: _num(v) for n, v in r.boundaries.as_dict().items()},
        "key_parameters": {
            n: _num(getattr(k, n)) for n in ("f_peak1", "f_peak2", "f_s", "h_p1", "h_s", "h_p2")
        },
        "thresholds": {
            n: None if th is None else _num(getattr(th, n))
            for n in ("f_th1", "f_th2", "f_th3", "f_th4")
        },
        "predicted_switch_mm": {
            n: _num((r.predicted_switch_mm or {}).get(n)) for n in ("P_s2", "P_s3", "P_s4", "P_s5")
        },
        "path_length_mm": r.path.length_mm,
        "K_area_N_mm2": None
        if pv is None
        else r.material.k_area(point_volume_mm3=pv, step_mm=r.step_mm),
        "warnings": list(r.warnings),
    }


def simulation_out(r: force.SimulationResult) -> schemas.SimulationOut:
    summ = summary_of(r)
    return schemas.SimulationOut(
        depth_mm=r.depth_mm.tolist(),
        force_N=r.force_n.tolist(),
        cutting_N=r.cutting_n.tolist(),
        elastic_N=r.elastic_n.tolist(),
        density=r.density_per_mm3.tolist(),
        tip_layer=r.tip_layer.astype(int).tolist(),
        boundaries_mm=schemas.Boundaries(**summ["boundaries_mm"]),
        key_parameters=schemas.KeyParametersOut(**summ["key_parameters"]),
        thresholds=schemas.ThresholdsOut(**summ["thresholds"]),
        predicted_switch_mm=schemas.SwitchPositions(**summ["predicted_switch_mm"]),
        step_mm=r.step_mm,
        a=r.a,
        layer_rule=r.layer_rule,
        point_volume_mm3=r.point_volume_mm3,
        K_area_N_mm2=summ["K_area_N_mm2"],
        units=UNITS,
        warnings=summ["warnings"],
    )
