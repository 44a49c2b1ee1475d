"""Can the automatic stop of a plan work on this path? A verdict with reasons in plain words.

Spec section 11 and api.md (``safety``). The recognizer's thresholds and its STOP come from
the simulation, so every doubt about the simulated layers is a doubt about the stop. The
verdict is *not feasible* when any of these holds:

- the path does not meet bone;
- the layer the plan stops at is not there (no cancellous bone or canal after a first cortex
  for ``stop_at = 3``, no second cortex for 4, no far surface for 5);
- the eq. 6 thresholds do not separate the states: the contact threshold ``f_th1 = f_s`` (and
  for ``stop_at = 5`` the exit threshold ``f_th4 = f_s``) below ``min_threshold_n`` (sensor
  noise and the spindle's vibration, 0.05 N and 0.2 N in the simulator's defaults, would
  cross it), or a cortical peak less than ``min_peak_ratio`` times ``f_s``;
- the predicted switch positions are missing, out of order, or outside their layers;
- a cortex the stop relies on is thinner than two voxels along the path (the scan is too
  coarse to place it);
- the predicted stop leaves less than ``min_margin_mm`` to the far surface (``stop_at`` 3, 4).

``stop_depth_mm`` is where the drill tip is predicted to be when STOP is emitted: the
predicted switch into the stop state plus one debounce delay of feed. ``margin_to_far_surface_mm``
is ``B4`` minus that depth (negative past the far surface, as planned for ``stop_at = 5``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from services.errors import InvalidParameters
from services.force import SimulationResult

__all__ = ["SafetyVerdict", "safety_verdict"]

_STATE_NAMES = {3: "cancellous bone", 4: "the second cortex", 5: "the exit (penetration)"}


@dataclass(frozen=True)
class SafetyVerdict:
    """Whether the plan's automatic stop can work, and why not.

    Attributes
    ----------
    stop_feasible : bool
    reasons : tuple of str
        Plain sentences, empty when feasible.
    stop_depth_mm : float or None
        Predicted tip depth at STOP (mm), None when it cannot be predicted.
    margin_to_far_surface_mm : float or None
        Far surface ``B4`` minus ``stop_depth_mm`` (mm), None when either is unknown.
    """

    stop_feasible: bool
    reasons: tuple[str, ...]
    stop_depth_mm: float | None
    margin_to_far_surface_mm: float | None

    def as_dict(self) -> dict[str, object]:
        return {
            "stop_feasible": self.stop_feasible,
            "reasons": list(self.reasons),
            "stop_depth_mm": self.stop_depth_mm,
            "margin_to_far_surface_mm": self.margin_to_far_surface_mm,
        }


def _fmt(v: float) -> str:
    return f"{v:.2f}"


def safety_verdict(
    result: SimulationResult,
    predicted_switch_mm: Mapping[str, float | None] | None,
    *,
    stop_at: int | None,
    min_threshold_n: float = 0.3,
    min_peak_ratio: float = 1.5,
    min_margin_mm: float = 0.5,
    debounce_s: float = 0.1,
    switch_tolerance_mm: float = 0.3,
) -> SafetyVerdict:
    """The safety verdict of one simulated path for a plan's ``stop_at``.

    Parameters
    ----------
    result : SimulationResult
    predicted_switch_mm : mapping or None
        ``P_s2..P_s5`` (mm) from ``predict_switch_positions`` over ``result``.
    stop_at : {3, 4, 5} or None
        The state at which the recognizer emits STOP; None: no automatic stop.
    min_threshold_n : float
        Lowest usable contact/exit threshold ``f_s`` (N).
    min_peak_ratio : float
        Lowest ``f_peak / f_s`` for eq. 6 to separate cortex from cancellous bone.
    min_margin_mm : float
        Least distance (mm) between the predicted stop and the far surface for stops 3 and 4.
    debounce_s : float
        The recognizer's debounce delay (s): STOP comes this long after the switch.
    switch_tolerance_mm : float
        How far (mm) a predicted switch may lie before its layer's start (the filter and the
        cone's tip make force switches lag or lead the boundaries a little).
    """
    if stop_at not in (3, 4, 5, None):
        raise InvalidParameters(f"stop_at must be 3, 4, 5 or None, got {stop_at!r}")
    for name, value in (
        ("min_threshold_n", min_threshold_n),
        ("min_peak_ratio", min_peak_ratio),
        ("min_margin_mm", min_margin_mm),
        ("debounce_s", debounce_s),
        ("switch_tolerance_mm", switch_tolerance_mm),
    ):
        if not (math.isfinite(value) and value >= 0):
            raise InvalidParameters(f"{name} must be finite and >= 0, got {value!r}")
    b = result.boundaries
    pred = dict(predicted_switch_mm or {})
    reasons: list[str] = []
    if stop_at is None:
        reasons.append("No automatic stop is planned (stop_at is none): stop the drill by hand.")
    if not result.layers:
        reasons.append(
            "The path does not meet bone (or only traces of it), so there is no layer to stop at."
        )
    elif b.B1 is None:
        reasons.append(
            "No cortex along this path (its bone volume fraction never reaches the cortical "
            "level), so the drilling states cannot be told apart and there is no layer to stop at."
        )
    stop = stop_at if stop_at is not None else 0
    reasons.extend(_layer_reasons(result, stop))
    reasons.extend(_threshold_reasons(result, stop, min_threshold_n, min_peak_ratio))
    reasons.extend(_switch_reasons(result, pred, stop, switch_tolerance_mm))
    reasons.extend(_coarse_reasons(result, stop))

    stop_depth = None
    margin = None
    if stop:
        p_stop = pred.get(f"P_s{stop}")
        if p_stop is not None:
            stop_depth = float(p_stop) + result.drill.feed_mm_s * debounce_s
        if stop_depth is not None and b.B4 is not None and b.B3 is not None:
            margin = float(b.B4) - stop_depth
            if stop < 5 and margin < min_margin_mm:
                reasons.append(
                    f"The predicted stop at {_fmt(stop_depth)} mm leaves {_fmt(margin)} mm to "
                    f"the far surface (at {_fmt(b.B4)} mm), less than {min_margin_mm:g} mm."
                )
    return SafetyVerdict(
        stop_feasible=not reasons,
        reasons=tuple(dict.fromkeys(reasons)),
        stop_depth_mm=stop_depth,
        margin_to_far_surface_mm=margin,
    )


def _layer_reasons(result: SimulationResult, stop: int) -> list[str]:
    """The layer the stop needs is missing."""
    b = result.boundaries
    reasons: list[str] = []
    if stop and b.B1 is not None:
        if b.B2 is None:
            reasons.append(
                "No cancellous bone or marrow canal is found behind the first cortex, so the "
                f"stop at {_STATE_NAMES[stop]} cannot be recognised."
            )
        elif stop >= 4 and b.B3 is None:
            reasons.append(
                f"No second cortex is found along the path, so the stop at {_STATE_NAMES[stop]} "
                "cannot be recognised."
            )
        elif stop == 5 and b.B4 is None:
            reasons.append(
                "The path ends inside the second cortex (no far surface), so the exit cannot be "
                "recognised; lengthen the path."
            )
    return reasons


def _threshold_reasons(
    result: SimulationResult, stop: int, min_threshold_n: float, min_peak_ratio: float
) -> list[str]:
    """The eq. 6 thresholds do not separate the states."""
    b, key, th = result.boundaries, result.key, result.thresholds
    reasons: list[str] = []
    if stop and b.B2 is not None:
        if th is None or key.f_s is None:
            reasons.append(
                "The recognition thresholds cannot be computed: a key force (a cortical peak or "
                "the cancellous mean) is missing."
            )
        else:
            if key.f_s < min_threshold_n:
                reasons.append(
                    f"The contact threshold f_th1 = f_s = {_fmt(key.f_s)} N is too close to 0 N "
                    f"(under {min_threshold_n:g} N): sensor noise and spindle vibration would "
                    "trigger it, so the states would be recognised at the wrong depths."
                )
            f_s = max(key.f_s, 1e-12)
            if key.f_peak1 is not None and key.f_peak1 < min_peak_ratio * f_s:
                reasons.append(
                    f"The first cortical peak ({_fmt(key.f_peak1)} N) is less than "
                    f"{min_peak_ratio:g} times the cancellous force ({_fmt(key.f_s)} N): the "
                    "thresholds of eq. 6 do not separate cortex from cancellous bone."
                )
            if stop >= 4 and key.f_peak2 is not None and key.f_peak2 < min_peak_ratio * f_s:
                reasons.append(
                    f"The second cortical peak ({_fmt(key.f_peak2)} N) is less than "
                    f"{min_peak_ratio:g} times the cancellous force ({_fmt(key.f_s)} N): the "
                    "thresholds of eq. 6 do not separate the second cortex."
                )
    return reasons


def _switch_reasons(
    result: SimulationResult, pred: Mapping[str, float | None], stop: int, tol: float
) -> list[str]:
    """Predicted switches up to the stop state: present, in order, inside their layers."""
    b = result.boundaries
    if not stop or b.B1 is None or b.B2 is None or result.thresholds is None:
        return []
    h = result.drill.tip_height_mm
    inf = math.inf
    # layer each switch belongs to: the start of the state it enters and the end of it
    windows = {
        "P_s2": (b.B1, b.B2),
        "P_s3": (b.B2, b.B3 if b.B3 is not None else inf),
        "P_s4": (b.B3, b.B4 if b.B4 is not None else inf),
        "P_s5": (b.B4, (b.B4 + h + 1.0) if b.B4 is not None else inf),
    }
    out: list[str] = []
    last = -inf
    for n in range(2, stop + 1):
        name = f"P_s{n}"
        value = pred.get(name)
        lo, hi = windows[name]
        if lo is None:
            continue  # the layer is missing: said above
        if value is None:
            out.append(
                f"The recognizer does not reach state {n} on the simulated curve ({name} is not "
                "predicted), so it would not reach the stop either."
            )
            break
        if value < last:
            out.append(
                f"The predicted switch {name} = {_fmt(value)} mm comes before the previous one."
            )
        if not (lo - tol <= value <= hi):
            out.append(
                f"The predicted switch {name} = {_fmt(value)} mm lies outside its layer "
                f"({_fmt(lo)}-{_fmt(hi) if math.isfinite(hi) else 'end'} mm): the thresholds "
                "would recognise the state in the wrong layer."
            )
        last = value
    return out


def _coarse_reasons(result: SimulationResult, stop: int) -> list[str]:
    """Cortices the stop relies on, thinner than two voxels along the path."""
    extent = result.voxel_extent_mm
    if not stop or extent is None:
        return []
    cortices = [ly for ly in result.layers if ly.kind == "cortical"]
    needed = cortices[:1] if stop == 3 else cortices[:2]
    return [
        f"The scan is too coarse for this cortex: {_fmt(ly.thickness_mm)} mm thick at "
        f"{_fmt(ly.start_mm)} mm, under two voxels along the path ({_fmt(extent)} mm each)."
        for ly in needed
        if ly.thickness_mm < 2 * extent
    ]
