"""Real-time drilling state recognition (paper III.B, Fig. 6): the five-state machine.

Spec sections 6 (predicted switch positions), 8 (state recognition) and 10 (message fields) of
``drilling-model.md``. The recognizer is a pure object: it reads no clock and does no I/O; time
arrives in the samples (and, for the stall watchdog, in :meth:`Recognizer.check_stall`). Its
whole state is plain JSON (:meth:`Recognizer.to_state`), so a dropped connection resumes the
run exactly where it stopped.

Choices the spec leaves open, fixed here:

- **Tare.** ``bias`` is the mean raw thrust of the samples with ``t - t_first < tare_s``. No
  transition is evaluated before the tare is complete (the first sample at or after
  ``t_first + tare_s``); meanwhile the reported thrust is tared with the partial mean. A run that
  starts in contact with the bone would tare the contact force away: start in air.
- **Time comparisons** (filter window, debounce, stall timeout) allow 1 ns for the rounding of
  sample times, so 100 samples at 1 kHz hold a condition for 0.1 s.
- **Filter.** A causal moving average over the time window ``(t - filter_window_s, t]`` of the
  *raw* thrust, minus the bias (the same as averaging the tared thrust, the bias being constant
  once the tare is done). The window lives in a fixed ring buffer of
  ``ceil(max_rate_hz * filter_window_s) + 1`` slots; at a higher sample rate the oldest sample
  is dropped and the window is shorter than ``filter_window_s``. The running sum is recomputed
  exactly (``math.fsum``) every ``_RESUM_EVERY`` samples so it never drifts.
- **Transitions.** Each condition must hold on every sample for ``debounce_s`` (measured in
  sample time); the switch position recorded is the depth of the first sample of that streak.
  ``2 -> 3`` is armed once ``f >= f_th2`` in state 2 and fires on ``f < f_th2``; ``3 -> 4`` is
  armed once ``f < f_th3`` in state 3 and fires on ``f >= f_th3`` (a rising edge); state 4 is
  armed at entry (its entry proved ``f >= f_th3``) and ``4 -> 5`` fires on ``f < f_th4``.
  State 5 is final.
- **Stops.** ``stop_at`` (3, 4, 5 or None), depth past ``plan_end_mm + depth_margin_mm``,
  filtered thrust above ``ceiling_factor * f_peak2`` (a one-sample spike is averaged over the
  filter window first), a stalled stream. The first reason is kept; STOP is never cleared and
  recognition goes on after it (the switch positions are still recorded).
- **Stall.** Only states 2..4 count as drilling: in state 1 the tip is in air (the stream may
  start or pause before contact without harm) and in state 5 the bone has been passed.
- **Samples.** A sample with a non-finite value, a wrench that is not six numbers, or a time not
  strictly after the previous sample's (duplicates included) raises :class:`InvalidSample` and
  leaves the recognizer unchanged. A sample without depth gets the previous depth plus
  ``feed_mm_s`` times the elapsed time (``start_depth_mm`` for the very first sample).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType
from typing import Any

import numpy as np

from services.errors import InvalidParameters, InvalidSample
from services.force import KeyParameters, SimulationResult, Thresholds

__all__ = [
    "SWITCH_NAMES",
    "DrillState",
    "Recognizer",
    "RecognizerEvent",
    "RecognizerSettings",
    "Sample",
    "accuracy_report",
    "predict_switch_positions",
    "tip_schedule",
    "with_predictions",
]

SWITCH_NAMES: tuple[str, str, str, str] = ("P_s2", "P_s3", "P_s4", "P_s5")
"""Keys of the switch positions: ``P_sN`` is the depth (mm) where state N was entered."""

_STATE_VERSION = 1
_RESUM_EVERY = 4096
_MAX_RING_SLOTS = 1_000_000
_TIME_EPS_S = 1e-9  # absorbs the rounding of sample times (0.3 - 0.2 < 0.1 in floating point)


class DrillState(IntEnum):
    """The five drilling states of paper Fig. 6."""

    NON_CONTACT = 1
    CORTICAL_1 = 2
    CANCELLOUS = 3
    CORTICAL_2 = 4
    PENETRATED = 5

    @property
    def label(self) -> str:
        """Human name used as ``state_name`` in the live messages."""
        return _LABELS[self.value]


_LABELS = {1: "non-contact", 2: "cortical 1", 3: "cancellous", 4: "cortical 2", 5: "penetrated"}
_STATES: tuple[DrillState, ...] = (DrillState.NON_CONTACT, *DrillState)  # index by int value


def _check_finite(
    name: str, value: object, *, low: float | None = None, strict: bool = False
) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidParameters(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InvalidParameters(f"{name} must be finite, got {value!r}")
    if low is not None and (v <= low if strict else v < low):
        raise InvalidParameters(f"{name} must be {'>' if strict else '>='} {low}, got {value!r}")
    return v


@dataclass(frozen=True)
class RecognizerSettings:
    """Options of the recognizer (spec section 8 defaults).

    Attributes
    ----------
    debounce_s : float
        Time a transition condition must hold continuously (s), ``t_d``.
    tare_s : float
        Length of the tare at the start of the run (s); 0 disables the tare (bias 0).
    filter_window_s : float
        Moving-average window (s); 0 disables the filter.
    axis_sensor : tuple of 3 floats
        Drill axis in the sensor frame, any non-zero length (normalised internally, see
        :attr:`axis_unit`); the thrust is ``F . n_axis``.
    stop_at : {3, 4, 5} or None
        State whose entry emits STOP; None drills to the planned end.
    depth_margin_mm : float
        Safety stop when the depth exceeds ``plan_end_mm + depth_margin_mm``.
    ceiling_factor : float
        Safety stop when the filtered thrust exceeds ``ceiling_factor * f_peak2``.
    stall_timeout_s : float
        Safety stop when no sample arrived for this long while drilling (states 2..4).
    feed_mm_s : float
        Feed speed used to integrate the depth of samples that carry none (mm/s).
    start_depth_mm : float
        Depth assumed at the first sample when it carries none (mm).
    max_rate_hz : float
        Highest expected sample rate; sizes the filter's ring buffer.
    """

    debounce_s: float = 0.1
    tare_s: float = 0.2
    filter_window_s: float = 0.02
    axis_sensor: tuple[float, float, float] = (0.0, 0.0, 1.0)
    stop_at: int | None = 4
    depth_margin_mm: float = 0.5
    ceiling_factor: float = 3.0
    stall_timeout_s: float = 0.1
    feed_mm_s: float = 0.5
    start_depth_mm: float = -1.0
    max_rate_hz: float = 20000.0

    def __post_init__(self) -> None:
        for name in ("debounce_s", "tare_s", "filter_window_s", "depth_margin_mm"):
            object.__setattr__(self, name, _check_finite(name, getattr(self, name), low=0.0))
        for name in ("ceiling_factor", "stall_timeout_s", "feed_mm_s", "max_rate_hz"):
            value = _check_finite(name, getattr(self, name), low=0.0, strict=True)
            object.__setattr__(self, name, value)
        object.__setattr__(
            self, "start_depth_mm", _check_finite("start_depth_mm", self.start_depth_mm)
        )
        axis = self.axis_sensor
        if not isinstance(axis, Sequence) or len(axis) != 3:
            raise InvalidParameters(f"axis_sensor must be three numbers (x, y, z), got {axis!r}")
        axis_t = tuple(_check_finite(f"axis_sensor[{i}]", v) for i, v in enumerate(axis))
        if math.sqrt(sum(v * v for v in axis_t)) < 1e-9:
            raise InvalidParameters("axis_sensor must not be the zero vector")
        object.__setattr__(self, "axis_sensor", axis_t)
        if self.stop_at is not None and (
            isinstance(self.stop_at, bool) or self.stop_at not in (3, 4, 5)
        ):
            raise InvalidParameters(f"stop_at must be 3, 4, 5 or None, got {self.stop_at!r}")
        if self.stop_at is not None:
            object.__setattr__(self, "stop_at", int(self.stop_at))
        if self.ring_slots > _MAX_RING_SLOTS:
            raise InvalidParameters(
                f"max_rate_hz * filter_window_s needs {self.ring_slots} filter slots "
                f"(more than {_MAX_RING_SLOTS}): lower max_rate_hz or filter_window_s"
            )

    @property
    def axis_unit(self) -> tuple[float, float, float]:
        """``axis_sensor`` normalised to length 1."""
        x, y, z = self.axis_sensor
        n = math.sqrt(x * x + y * y + z * z)
        return (x / n, y / n, z / n)

    @property
    def ring_slots(self) -> int:
        """Size of the moving average's ring buffer."""
        return int(math.ceil(self.max_rate_hz * self.filter_window_s)) + 1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["axis_sensor"] = list(self.axis_sensor)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RecognizerSettings:
        kwargs = dict(d)
        if "axis_sensor" in kwargs and isinstance(kwargs["axis_sensor"], list):
            kwargs["axis_sensor"] = tuple(kwargs["axis_sensor"])
        try:
            return cls(**kwargs)
        except TypeError as exc:
            raise InvalidParameters(f"recognizer settings: {exc}") from None


@dataclass(frozen=True, slots=True)
class Sample:
    """One sample of the live stream (spec section 10).

    Attributes
    ----------
    t_s : float
        Sample time (s), strictly increasing within a run.
    depth_mm : float or None
        Tip depth along the path (mm) from the robot; None to integrate the feed speed.
    wrench : tuple of 6 floats
        ``(fx, fy, fz, tx, ty, tz)`` in the sensor frame (N, N m).

    The recognizer validates samples when it receives them (:meth:`Recognizer.update`).
    """

    t_s: float
    depth_mm: float | None
    wrench: tuple[float, float, float, float, float, float]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Sample:
        """Build from a message ``{"t": ..., "depth_mm": ... (optional), "wrench": [6 numbers]}``.

        Raises
        ------
        InvalidSample
            A field is missing or not numeric, or the wrench is not six numbers.
        """
        if type(d) is dict:
            fast = _fast_sample(d)
            if fast is not None:
                return fast
        if not isinstance(d, Mapping):
            raise InvalidSample(f"a sample must be an object with t and wrench, got {d!r}")
        for key in ("t", "wrench"):
            if key not in d:
                raise InvalidSample(f"sample is missing the field {key!r}")
        t = _sample_number("t", d["t"])
        depth = d.get("depth_mm")
        depth_mm = None if depth is None else _sample_number("depth_mm", depth)
        w = d["wrench"]
        if not isinstance(w, Sequence) or isinstance(w, str) or len(w) != 6:
            raise InvalidSample(f"wrench must be six numbers [fx, fy, fz, tx, ty, tz], got {w!r}")
        wrench = tuple(_sample_number(f"wrench[{i}]", v) for i, v in enumerate(w))
        return cls(t, depth_mm, wrench)  # type: ignore[arg-type]


def _fast_sample(d: dict[str, Any]) -> Sample | None:
    """The common message (floats only, finite): built without per-field checks; else None."""
    t = d.get("t")
    depth = d.get("depth_mm")
    w = d.get("wrench")
    if not (type(t) is float and (depth is None or type(depth) is float) and type(w) is list):
        return None
    if len(w) != 6:
        return None
    fx, fy, fz, tx, ty, tz = w
    if not (
        type(fx) is float
        and type(fy) is float
        and type(fz) is float
        and type(tx) is float
        and type(ty) is float
        and type(tz) is float
    ):
        return None
    probe = t * 0.0 + fx * 0.0 + fy * 0.0 + fz * 0.0 + tx * 0.0 + ty * 0.0 + tz * 0.0
    if depth is not None:
        probe += depth * 0.0
    if not probe == 0.0:
        return None  # the slow path names the non-finite field
    return Sample(t, depth, (fx, fy, fz, tx, ty, tz))


def _sample_number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidSample(f"sample field {name} must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an int too large for a float
        raise InvalidSample(f"sample field {name} is out of range for a float") from None
    if not math.isfinite(v):
        raise InvalidSample(f"sample field {name} must be finite, got {value!r}")
    return v


@dataclass(frozen=True, slots=True)
class RecognizerEvent:
    """The recognizer's answer to one sample (or to a stall check).

    Attributes
    ----------
    t_s : float
        Time of the sample (or of the stall check) (s).
    depth_mm : float
        Depth of the tip: the sample's, or the integrated one (mm).
    state : DrillState
    thrust_n : float
        Filtered, tared thrust along the drill axis (N).
    raw_thrust_n : float
        Unfiltered tared thrust of this sample (N).
    switch_positions : Mapping[str, float or None]
        ``P_s2..P_s5`` recorded so far (mm), read-only.
    stop : bool
        True once any stop has been issued; never cleared within a run.
    reason : str or None
        Why the run stopped (the first reason), None while not stopped.
    tared : bool
        Whether the tare is complete (no transition happens before).
    """

    t_s: float
    depth_mm: float
    state: DrillState
    thrust_n: float
    raw_thrust_n: float
    switch_positions: Mapping[str, float | None]
    stop: bool
    reason: str | None
    tared: bool

    @property
    def state_name(self) -> str:
        return _LABELS[self.state]

    def to_dict(self) -> dict[str, Any]:
        """The server message of spec section 10 (plain JSON types)."""
        return {
            "t": self.t_s,
            "state": int(self.state),
            "state_name": _LABELS[self.state],
            "thrust_N": self.thrust_n,
            "switch_positions": dict(self.switch_positions),
            "stop": self.stop,
            "reason": self.reason,
            "depth_mm": self.depth_mm,
        }


class Recognizer:
    """The five-state machine of paper Fig. 6 with the stop policy of spec section 8.

    Parameters
    ----------
    thresholds : Thresholds
        ``f_th1..f_th4`` (N), eq. 6.
    f_peak2_n : float
        Simulated peak thrust in cortex 2 (N); sets the thrust ceiling.
    plan_end_mm : float
        Planned end depth of the path (mm); sets the depth stop.
    settings : RecognizerSettings

    Examples
    --------
    >>> from services.force import Thresholds
    >>> r = Recognizer(Thresholds(2.0, 6.0, 4.0, 2.0), f_peak2_n=10.0, plan_end_mm=12.0,
    ...                settings=RecognizerSettings(stop_at=None))
    >>> r.update(Sample(0.0, -1.0, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))).state_name
    'non-contact'
    """

    __slots__ = (
        "_bias",
        "_buf_t",
        "_buf_v",
        "_cand_depth",
        "_cand_t",
        "_cap",
        "_ceiling_n",
        "_count",
        "_armed",
        "_depth_last",
        "_depth_limit_mm",
        "_f_last",
        "_f_peak2_n",
        "_head",
        "_n_axis",
        "_plan_end_mm",
        "_raw_last",
        "_reason",
        "_resum_countdown",
        "_settings",
        "_state",
        "_stop",
        "_sum",
        "_switch",
        "_switch_view",
        "_t_first",
        "_t_last",
        "_tare_done",
        "_tare_n",
        "_tare_sum",
        "_th",
    )

    def __init__(
        self,
        thresholds: Thresholds,
        *,
        f_peak2_n: float,
        plan_end_mm: float,
        settings: RecognizerSettings | None = None,
    ) -> None:
        settings = RecognizerSettings() if settings is None else settings
        if not isinstance(settings, RecognizerSettings):
            raise InvalidParameters(f"settings must be RecognizerSettings, got {settings!r}")
        if not isinstance(thresholds, Thresholds):
            raise InvalidParameters(f"thresholds must be Thresholds, got {thresholds!r}")
        th = tuple(
            _check_finite(f"thresholds.{n}", getattr(thresholds, n))
            for n in ("f_th1", "f_th2", "f_th3", "f_th4")
        )
        self._th: tuple[float, float, float, float] = th  # type: ignore[assignment]
        self._f_peak2_n = _check_finite("f_peak2_n", f_peak2_n, low=0.0, strict=True)
        self._plan_end_mm = _check_finite("plan_end_mm", plan_end_mm)
        self._settings = settings
        self._n_axis = settings.axis_unit
        self._cap = settings.ring_slots
        self._ceiling_n = settings.ceiling_factor * self._f_peak2_n
        self._depth_limit_mm = self._plan_end_mm + settings.depth_margin_mm
        self._reset()

    def _reset(self) -> None:
        self._state = 1
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._depth_last = self._settings.start_depth_mm
        self._tare_sum = 0.0
        self._tare_n = 0
        self._tare_done = False
        self._bias = 0.0
        self._buf_t = [0.0] * self._cap
        self._buf_v = [0.0] * self._cap
        self._head = 0
        self._count = 0
        self._sum = 0.0
        self._resum_countdown = _RESUM_EVERY
        self._armed = False
        self._cand_t: float | None = None
        self._cand_depth = 0.0
        self._set_switch(dict.fromkeys(SWITCH_NAMES))
        self._stop = False
        self._reason: str | None = None
        self._f_last = 0.0
        self._raw_last = 0.0

    def _set_switch(self, switch: dict[str, float | None]) -> None:
        # Events share one read-only view; a new switch position replaces the dict.
        self._switch = switch
        self._switch_view = MappingProxyType(switch)

    # -- public read-only properties ---------------------------------------------------------

    @property
    def state(self) -> DrillState:
        return _STATES[self._state]

    @property
    def switch_positions(self) -> dict[str, float | None]:
        return dict(self._switch)

    @property
    def stopped(self) -> bool:
        return self._stop

    @property
    def reason(self) -> str | None:
        return self._reason

    @property
    def settings(self) -> RecognizerSettings:
        return self._settings

    @property
    def thresholds(self) -> Thresholds:
        return Thresholds(*self._th)

    @property
    def bias_n(self) -> float:
        """The tare (partial until the tare is complete) (N)."""
        return self._bias

    # -- the stream --------------------------------------------------------------------------

    def update(self, sample: Sample) -> RecognizerEvent:
        """Take one sample, return the state, filtered thrust, switch positions and stop flag.

        Raises
        ------
        InvalidSample
            Non-finite value, a wrench that is not six numbers, or ``t_s`` not after the
            previous sample's; the recognizer is left unchanged.
        """
        t, depth, raw = self._accept(sample)
        if not self._tare_done:
            self._tare(t, raw)
        bias = self._bias
        f = self._filter(t, raw) - bias
        self._f_last = f
        self._raw_last = raw - bias
        if self._tare_done and self._state < 5:
            self._step_state(t, depth, f)
        if not self._stop:
            self._check_stops(depth, f)
        self._t_last = t
        self._depth_last = depth
        return RecognizerEvent(
            t,
            depth,
            _STATES[self._state],
            f,
            raw - bias,
            self._switch_view,
            self._stop,
            self._reason,
            self._tare_done,
        )

    def _accept(self, sample: Sample) -> tuple[float, float, float]:
        """Validate without changing anything; return time, depth and raw axial thrust."""
        t = sample.t_s
        depth = sample.depth_mm
        w = sample.wrench
        t_last = self._t_last
        try:
            if len(w) != 6:
                raise InvalidSample(
                    f"wrench must be six numbers [fx, fy, fz, tx, ty, tz], got {len(w)}"
                )
            fx, fy, fz, tx, ty, tz = w
            # 0 * x is 0 for every finite x and NaN for NaN or inf, without overflow.
            probe = t * 0.0 + fx * 0.0 + fy * 0.0 + fz * 0.0 + tx * 0.0 + ty * 0.0 + tz * 0.0
            if depth is not None:
                probe += depth * 0.0
            if not probe == 0.0:
                raise InvalidSample(_nonfinite_message(sample))
            if t_last is not None and not t > t_last:
                raise InvalidSample(
                    f"sample time t={t!r} s is not after the previous sample's t={t_last!r} s"
                )
            nx, ny, nz = self._n_axis
            raw = fx * nx + fy * ny + fz * nz
        except TypeError:
            raise InvalidSample(f"sample fields must be numbers, got {sample!r}") from None
        if depth is None:
            depth = (
                self._depth_last
                if t_last is None
                else self._depth_last + self._settings.feed_mm_s * (t - t_last)
            )
        return t, depth, raw

    def _tare(self, t: float, raw: float) -> None:
        if self._t_first is None:
            self._t_first = t
        if t - self._t_first < self._settings.tare_s:
            self._tare_sum += raw
            self._tare_n += 1
        else:
            self._tare_done = True
        if self._tare_n:
            self._bias = self._tare_sum / self._tare_n

    def _filter(self, t: float, raw: float) -> float:
        """Push ``raw`` into the ring buffer; return the mean over ``(t - window, t]``."""
        cap = self._cap
        buf_t = self._buf_t
        buf_v = self._buf_v
        head = self._head
        count = self._count
        s = self._sum
        cut = t - self._settings.filter_window_s + _TIME_EPS_S
        while count and (buf_t[head] <= cut or count == cap):
            s -= buf_v[head]
            head += 1
            if head == cap:
                head = 0
            count -= 1
        if not count:
            s = 0.0
        i = head + count
        if i >= cap:
            i -= cap
        buf_t[i] = t
        buf_v[i] = raw
        count += 1
        s += raw
        self._resum_countdown -= 1
        if not self._resum_countdown:
            s = self._exact_sum(head, count)
            self._resum_countdown = _RESUM_EVERY
        self._head = head
        self._count = count
        self._sum = s
        return s / count

    def _step_state(self, t: float, depth: float, f: float) -> None:
        state = self._state
        f_th1, f_th2, f_th3, f_th4 = self._th
        if state == 1:
            cond = f >= f_th1
        elif state == 2:
            if not self._armed and f >= f_th2:
                self._armed = True
            cond = self._armed and f < f_th2
        elif state == 3:
            if not self._armed and f < f_th3:
                self._armed = True
            cond = self._armed and f >= f_th3
        else:
            cond = f < f_th4
        if not cond:
            self._cand_t = None
            return
        if self._cand_t is None:
            self._cand_t = t
            self._cand_depth = depth
        if t - self._cand_t >= self._settings.debounce_s - _TIME_EPS_S:
            state += 1
            self._state = state
            switch = dict(self._switch)
            switch[SWITCH_NAMES[state - 2]] = self._cand_depth
            self._set_switch(switch)
            self._cand_t = None
            self._armed = state == 4  # entering 4 proved f >= f_th3

    def _check_stops(self, depth: float, f: float) -> None:
        stop_at = self._settings.stop_at
        if stop_at is not None and self._state >= stop_at:
            self._issue_stop(f"reached {_LABELS[self._state]} (stop_at={stop_at})")
        elif depth > self._depth_limit_mm:
            self._issue_stop(
                f"depth {depth:.2f} mm past the planned end {self._plan_end_mm:.2f} mm + "
                f"{self._settings.depth_margin_mm:.2f} mm margin"
            )
        elif f > self._ceiling_n:
            self._issue_stop(
                f"thrust {f:.2f} N above the ceiling {self._ceiling_n:.2f} N "
                f"({self._settings.ceiling_factor:g} x f_peak2 {self._f_peak2_n:.2f} N)"
            )

    def _issue_stop(self, reason: str) -> None:
        if not self._stop:
            self._stop = True
            self._reason = reason

    def _exact_sum(self, head: int, count: int) -> float:
        return math.fsum(self._window_values(head, count))

    def _window_values(self, head: int, count: int) -> list[float]:
        end = head + count
        if end <= self._cap:
            return self._buf_v[head:end]
        return self._buf_v[head:] + self._buf_v[: end - self._cap]

    def _window_times(self, head: int, count: int) -> list[float]:
        end = head + count
        if end <= self._cap:
            return self._buf_t[head:end]
        return self._buf_t[head:] + self._buf_t[: end - self._cap]

    def check_stall(self, t_now_s: float) -> RecognizerEvent | None:
        """Watchdog: issue STOP when no sample came for ``stall_timeout_s`` while drilling.

        Drilling means states 2..4. Returns the STOP event when this call issues the stop,
        otherwise None (no stall, not drilling, no sample yet, or already stopped: the stop
        was announced before and every later event carries it). ``t_now_s`` is in the
        samples' time base.
        """
        t_now = _check_finite("t_now_s", t_now_s)
        if self._stop or self._t_last is None or not 2 <= self._state <= 4:
            return None
        gap = t_now - self._t_last
        timeout = self._settings.stall_timeout_s
        if gap < timeout - _TIME_EPS_S:
            return None
        self._issue_stop(
            f"stream stalled: no sample for {gap:.3f} s (timeout {timeout:.3f} s) "
            f"in {_LABELS[self._state]}"
        )
        return RecognizerEvent(
            t_now,
            self._depth_last,
            _STATES[self._state],
            self._f_last,
            self._raw_last,
            self._switch_view,
            True,
            self._reason,
            self._tare_done,
        )

    # -- serialisation -----------------------------------------------------------------------

    def to_state(self) -> dict[str, Any]:
        """The whole state as plain JSON types; :meth:`from_state` restores it exactly."""
        return {
            "version": _STATE_VERSION,
            "settings": self._settings.to_dict(),
            "thresholds": dict(zip(("f_th1", "f_th2", "f_th3", "f_th4"), self._th, strict=True)),
            "f_peak2_n": self._f_peak2_n,
            "plan_end_mm": self._plan_end_mm,
            "state": self._state,
            "t_first": self._t_first,
            "t_last": self._t_last,
            "depth_last": self._depth_last,
            "tare_sum": self._tare_sum,
            "tare_n": self._tare_n,
            "tare_done": self._tare_done,
            "bias": self._bias,
            "filter_t": self._window_times(self._head, self._count),
            "filter_raw": self._window_values(self._head, self._count),
            "filter_sum": self._sum,
            "resum_countdown": self._resum_countdown,
            "armed": self._armed,
            "cand_t": self._cand_t,
            "cand_depth": self._cand_depth,
            "switch_positions": dict(self._switch),
            "stop": self._stop,
            "reason": self._reason,
            "f_last": self._f_last,
            "raw_last": self._raw_last,
        }

    @classmethod
    def from_state(cls, d: Mapping[str, Any]) -> Recognizer:
        """Rebuild a recognizer from :meth:`to_state` output (possibly through JSON)."""
        try:
            if d["version"] != _STATE_VERSION:
                raise InvalidParameters(
                    f"recognizer state version {d['version']!r} is not {_STATE_VERSION}"
                )
            r = cls(
                Thresholds(**d["thresholds"]),
                f_peak2_n=d["f_peak2_n"],
                plan_end_mm=d["plan_end_mm"],
                settings=RecognizerSettings.from_dict(d["settings"]),
            )
            times = [float(v) for v in d["filter_t"]]
            values = [float(v) for v in d["filter_raw"]]
            if len(times) != len(values) or len(times) > r._cap:
                raise InvalidParameters("recognizer state: filter buffer does not fit")
            r._buf_t[: len(times)] = times
            r._buf_v[: len(values)] = values
            r._count = len(times)
            r._sum = float(d["filter_sum"])
            r._resum_countdown = int(d["resum_countdown"])
            state = int(d["state"])
            if state not in range(1, 6):
                raise InvalidParameters(f"recognizer state: state {state!r} is not 1..5")
            r._state = state
            r._t_first = _opt_float(d["t_first"])
            r._t_last = _opt_float(d["t_last"])
            r._depth_last = float(d["depth_last"])
            r._tare_sum = float(d["tare_sum"])
            r._tare_n = int(d["tare_n"])
            r._tare_done = bool(d["tare_done"])
            r._bias = float(d["bias"])
            r._armed = bool(d["armed"])
            r._cand_t = _opt_float(d["cand_t"])
            r._cand_depth = float(d["cand_depth"])
            r._set_switch({k: _opt_float(d["switch_positions"][k]) for k in SWITCH_NAMES})
            r._stop = bool(d["stop"])
            r._reason = None if d["reason"] is None else str(d["reason"])
            r._f_last = float(d["f_last"])
            r._raw_last = float(d["raw_last"])
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InvalidParameters):
                raise
            raise InvalidParameters(f"recognizer state is malformed: {exc!r}") from None
        return r


def _opt_float(v: object) -> float | None:
    return None if v is None else float(v)  # type: ignore[arg-type]


def _nonfinite_message(sample: Sample) -> str:
    names = ("fx", "fy", "fz", "tx", "ty", "tz")
    fields: list[tuple[str, Any]] = [("t_s", sample.t_s), ("depth_mm", sample.depth_mm)]
    fields += [(f"wrench {n}", v) for n, v in zip(names, sample.wrench, strict=True)]
    bad = [n for n, v in fields if v is not None and not math.isfinite(v)]
    return f"sample has non-finite values in {', '.join(bad)}: {sample!r}"


# -- predictions and accuracy (spec sections 6 and 8) ----------------------------------------


def tip_schedule(
    start_depth_mm: float, end_depth_mm: float, *, feed_mm_s: float, rate_hz: float
) -> int:
    """Number of samples while the tip advances from ``start_depth_mm`` to ``end_depth_mm``.

    Sample ``i`` is at ``t = i / rate_hz`` (s) and ``depth = start_depth_mm + feed_mm_s * t``
    (mm); the wrench simulator and :func:`predict_switch_positions` share this schedule so a
    live run and its prediction see the same depths.
    """
    for name, value in (("feed_mm_s", feed_mm_s), ("rate_hz", rate_hz)):
        _check_finite(name, value, low=0.0, strict=True)
    span = _check_finite("end_depth_mm", end_depth_mm) - _check_finite(
        "start_depth_mm", start_depth_mm
    )
    if span < 0:
        raise InvalidParameters(
            f"end depth {end_depth_mm!r} mm is before the start depth {start_depth_mm!r} mm"
        )
    return int(math.floor(span / feed_mm_s * rate_hz + 1e-9)) + 1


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
    the depth is given in every sample. The prediction uses ``stop_at=None`` and no depth stop
    (stops do not change the recognition anyway); the other settings (debounce, filter, tare)
    are those of the live run.

    Returns
    -------
    dict
        ``P_s2..P_s5`` in mm, None for a state the curve never reaches; all None when
        ``result.thresholds`` is None or ``result.key.f_peak2`` is not positive.
    """
    settings = RecognizerSettings() if settings is None else settings
    empty: dict[str, float | None] = dict.fromkeys(SWITCH_NAMES)
    f_peak2 = result.key.f_peak2
    if result.thresholds is None or f_peak2 is None or not f_peak2 > 0:
        return empty
    settings = dataclasses.replace(settings, stop_at=None, depth_margin_mm=1e9)
    recognizer = Recognizer(
        result.thresholds,
        f_peak2_n=f_peak2,
        plan_end_mm=result.path.length_mm,
        settings=settings,
    )
    depth_grid = np.asarray(result.depth_mm, dtype=np.float64)
    force_grid = np.asarray(result.force_n, dtype=np.float64)
    d0 = float(depth_grid[0])
    feed = result.drill.feed_mm_s
    n = tip_schedule(d0, float(depth_grid[-1]), feed_mm_s=feed, rate_hz=rate_hz)
    t = np.arange(n) / rate_hz
    depth = d0 + feed * t
    force = np.interp(depth, depth_grid, force_grid)
    ux, uy, uz = settings.axis_unit
    update = recognizer.update
    for ti, di, fi in zip(t.tolist(), depth.tolist(), force.tolist(), strict=True):
        update(Sample(ti, di, (fi * ux, fi * uy, fi * uz, 0.0, 0.0, 0.0)))
        if recognizer.state == DrillState.PENETRATED:
            break
    return recognizer.switch_positions


def with_predictions(
    result: SimulationResult,
    *,
    settings: RecognizerSettings | None = None,
    rate_hz: float = 1000.0,
) -> SimulationResult:
    """``result`` with ``predicted_switch_mm`` filled by :func:`predict_switch_positions`."""
    predicted = predict_switch_positions(result, settings=settings, rate_hz=rate_hz)
    return dataclasses.replace(result, predicted_switch_mm=predicted)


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
