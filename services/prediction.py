"""Predicted switch positions and the accuracy report (spec sections 6 and 8).

The prediction runs the recognizer of :mod:`services.recognizer` over the noise-free model
curve, sampled as a live run would be (:func:`services.recognizer.tip_schedule`). It is
written here in array form, with results identical to feeding a :class:`Recognizer` sample
by sample (``tests/services/test_prediction.py`` checks it on random curves and settings):

- the tare is the prefix of samples :func:`services.recognizer.in_tare` selects, its bias
  the exact integer sum of the quantized thrusts (:func:`services.recognizer.quantize_thrust`);
- the moving average is a difference of an integer cumulative sum, the window's first sample
  found with ``searchsorted`` on the very expression the recognizer evaluates (and clipped
  to the recognizer's slot count), so the filtered thrust is the same float;
- each transition is a mask (``f >= f_th1``; ``f < f_th2`` after the first ``f >= f_th2``;
  ``f >= f_th3`` after the first ``f < f_th3``; ``f < f_th4``), the debounce the first run of
  the mask that lasts ``debounce_s``.

The samples are processed in chunks of ``_CHUNK`` (plus the filter's look-back), so memory
is bounded whatever the path length and feed; the cost is linear in the number of samples
the live run would have, with numpy's constant instead of the interpreter's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from services.errors import InvalidParameters
from services.force import KeyParameters, SimulationResult, Thresholds
from services.recognizer import (
    _TIME_EPS_S,
    SWITCH_NAMES,
    THRUST_LIMIT_N,
    THRUST_QUANTUM_N,
    RecognizerSettings,
    in_tare,
    tip_schedule,
)

__all__ = [
    "accuracy_report",
    "predict_switch_positions",
    "switch_positions_of_curve",
    "with_predictions",
]

_CHUNK = 1 << 16
_INT64_SAFE = 2**62


def predict_switch_positions(
    result: SimulationResult,
    *,
    settings: RecognizerSettings | None = None,
    rate_hz: float = 1000.0,
) -> dict[str, float | None]:
    """Run the recognizer over the noise-free simulated curve (spec section 6).

    The tip advances at ``result.drill.feed_mm_s`` from ``result.depth_mm[0]`` to
    ``result.depth_mm[-1]``, sampled at ``rate_hz`` (see :func:`tip_schedule`); the force is
    ``result.force_n`` interpolated linearly at each depth, applied along the sensor axis, and
    the depth is given in every sample. Stops do not change the recognition, so ``stop_at``
    and the depth and ceiling stops are ignored; the other settings (debounce, filter, tare)
    are those of the live run.

    Returns
    -------
    dict
        ``P_s2..P_s5`` in mm, None for a state the curve never reaches; all None when
        ``result.thresholds`` is None or ``result.key.f_peak2`` is not positive.
    """
    f_peak2 = result.key.f_peak2
    if result.thresholds is None or f_peak2 is None or not f_peak2 > 0:
        return dict.fromkeys(SWITCH_NAMES)
    return switch_positions_of_curve(
        result.depth_mm,
        result.force_n,
        thresholds=result.thresholds,
        feed_mm_s=result.drill.feed_mm_s,
        settings=settings,
        rate_hz=rate_hz,
    )


def with_predictions(
    result: SimulationResult,
    *,
    settings: RecognizerSettings | None = None,
    rate_hz: float = 1000.0,
) -> SimulationResult:
    """``result`` with ``predicted_switch_mm`` filled by :func:`predict_switch_positions`."""
    predicted = predict_switch_positions(result, settings=settings, rate_hz=rate_hz)
    return dataclasses.replace(result, predicted_switch_mm=predicted)


def switch_positions_of_curve(
    depth_mm: np.ndarray,
    force_n: np.ndarray,
    *,
    thresholds: Thresholds,
    feed_mm_s: float,
    settings: RecognizerSettings | None = None,
    rate_hz: float = 1000.0,
) -> dict[str, float | None]:
    """Switch positions the recognizer finds on a noise-free thrust curve.

    Parameters
    ----------
    depth_mm : ndarray, shape (M,)
        Increasing depths of the curve (mm); the tip goes from the first to the last.
    force_n : ndarray, shape (M,)
        Thrust at those depths (N), interpolated linearly in between.
    thresholds : Thresholds
        ``f_th1..f_th4`` (N).
    feed_mm_s : float
        Feed speed (mm/s).
    settings : RecognizerSettings, optional
        Debounce, tare, filter and sensor axis of the live run.
    rate_hz : float
        Sample rate (Hz).

    Returns
    -------
    dict
        ``P_s2..P_s5`` in mm (the depth of the first sample of the streak that made the
        transition), None for a state never reached.
    """
    settings = RecognizerSettings() if settings is None else settings
    depth_grid = np.asarray(depth_mm, dtype=np.float64)
    force_grid = np.asarray(force_n, dtype=np.float64)
    if depth_grid.ndim != 1 or depth_grid.shape != force_grid.shape or depth_grid.size == 0:
        raise InvalidParameters("depth_mm and force_n must be two non-empty arrays of one shape")
    if not (np.all(np.isfinite(depth_grid)) and np.all(np.isfinite(force_grid))):
        raise InvalidParameters("depth_mm and force_n must be finite")
    th = tuple(float(getattr(thresholds, n)) for n in ("f_th1", "f_th2", "f_th3", "f_th4"))
    if not all(math.isfinite(v) for v in th):
        raise InvalidParameters(f"thresholds must be finite, got {thresholds!r}")
    d0 = float(depth_grid[0])
    n = tip_schedule(d0, float(depth_grid[-1]), feed_mm_s=feed_mm_s, rate_hz=rate_hz)
    return _Machine(depth_grid, force_grid, th, feed_mm_s, settings, rate_hz, n).run()


class _Machine:
    """The recognizer's transitions over chunks of the sample schedule."""

    def __init__(
        self,
        depth_grid: np.ndarray,
        force_grid: np.ndarray,
        th: tuple[float, ...],
        feed_mm_s: float,
        settings: RecognizerSettings,
        rate_hz: float,
        n: int,
    ) -> None:
        self.depth_grid = depth_grid
        self.force_grid = force_grid
        self.th = th
        self.feed = float(feed_mm_s)
        self.rate = float(rate_hz)
        self.n = n
        self.window_s = settings.filter_window_s
        self.debounce_s = settings.debounce_s
        self.tare_s = settings.tare_s
        self.cap = settings.ring_slots
        self.axis = settings.axis_unit
        # Samples the window can reach back: t_i - t_j < window within a few roundings.
        self.lookback = min(self.cap - 1, int(math.ceil(self.window_s * self.rate)) + 2)
        peak = float(np.max(np.abs(force_grid))) if force_grid.size else 0.0
        if min(peak, THRUST_LIMIT_N) / THRUST_QUANTUM_N * self.cap >= _INT64_SAFE:
            raise InvalidParameters(
                f"the model thrust {peak:.3g} N is too large for the prediction's exact sums"
            )
        # the state machine
        self.state = 1
        self.armed = False
        self.cand: tuple[float, float] | None = None  # (t, depth) of the streak's first sample
        self.switch: dict[str, float | None] = dict.fromkeys(SWITCH_NAMES)

    # -- the sample schedule, as the recognizer receives it ----------------------------------

    def _samples(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.arange(a, b) / self.rate
        depth = self.depth_grid[0] + self.feed * t
        f = np.interp(depth, self.depth_grid, self.force_grid)
        # The recognizer's F . n, ((f ux) ux + (f uy) uy) + (f uz) uz; a zero component adds
        # an exact zero, so it is skipped (the usual axis (0, 0, 1) costs one term).
        raw: np.ndarray | None = None
        for c in self.axis:
            if c != 0.0:
                term = f * c
                term *= c
                raw = term if raw is None else raw + term
        if raw is None:
            raw = np.zeros_like(f)
        return t, depth, raw

    def _quantized(self, raw: np.ndarray) -> np.ndarray:
        clipped = np.clip(raw, -THRUST_LIMIT_N, THRUST_LIMIT_N)
        return np.rint(clipped * 1073741824.0).astype(np.int64)

    def _tare_end(self) -> int:
        """Index of the first sample outside the tare (where the recognizer completes it)."""
        k = max(0, int((self.tare_s - _TIME_EPS_S) * self.rate) - 2)
        while k < self.n and in_tare(k / self.rate, 0.0, self.tare_s):
            k += 1
        return k

    def _bias(self, k: int) -> float:
        if k == 0:
            return 0.0
        total = 0
        for a in range(0, k, _CHUNK):
            _, _, raw = self._samples(a, min(k, a + _CHUNK))
            q = self._quantized(raw)
            hi = q >> 32  # two int64 sums that cannot overflow, added as Python ints
            total += (int(hi.sum()) << 32) + int((q - (hi << 32)).sum())
        return total * THRUST_QUANTUM_N / k

    def _filtered(self, a: int, b: int, bias: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Time, depth and filtered tared thrust of samples ``a..b-1``."""
        e = max(0, a - self.lookback)
        t_ext, depth_ext, raw_ext = self._samples(e, b)
        csum = np.concatenate(([0], np.cumsum(self._quantized(raw_ext))))
        t = t_ext[a - e :]
        cut = t - self.window_s + _TIME_EPS_S
        idx = np.arange(a - e, b - e)
        # The window's first sample: the first j with t_j > cut (what the recognizer pops),
        # but no more than cap samples. Start a few samples early and step forward on that
        # very comparison (the samples are evenly spaced, so a few steps suffice).
        floor_lo = np.maximum(idx - self.lookback, 0)  # lookback <= cap - 1: within the slots
        # Evenly spaced samples: the window holds about round(window * rate) of them; start
        # there and step back, then forward, on the recognizer's comparison t_j <= cut.
        lo = np.clip(idx - (round(self.window_s * self.rate) - 1), floor_lo, idx)
        while True:
            back = lo > floor_lo
            back &= t_ext[np.maximum(lo - 1, 0)] > cut
            if not back.any():
                break
            lo -= back
        while True:
            step = (t_ext[lo] <= cut) & (lo < idx)
            if not step.any():
                break
            lo += step
        total = csum[idx + 1] - csum[lo]
        count = (idx - lo + 1).astype(np.float64)
        f = total.astype(np.float64) * THRUST_QUANTUM_N / count
        f -= bias
        return t, depth_ext[a - e :], f

    def run(self) -> dict[str, float | None]:
        k = self._tare_end()
        if k >= self.n:
            return self.switch
        bias = self._bias(k)
        for a in range(k, self.n, _CHUNK):
            t, depth, f = self._filtered(a, min(self.n, a + _CHUNK), bias)
            self._advance(t, depth, f)
            if self.state == 5:
                break
        return self.switch

    # -- transitions -------------------------------------------------------------------------

    def _advance(self, t: np.ndarray, depth: np.ndarray, f: np.ndarray) -> None:
        """Feed one chunk to the state machine, carrying the streak and arming across chunks."""
        pos = 0
        m = f.size
        f_th1, f_th2, f_th3, f_th4 = self.th
        while pos < m and self.state < 5:
            fs = f[pos:]
            if self.state == 1:
                cond = fs >= f_th1
            elif self.state == 4:
                cond = fs < f_th4
            else:
                if self.state == 2:
                    arm, fire = fs >= f_th2, fs < f_th2
                else:
                    arm, fire = fs < f_th3, fs >= f_th3
                cond = fire
                if not self.armed:
                    hits = np.flatnonzero(arm)
                    if hits.size == 0:
                        self.cand = None
                        return
                    self.armed = True
                    cond = fire.copy()
                    cond[: hits[0] + 1] = False  # the arming sample itself cannot fire
            hit = self._first_fire(t[pos:], depth[pos:], cond)
            if hit is None:
                return
            i, cand_depth = hit
            self.state += 1
            self.switch[SWITCH_NAMES[self.state - 2]] = cand_depth
            self.cand = None
            self.armed = self.state == 4
            pos += i + 1

    def _first_fire(
        self, t: np.ndarray, depth: np.ndarray, cond: np.ndarray
    ) -> tuple[int, float] | None:
        """First sample where ``cond`` has held for ``debounce_s``; carries an open streak."""
        m = cond.size
        edges = np.flatnonzero(np.diff(cond.astype(np.int8)))
        starts = edges[cond[edges + 1]] + 1
        ends = edges[~cond[edges + 1]] + 1
        if cond[0]:
            starts = np.r_[0, starts]
        else:
            self.cand = None
        if cond[-1]:
            ends = np.r_[ends, m]
        if starts.size == 0:
            return None
        t_start = t[starts]
        d_start = depth[starts]
        if self.cand is not None and cond[0]:
            t_start[0], d_start[0] = self.cand  # the streak began in an earlier chunk
        need = self.debounce_s - _TIME_EPS_S
        # The recognizer fires at the first i of a streak with t_i - t_start >= need; that test
        # is monotone in i, and searchsorted on t_start + need lands within a rounding of it.
        guess = np.searchsorted(t, t_start + need, side="left") - 2
        fire = np.full(starts.size, m, dtype=np.int64)
        for off in range(6, -1, -1):
            i = np.clip(guess + off, starts, m - 1)
            ok = (t[i] - t_start >= need) & (i < ends)
            fire = np.where(ok, np.minimum(fire, i), fire)
        fired = np.flatnonzero(fire < ends)
        if fired.size == 0:
            self.cand = (float(t_start[-1]), float(d_start[-1])) if cond[-1] else None
            return None
        j = int(fired[0])
        return int(fire[j]), float(d_start[j])


def _diff(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def accuracy_report(
    switch_positions: Mapping[str, float | None],
    predicted: Mapping[str, float | None] | None,
    key: KeyParameters,
) -> dict[str, Any]:
    """The run's accuracy as the paper reports it (spec section 8), None-safe.

    Parameters
    ----------
    switch_positions : mapping
        Recognized ``P_s2..P_s5`` (mm).
    predicted : mapping or None
        Predicted ``P_s2..P_s5`` (mm) from :func:`predict_switch_positions`.
    key : KeyParameters
        The model's thicknesses ``h_p1, h_s, h_p2`` (mm).

    Returns
    -------
    dict
        ``{"switch": {"P_s2": {"recognized", "predicted", "error_mm"}, ...},
        "thickness": {"h_p1": {"recognized", "predicted", "model", "error_mm",
        "error_vs_predicted_mm"}, ...}, "max_abs_switch_error_mm", "max_abs_thickness_error_mm"}``;
        errors are recognized minus reference (mm), None when a side is missing; a maximum
        is None when no error could be computed.
    """
    pred: Mapping[str, float | None] = predicted or {}
    switch: dict[str, dict[str, float | None]] = {}
    for name in SWITCH_NAMES:
        rec = switch_positions.get(name)
        prd = pred.get(name)
        switch[name] = {"recognized": rec, "predicted": prd, "error_mm": _diff(rec, prd)}
    thickness: dict[str, dict[str, float | None]] = {}
    for h_name, (lo, hi) in zip(
        ("h_p1", "h_s", "h_p2"), (("P_s2", "P_s3"), ("P_s3", "P_s4"), ("P_s4", "P_s5")), strict=True
    ):
        rec = _diff(switch_positions.get(hi), switch_positions.get(lo))
        prd = _diff(pred.get(hi), pred.get(lo))
        model = getattr(key, h_name)
        thickness[h_name] = {
            "recognized": rec,
            "predicted": prd,
            "model": model,
            "error_mm": _diff(rec, model),
            "error_vs_predicted_mm": _diff(rec, prd),
        }

    def _max_abs(values: list[float | None]) -> float | None:
        known = [abs(v) for v in values if v is not None]
        return max(known) if known else None

    return {
        "switch": switch,
        "thickness": thickness,
        "max_abs_switch_error_mm": _max_abs([v["error_mm"] for v in switch.values()]),
        "max_abs_thickness_error_mm": _max_abs([v["error_mm"] for v in thickness.values()]),
    }
