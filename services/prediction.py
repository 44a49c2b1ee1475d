"""Predicted switch positions and the accuracy report (spec sections 6 and 8).

The prediction runs the recognizer of :mod:`services.recognizer` over the noise-free model
curve, sampled as a live run would be (:func:`services.recognizer.tip_schedule`). It is
written here in array form, with results identical to feeding a :class:`Recognizer` sample
by sample (``tests/services/test_prediction.py`` checks it on random curves and settings):

- the tare is the prefix of samples :func:`services.recognizer.in_tare` selects, its bias
  the exact integer sum of the quantized thrusts (:func:`services.recognizer.quantize_thrust`);
- the moving average is a difference of an integer cumulative sum, the window's first sample
  found by stepping on the very expression the recognizer evaluates (and clipped to the
  recognizer's slot count), so the filtered thrust is the same float (compiled:
  ``_filtered_kernel``, with ``numpy.interp``'s own arithmetic);
- each transition is a test on the filtered thrust (``f >= f_th1``; ``f < f_th2`` after the
  first ``f >= f_th2``; ``f >= f_th3`` after the first ``f < f_th3``; ``f < f_th4``), the
  debounce the first run of it that lasts ``debounce_s``, its fire sample found by stepping
  on the recognizer's own time comparison.

Most samples need no filtering at all. The samples are cut into blocks of
``_BLOCK_SAMPLES``; a filtered sample is a mean of quantized thrusts over its window, so it
lies between the extremes of the model curve over the depths the block's windows read (the
curve at both ends and its grid values in between, a sparse-table range query), widened by
the quantum, the rounding of the sums and the tare. A block whose bounds lie wholly on one
side of the current state's threshold is decided whole; only the few blocks a threshold may
cross are filtered sample by sample (the moving average above, in ranges of consecutive
blocks). The state machine then walks runs: a decided block is one element, a filtered block
one element per sample (compiled: ``_walk_kernel``). The cost is about the number of blocks
(samples / 64) plus the samples near the crossings, not the number of samples; the blocks are
examined in a window that doubles until the state ends, and a filtered block is dropped once
the next state starts after it. Only a curve that stays within a rounding of the current
threshold over a long stretch has that whole stretch filtered and kept (8 B per sample of it)
until its state ends.

That is :meth:`_Machine.run_blocks`, the numpy and Python form kept as the tests' oracle;
:meth:`_Machine.run` does the same after the tare in two compiled kernels, the same floats and
decisions: ``_bounds_kernel`` (the blocks' bounds) and ``_state_kernel`` per state (its
elements read one by one over the whole schedule, a block that may cross filtered when
reached, the walk stopping at the first streak that fires; a doubling window only ever cut a
streak a longer look then finished). Phantom plan: 0.52-0.57 ms -> 0.17-0.18 ms a prediction.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numba import njit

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
    "warm_up",
    "with_predictions",
]

_CHUNK = 1 << 16
_INT64_SAFE = 2**62
_BLOCK_SAMPLES = 64
_GAP_BLOCKS = 8
_DEFAULT_SETTINGS = RecognizerSettings()  # frozen: one instance serves every call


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
    settings = _DEFAULT_SETTINGS if settings is None else settings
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
        self.depth_grid = np.ascontiguousarray(depth_grid)  # the kernels' one array type
        self.force_grid = np.ascontiguousarray(force_grid)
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

    def _filtered(self, a: int, b: int, bias: float) -> np.ndarray:
        """Filtered tared thrust of samples ``a..b-1`` (compiled: ``_filtered_kernel``)."""
        ax = self.axis
        return _filtered_kernel(
            a,
            b,
            self.lookback,
            self.rate,
            float(self.depth_grid[0]),
            self.feed,
            self.depth_grid,
            self.force_grid,
            float(ax[0]),
            float(ax[1]),
            float(ax[2]),
            self.window_s,
            round(self.window_s * self.rate),
            float(bias),
        )

    def run(self) -> dict[str, float | None]:
        """The switch positions (compiled after the tare: ``_bounds_kernel``, ``_state_kernel``)."""
        k = self._tare_end()
        if k >= self.n:
            return self.switch
        self.bias = self._bias(k)
        s = sum(c * c for c in self.axis if c != 0.0)  # F . n of a force f along the axis: f s
        peak = float(np.max(np.abs(self.force_grid)))
        margin = THRUST_QUANTUM_N + 1e-12 * (peak * max(s, 1.0) + abs(self.bias) + 1.0)
        lo_b, hi_b = _bounds_kernel(
            self.depth_grid,
            self.force_grid,
            k,
            self.n,
            self.lookback,
            self.rate,
            self.feed,
            float(s),
            float(self.bias),
            margin,
        )
        ax = self.axis
        filt = (
            k,
            self.n,
            self.lookback,
            self.rate,
            float(self.depth_grid[0]),
            self.feed,
            self.depth_grid,
            self.force_grid,
            float(ax[0]),
            float(ax[1]),
            float(ax[2]),
            self.window_s,
            round(self.window_s * self.rate),
            float(self.bias),
        )
        need_s = self.debounce_s - _TIME_EPS_S
        early = math.floor(need_s * self.rate) - 3
        pos = k
        while self.state < 5 and pos < self.n:
            th, at_least = (
                (self.th[0], True),
                (self.th[1], False),
                (self.th[2], True),
                (self.th[3], False),
            )[self.state - 1]
            arming = self.state in (2, 3)
            i_start, i_fire = _state_kernel(
                lo_b, hi_b, pos, th, at_least, arming, need_s, early, *filt
            )
            if i_start < 0:
                break
            self.state += 1
            self.switch[SWITCH_NAMES[self.state - 2]] = float(
                self.depth_grid[0] + self.feed * (i_start / self.rate)
            )
            pos = i_fire + 1
        return self.switch

    def run_blocks(self) -> dict[str, float | None]:
        """:meth:`run` in its numpy and Python form, block bounds and windows doubling
        (the oracle of ``tests/services/test_core_kernels.py``)."""
        k = self._tare_end()
        if k >= self.n:
            return self.switch
        self.bias = self._bias(k)
        self._block_bounds(k)
        pos = k
        while self.state < 5 and pos < self.n:
            pos = self._transition(pos)
        return self.switch

    # -- bounds of the filtered thrust per block of samples ----------------------------------

    def _block_bounds(self, k: int) -> None:
        """``lo <= f <= hi`` for every filtered sample of each block of ``_BLOCK_SAMPLES``.

        A filtered sample is a mean of quantized thrusts over the samples of its window, so
        it lies within the extremes of the interpolated curve over the depths those samples
        cover (the curve's values there and its grid values in between), widened by the
        quantum, the rounding of the sums and the tare. The margin is generous: it only
        makes a few more blocks be computed exactly.
        """
        L = _BLOCK_SAMPLES
        self.block_lo_sample = np.arange(k, self.n, L)
        self.block_hi_sample = np.minimum(self.block_lo_sample + L, self.n)
        first = np.maximum(self.block_lo_sample - self.lookback, 0)
        last = self.block_hi_sample - 1
        d0 = self.depth_grid[0]
        depth_a = d0 + self.feed * (first / self.rate)
        depth_b = d0 + self.feed * (last / self.rate)
        grid, force = self.depth_grid, self.force_grid
        at_a = np.interp(depth_a, grid, force)
        at_b = np.interp(depth_b, grid, force)
        f_min = np.minimum(at_a, at_b)
        f_max = np.maximum(at_a, at_b)
        g0 = np.searchsorted(grid, depth_a, side="right")
        g1 = np.searchsorted(grid, depth_b, side="left")
        inner = np.flatnonzero(g1 > g0)
        if inner.size:
            lo_inner, hi_inner = _range_extremes(force, g0[inner], g1[inner])
            f_min[inner] = np.minimum(f_min[inner], lo_inner)
            f_max[inner] = np.maximum(f_max[inner], hi_inner)
        s = sum(c * c for c in self.axis if c != 0.0)  # F . n of a force f along the axis: f s
        peak = float(np.max(np.abs(force)))
        raw_lo = np.clip(f_min * s, -THRUST_LIMIT_N, THRUST_LIMIT_N)
        raw_hi = np.clip(f_max * s, -THRUST_LIMIT_N, THRUST_LIMIT_N)
        margin = THRUST_QUANTUM_N + 1e-12 * (peak * max(s, 1.0) + abs(self.bias) + 1.0)
        self.block_lo = raw_lo - self.bias - margin
        self.block_hi = raw_hi - self.bias + margin
        self.exact: dict[int, np.ndarray] = {}
        self.labels: dict[tuple[float, bool], np.ndarray] = {}

    def _labels(self, th: float, at_least: bool) -> np.ndarray:
        """Per block: 1 if ``f >= th`` (or ``f < th``) holds on all its samples, 0 if on
        none, 2 if it must be computed sample by sample."""
        known = self.labels.get((th, at_least))
        if known is not None:
            return known
        ge = self.block_lo >= th
        lt = self.block_hi < th
        lab = np.full(ge.shape, 2, dtype=np.int8)
        lab[ge] = 1 if at_least else 0
        lab[lt] = 0 if at_least else 1
        self.labels[(th, at_least)] = lab
        return lab

    def _exact_blocks(self, blocks: np.ndarray) -> None:
        """Compute the filtered thrust of ``blocks`` (sorted). Blocks up to ``_GAP_BLOCKS``
        apart are filtered in one pass with those between (a spiky curve has many short
        crossings: a few more samples cost less than another pass)."""
        todo = [int(b) for b in blocks if int(b) not in self.exact]
        i = 0
        while i < len(todo):
            j = i
            while j + 1 < len(todo) and todo[j + 1] - todo[j] <= _GAP_BLOCKS:
                j += 1
            a, b = int(self.block_lo_sample[todo[i]]), int(self.block_hi_sample[todo[j]])
            f = self._filtered(a, b, self.bias)
            for blk in range(todo[i], todo[j] + 1):
                lo = int(self.block_lo_sample[blk]) - a
                hi = int(self.block_hi_sample[blk]) - a
                self.exact[blk] = f[lo:hi]
            i = j + 1

    def _condition(
        self, th: float, at_least: bool, pos: int, b_end: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What ``_walk_kernel`` reads to test ``f >= th`` (or ``f < th``) from sample ``pos``
        to the end of block ``b_end - 1``: per block from the one holding ``pos``, its label
        (:meth:`_labels`) and first and end samples, and the filtered thrust of the blocks
        labelled 2, concatenated in block order."""
        L = _BLOCK_SAMPLES
        b0 = (pos - int(self.block_lo_sample[0])) // L
        lab = self._labels(th, at_least)[b0:b_end]
        exact = np.flatnonzero(lab == 2) + b0
        self._exact_blocks(exact)
        if exact.size:
            f = np.concatenate([self.exact[int(b)] for b in exact])
        else:
            f = _NO_VALUES
        return lab, f, self.block_lo_sample[b0:b_end], self.block_hi_sample[b0:b_end]

    def _transition(self, pos: int) -> int:
        """Run the current state from sample ``pos``; return where the next state starts
        (``n`` when this one never ends)."""
        n_blocks = self.block_lo_sample.size
        b0 = (pos - int(self.block_lo_sample[0])) // _BLOCK_SAMPLES
        f_th1, f_th2, f_th3, f_th4 = self.th
        width = 1024  # blocks: a 10 mm path at 0.5 mm/s in one look, a longer one doubling
        while True:
            b_end = min(n_blocks, b0 + width)
            horizon = int(self.block_hi_sample[b_end - 1])
            final = b_end == n_blocks
            width *= 2
            if self.state == 1:
                th, at_least = f_th1, True
            elif self.state == 4:
                th, at_least = f_th4, False
            else:
                th, at_least = (f_th2, False) if self.state == 2 else (f_th3, True)
            lab, f, lo_s, hi_s = self._condition(th, at_least, pos, b_end)
            # arming (states 2 and 3) is the opposite test: f >= f_th2 before f < f_th2,
            # f < f_th3 before f >= f_th3; the arming sample itself cannot fire
            i_start, i_fire = _walk_kernel(
                lab,
                f,
                lo_s,
                hi_s,
                pos,
                th,
                at_least,
                self.state in (2, 3) and not self.armed,
                horizon,
                self.debounce_s - _TIME_EPS_S,
                self.rate,
                math.floor((self.debounce_s - _TIME_EPS_S) * self.rate) - 3,
            )
            if i_start < 0:  # no streak fires before the horizon: look further
                if final:
                    return self.n
                continue
            self.state += 1
            self.switch[SWITCH_NAMES[self.state - 2]] = float(
                self.depth_grid[0] + self.feed * (i_start / self.rate)
            )
            self.armed = self.state == 4
            done = (i_fire + 1 - int(self.block_lo_sample[0])) // _BLOCK_SAMPLES
            for blk in [b for b in self.exact if b < done]:
                del self.exact[blk]  # the samples before the next state are not read again
            return i_fire + 1


_NO_VALUES = np.zeros(0, dtype=np.float64)


@njit(cache=True, nogil=True, fastmath=False)
def _elements(
    lab: np.ndarray,
    exact_f: np.ndarray,
    lo_s: np.ndarray,
    hi_s: np.ndarray,
    pos: int,
    th: float,
    at_least: bool,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled (numba)
    """``_walk_kernel``'s elements: the sample where each starts and the condition on it."""
    total = 0
    for b in range(lab.size):
        total += (hi_s[b] - lo_s[b]) if lab[b] == 2 else 1
    start = np.empty(total, dtype=np.int64)
    value = np.empty(total, dtype=np.bool_)
    ne = 0
    fi = 0
    for b in range(lab.size):
        if lab[b] == 2:
            for smp in range(lo_s[b], hi_s[b]):
                f = exact_f[fi]
                fi += 1
                if smp >= pos:
                    start[ne] = smp
                    value[ne] = f >= th if at_least else f < th
                    ne += 1
        elif b == 0 or lo_s[b] >= pos:
            start[ne] = lo_s[b]
            value[ne] = lab[b] == 1
            ne += 1
    start[0] = pos
    return start[:ne], value[:ne]


@njit(cache=True, nogil=True, fastmath=False)
def _walk_kernel(
    lab: np.ndarray,
    exact_f: np.ndarray,
    lo_s: np.ndarray,
    hi_s: np.ndarray,
    pos: int,
    th: float,
    at_least: bool,
    arming: bool,
    horizon: int,
    need_s: float,
    rate: float,
    early: int,
) -> tuple[int, int]:  # pragma: no cover - compiled (numba)
    """The first streak of the condition that lasts ``need_s``: (its first sample, the
    sample where the recognizer fires), ``(-1, -1)`` when none fires before ``horizon``.

    The condition is read as elements from sample ``pos``: a block known whole (label 0 or
    1) is one element starting at its first sample (the block holding ``pos`` at ``pos``), a
    block labelled 2 one element per sample (``exact_f >= th``, or ``< th``). With
    ``arming``, the streaks count only after the first element where the condition does not
    hold, and not from that element. A streak starting at ``rs`` fires at the first sample
    ``i >= rs`` with ``i / rate - rs / rate >= need_s`` (from ``rs + early`` on, stepping on
    that very test), if that comes before the streak's end (the next element where the
    condition fails, or ``horizon``)."""
    start, value = _elements(lab, exact_f, lo_s, hi_s, pos, th, at_least)
    ne = start.size
    e = 0
    if arming:
        a = -1
        for k in range(ne):
            if not value[k]:
                a = k
                break
        if a < 0 or a + 1 == ne:
            return -1, -1
        e = a + 1
    while e < ne:
        if not value[e]:
            e += 1
            continue
        rs = start[e]
        j = e + 1
        while j < ne and value[j]:
            j += 1
        end = start[j] if j < ne else horizon
        t_rs = rs / rate
        i = max(rs, rs + early)
        while i / rate - t_rs < need_s:
            i += 1
        if i < end:
            return rs, i
        e = j
    return -1, -1


@njit(cache=True, nogil=True, fastmath=False)
def _interp(x: float, xp: np.ndarray, fp: np.ndarray) -> float:  # pragma: no cover - compiled
    """``numpy.interp(x, xp, fp)`` for a finite ``x`` and increasing ``xp``: numpy's own
    arithmetic (``slope * (x - xp[j]) + fp[j]``, no fused multiply-add), the same bits."""
    n = xp.size
    if x < xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    j = np.searchsorted(xp, x, side="right") - 1  # xp[j] <= x < xp[j + 1]
    if xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


@njit(cache=True, nogil=True, fastmath=False)
def _filtered_kernel(
    a: int,
    b: int,
    lookback: int,
    rate: float,
    d0: float,
    feed: float,
    depth_grid: np.ndarray,
    force_grid: np.ndarray,
    ax: float,
    ay: float,
    az: float,
    window_s: float,
    n_window: int,
    bias: float,
) -> np.ndarray:  # pragma: no cover - compiled (numba)
    """The recognizer's filtered tared thrust of samples ``a..b-1``, the very floats it
    computes: sample i at ``t = i / rate``, depth ``d0 + feed t``, the curve interpolated
    there, ``F . n`` as ``((f ax) ax + (f ay) ay) + (f az) az`` (a zero component skipped),
    quantized (:func:`services.recognizer.quantize_thrust`), the window's integer sum over
    the samples ``j`` with ``t_j > t_i - window + 1 ns`` (at most ``lookback + 1`` of them)
    over their count, less ``bias``."""
    e = max(0, a - lookback)
    n_ext = b - e
    t_ext = np.empty(n_ext)
    csum = np.zeros(n_ext + 1, dtype=np.int64)
    limit = _LIMIT_N
    for i in range(n_ext):
        t = (e + i) / rate
        t_ext[i] = t
        f = _interp(d0 + feed * t, depth_grid, force_grid)
        raw = 0.0
        first = True
        for c in (ax, ay, az):
            if c != 0.0:
                term = f * c
                term *= c
                raw = term if first else raw + term
                first = False
        raw = min(max(raw, -limit), limit)
        csum[i + 1] = csum[i] + np.int64(np.rint(raw * 1073741824.0))
    out = np.empty(b - a)
    for i in range(a - e, n_ext):
        cut = t_ext[i] - window_s + _EPS_S
        floor_lo = max(i - lookback, 0)
        lo = min(max(i - (n_window - 1), floor_lo), i)
        while lo > floor_lo and t_ext[lo - 1] > cut:
            lo -= 1
        while t_ext[lo] <= cut and lo < i:
            lo += 1
        total = csum[i + 1] - csum[lo]
        f = np.float64(total) * _QUANTUM_N / np.float64(i - lo + 1)
        out[i - (a - e)] = f - bias
    return out


@njit(cache=True, nogil=True, fastmath=False)
def _bounds_kernel(
    depth_grid: np.ndarray,
    force_grid: np.ndarray,
    k: int,
    n: int,
    lookback: int,
    rate: float,
    feed: float,
    s: float,
    bias: float,
    margin: float,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled (numba)
    """``_Machine._block_bounds``'s ``block_lo`` and ``block_hi``, the same floats: per block
    of ``_BLOCK_SAMPLES`` from sample ``k``, the extremes of the curve at the depths its
    windows start and end and of its grid values between, times ``s``, clipped, less the
    bias, widened by ``margin``."""
    d0 = depth_grid[0]
    n_blocks = (n - k + _BLOCK_SAMPLES - 1) // _BLOCK_SAMPLES
    lo_b = np.empty(n_blocks)
    hi_b = np.empty(n_blocks)
    for blk in range(n_blocks):
        a_s = k + blk * _BLOCK_SAMPLES
        b_s = min(a_s + _BLOCK_SAMPLES, n)
        depth_a = d0 + feed * (max(a_s - lookback, 0) / rate)
        depth_b = d0 + feed * ((b_s - 1) / rate)
        at_a = _interp(depth_a, depth_grid, force_grid)
        at_b = _interp(depth_b, depth_grid, force_grid)
        f_min = min(at_a, at_b)
        f_max = max(at_a, at_b)
        g0 = np.searchsorted(depth_grid, depth_a, side="right")
        g1 = np.searchsorted(depth_grid, depth_b, side="left")
        for g in range(g0, g1):
            f_min = min(f_min, force_grid[g])
            f_max = max(f_max, force_grid[g])
        lo_b[blk] = min(max(f_min * s, -_LIMIT_N), _LIMIT_N) - bias - margin
        hi_b[blk] = min(max(f_max * s, -_LIMIT_N), _LIMIT_N) - bias + margin
    return lo_b, hi_b


@njit(cache=True, nogil=True, fastmath=False)
def _state_kernel(
    lo_b: np.ndarray,
    hi_b: np.ndarray,
    pos: int,
    t: float,
    at_least: bool,
    arming: bool,
    need_s: float,
    early: int,
    k: int,
    n: int,
    lookback: int,
    rate: float,
    d0: float,
    feed: float,
    depth_grid: np.ndarray,
    force_grid: np.ndarray,
    ax: float,
    ay: float,
    az: float,
    window_s: float,
    n_window: int,
    bias: float,
) -> tuple[int, int]:  # pragma: no cover - compiled (numba)
    """One state of :meth:`_Machine.run_blocks` from sample ``pos`` over the whole schedule:
    ``_walk_kernel``'s first streak of ``f >= t`` (or ``f < t``) lasting ``need_s``, its
    elements read one by one (a block wholly on one side of ``t``, by ``lo_b`` / ``hi_b``, one
    element; another one element per filtered sample, ``_filtered_kernel``'s floats, with
    the arguments after ``k``). A horizon there only ever cut a streak that a longer look
    then finished, so the whole schedule gives the same streak. ``(-1, -1)`` when none."""
    armed = not arming
    in_streak = False
    rs = 0
    i_fire = 0
    blk = (pos - k) // _BLOCK_SAMPLES
    f_blk = _NO_VALUES
    while blk < lo_b.size:
        a_s = k + blk * _BLOCK_SAMPLES
        b_s = min(a_s + _BLOCK_SAMPLES, n)
        lab = 2
        if lo_b[blk] >= t:
            lab = 1 if at_least else 0
        if hi_b[blk] < t:
            lab = 0 if at_least else 1
        first_smp = max(a_s, pos)
        n_el = 1
        if lab == 2:
            f_blk = _filtered_kernel(
                a_s,
                b_s,
                lookback,
                rate,
                d0,
                feed,
                depth_grid,
                force_grid,
                ax,
                ay,
                az,
                window_s,
                n_window,
                bias,
            )
            n_el = b_s - first_smp
        for e in range(n_el):
            smp = first_smp + e
            if lab == 2:
                f = f_blk[smp - a_s]
                value = f >= t if at_least else f < t
            else:
                value = lab == 1
            if not armed:
                armed = not value  # streaks count from the element after the first false one
            elif in_streak:
                if smp > i_fire:
                    return rs, i_fire
                in_streak = value
            elif value:
                in_streak = True
                rs = smp
                t_rs = rs / rate
                i = max(rs, rs + early)
                while i / rate - t_rs < need_s:
                    i += 1
                i_fire = i
        blk += 1
    if in_streak and i_fire < n:
        return rs, i_fire
    return -1, -1


_LIMIT_N = THRUST_LIMIT_N
_QUANTUM_N = THRUST_QUANTUM_N
_EPS_S = _TIME_EPS_S


def _range_extremes(
    values: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and maximum of ``values[lo:hi]`` for each pair (``hi > lo``), a sparse table."""
    span = int((hi - lo).max())
    levels_min, levels_max = [values], [values]
    width = 1
    while 2 * width <= span:
        a, b = levels_min[-1], levels_max[-1]
        levels_min.append(np.minimum(a[:-width], a[width:]))
        levels_max.append(np.maximum(b[:-width], b[width:]))
        width *= 2
    level = np.floor(np.log2(hi - lo)).astype(np.int64)
    out_min = np.empty(lo.size)
    out_max = np.empty(lo.size)
    for j in np.unique(level):
        sel = level == j
        w = 1 << int(j)
        a, b = lo[sel], hi[sel] - w
        out_min[sel] = np.minimum(levels_min[j][a], levels_min[j][b])
        out_max[sel] = np.maximum(levels_max[j][a], levels_max[j][b])
    return out_min, out_max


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


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) the prediction's kernels; called by
    :func:`services.force.warm_up`."""
    depth = np.linspace(-1.0, 4.0, 101)
    force = np.where((depth > 0.5) & (depth < 1.5), 8.0, 2.0) * (depth > 0)
    force = np.where(depth > 2.5, 9.0, force) * (depth < 3.5)
    switch_positions_of_curve(
        depth, force, thresholds=Thresholds(1.0, 5.0, 4.0, 1.0), feed_mm_s=2.0
    )
