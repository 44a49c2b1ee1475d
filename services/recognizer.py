"""Real-time drilling state recognition (paper III.B, Fig. 6): the five-state machine.

Spec sections 6 (predicted switch positions), 8 (state recognition) and 10 (message fields) of
``drilling-model.md``. The recognizer is a pure object: it reads no clock and does no I/O; time
arrives in the samples (and, for the stall watchdog, in :meth:`Recognizer.check_stall`). All it
changes while running is one :class:`RecognizerState`, plain JSON through
:meth:`Recognizer.to_state`, so a dropped connection resumes the run exactly where it stopped.
The noise-free prediction over a model curve (spec section 6) is :mod:`services.prediction`,
an array form of this machine with identical results.

Choices the spec leaves open, fixed here:

- **Tare.** ``bias`` is the mean raw thrust of the samples with ``t - t_first < tare_s`` (less
  1 ns for rounding: :func:`in_tare`, the rule :mod:`services.identify` and the ROS bridge
  share). No transition is evaluated before the tare is complete (the first sample at or
  after ``t_first + tare_s``); meanwhile the reported thrust is tared with the partial mean.
  A run that starts in contact with the bone would tare the contact force away: start in air.
- **Time comparisons** (filter window, debounce, stall timeout) allow 1 ns for the rounding of
  sample times, so 100 samples at 1 kHz hold a condition for 0.1 s.
- **Filter.** A causal moving average over the time window ``(t - filter_window_s, t]`` of the
  *raw* thrust, minus the bias (the same as averaging the tared thrust, the bias being constant
  once the tare is done). The window holds at most ``ceil(max_rate_hz * filter_window_s) + 1``
  samples; at a higher sample rate the oldest sample is dropped and the window is shorter
  than ``filter_window_s``.
- **Exact sums.** The tare and the filter add each thrust as an integer number of
  ``THRUST_QUANTUM_N`` (2^-30 N, about 1e-9 N, far below any force sensor's resolution): the
  sums are exact, never drift, and numpy reproduces them bit for bit.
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
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from enum import IntEnum
from types import MappingProxyType
from typing import Any

import numpy as np

from services.errors import InvalidParameters, InvalidSample
from services.force import Thresholds

__all__ = [
    "SWITCH_NAMES",
    "DrillState",
    "Recognizer",
    "RecognizerEvent",
    "RecognizerSettings",
    "RecognizerState",
    "Sample",
    "in_tare",
    "tare_bias_n",
    "tip_schedule",
]

SWITCH_NAMES: tuple[str, str, str, str] = ("P_s2", "P_s3", "P_s4", "P_s5")
"""Keys of the switch positions: ``P_sN`` is the depth (mm) where state N was entered."""

_STATE_VERSION = 2  # 2: exact integer thrust sums (version 1 is still read)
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


THRUST_QUANTUM_N = 2.0**-30
"""Resolution of the thrust sums of the tare and the filter (N), about 1e-9 N."""

THRUST_LIMIT_N = 1e12
"""Thrust magnitude beyond which a sample's thrust is clamped in the sums (N)."""


def quantize_thrust(thrust_n: float) -> int:
    """``thrust_n`` as an integer number of ``THRUST_QUANTUM_N`` (round half to even).

    The tare and the moving average add these integers, so their sums are exact: they never
    drift over a long run and the array form of the prediction (:mod:`services.prediction`,
    ``numpy.rint`` and integer cumulative sums) gets the very same filtered thrust, bit for
    bit. A thrust beyond ``THRUST_LIMIT_N`` (a broken sensor) is clamped first.
    """
    return round(min(max(thrust_n, -THRUST_LIMIT_N), THRUST_LIMIT_N) * 1073741824.0)


def in_tare(t_s: Any, t_first_s: float, tare_s: float) -> Any:
    """Whether a sample at ``t_s`` belongs to the tare that started at ``t_first_s``.

    The one tare rule of the project (the recognizer, :mod:`services.identify` and the ROS
    bridge all call it): a sample is in the tare when ``t_s - t_first_s < tare_s``, less 1 ns
    for the rounding of sample times, so a sample at ``t_first_s + tare_s`` (the first one at
    or after the tare's end, where the recognizer completes the tare) is never part of it.
    ``t_s`` may be a float or an array (the answer has its shape); ``tare_s = 0`` takes no
    sample.
    """
    return t_s - t_first_s < tare_s - _TIME_EPS_S


def tare_bias_n(t_s: np.ndarray, thrust_n: np.ndarray, tare_s: float) -> float:
    """Mean of ``thrust_n`` over the tare (:func:`in_tare` from the first sample), 0 if empty.

    Parameters
    ----------
    t_s : ndarray, shape (n,)
        Sample times (s), increasing.
    thrust_n : ndarray, shape (n,)
        Raw thrust (N).
    tare_s : float
        Length of the tare (s).
    """
    t = np.asarray(t_s, dtype=np.float64)
    if t.size == 0:
        return 0.0
    mask = in_tare(t, float(t[0]), tare_s)
    return float(np.mean(np.asarray(thrust_n, dtype=np.float64)[mask])) if mask.any() else 0.0


def _deque_f() -> deque[float]:
    return deque()


def _deque_i() -> deque[int]:
    return deque()


def _no_switch() -> dict[str, float | None]:
    return dict.fromkeys(SWITCH_NAMES)


@dataclass(slots=True)
class RecognizerState:
    """Everything a :class:`Recognizer` changes while it runs (the rest is its configuration).

    :meth:`Recognizer.to_state` writes these fields under their own names (the filter window
    as two lists); :meth:`Recognizer.from_state` reads them back, so the serialized format is
    the field list below and nothing else. Thrust sums are exact integers in units of
    ``THRUST_QUANTUM_N`` (see :func:`quantize_thrust`).
    """

    state: int = 1
    t_first: float | None = None
    t_last: float | None = None
    depth_last: float = 0.0
    tare_q: int = 0
    tare_n: int = 0
    tare_done: bool = False
    bias: float = 0.0
    filter_t: deque[float] = field(default_factory=_deque_f)
    filter_q: deque[int] = field(default_factory=_deque_i)
    filter_q_sum: int = 0
    armed: bool = False
    cand_t: float | None = None
    cand_depth: float = 0.0
    switch_positions: dict[str, float | None] = field(default_factory=_no_switch)
    stop: bool = False
    reason: str | None = None
    f_last: float = 0.0
    raw_last: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types, one key per field."""
        d = asdict(self)
        d["filter_t"] = list(self.filter_t)
        d["filter_q"] = list(self.filter_q)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RecognizerState:
        """Read :meth:`to_dict` output; raises KeyError, TypeError or ValueError if malformed."""
        kwargs = {f.name: _FIELD_READERS[str(f.type)](d[f.name]) for f in fields(cls)}
        return cls(**kwargs)

    @classmethod
    def from_v1(cls, d: Mapping[str, Any]) -> RecognizerState:
        """Read a version-1 state (float sums, no quantum): the sums are rebuilt exactly."""
        v2 = {k: d[k] for k in _V1_SHARED_KEYS}
        window = [quantize_thrust(float(v)) for v in d["filter_raw"]]
        v2["filter_q"] = window
        v2["filter_q_sum"] = sum(window)
        v2["tare_q"] = quantize_thrust(float(d["tare_sum"]))
        return cls.from_dict(v2)


def _read_switch(v: Mapping[str, Any]) -> dict[str, float | None]:
    return {k: _opt_float(v[k]) for k in SWITCH_NAMES}


def _read_floats(v: Sequence[Any]) -> deque[float]:
    if isinstance(v, str | bytes):
        raise TypeError(f"a list of numbers was expected, got {v!r}")
    return deque(float(x) for x in v)


def _read_ints(v: Sequence[Any]) -> deque[int]:
    if isinstance(v, str | bytes):
        raise TypeError(f"a list of integers was expected, got {v!r}")
    return deque(_read_int(x) for x in v)


def _read_bool(v: object) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"true or false was expected, got {v!r}")
    return v


def _read_int(v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise TypeError(f"an integer was expected, got {v!r}")
    return int(v)


# Keys of a version-1 state read unchanged by version 2 (its float sums are rebuilt exactly).
_V1_SHARED_KEYS = (
    "state", "t_first", "t_last", "depth_last", "tare_n", "tare_done", "bias", "filter_t",
    "armed", "cand_t", "cand_depth", "switch_positions", "stop", "reason", "f_last", "raw_last",
)  # fmt: skip


_FIELD_READERS: dict[str, Any] = {
    "int": _read_int,
    "float": float,
    "float | None": lambda v: _opt_float(v),
    "bool": _read_bool,
    "str | None": lambda v: None if v is None else str(v),
    "deque[float]": _read_floats,
    "deque[int]": _read_ints,
    "dict[str, float | None]": _read_switch,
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

    The configuration is fixed at construction; everything that changes lives in one
    :class:`RecognizerState` (``_s``).

    Examples
    --------
    >>> from services.force import Thresholds
    >>> r = Recognizer(Thresholds(2.0, 6.0, 4.0, 2.0), f_peak2_n=10.0, plan_end_mm=12.0,
    ...                settings=RecognizerSettings(stop_at=None))
    >>> r.update(Sample(0.0, -1.0, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))).state_name
    'non-contact'
    """

    __slots__ = (
        "_cap",
        "_ceiling_n",
        "_depth_limit_mm",
        "_f_peak2_n",
        "_n_axis",
        "_plan_end_mm",
        "_s",
        "_settings",
        "_switch_view",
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
        self._set_state(RecognizerState(depth_last=settings.start_depth_mm))

    def _set_state(self, s: RecognizerState) -> None:
        self._s = s
        self._switch_view = MappingProxyType(s.switch_positions)

    def _set_switch(self, switch: dict[str, float | None]) -> None:
        # Events share one read-only view; a new switch position replaces the dict.
        self._s.switch_positions = switch
        self._switch_view = MappingProxyType(switch)

    # -- public read-only properties ---------------------------------------------------------

    @property
    def state(self) -> DrillState:
        return _STATES[self._s.state]

    @property
    def switch_positions(self) -> dict[str, float | None]:
        return dict(self._s.switch_positions)

    @property
    def stopped(self) -> bool:
        return self._s.stop

    @property
    def reason(self) -> str | None:
        return self._s.reason

    @property
    def settings(self) -> RecognizerSettings:
        return self._settings

    @property
    def thresholds(self) -> Thresholds:
        return Thresholds(*self._th)

    @property
    def bias_n(self) -> float:
        """The tare (partial until the tare is complete) (N)."""
        return self._s.bias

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
        s = self._s
        if not s.tare_done:
            self._tare(s, t, raw)
        bias = s.bias
        f = self._filter(s, t, raw) - bias
        s.f_last = f
        s.raw_last = raw - bias
        if s.tare_done and s.state < 5:
            self._step_state(s, t, depth, f)
        if not s.stop:
            self._check_stops(s, depth, f)
        s.t_last = t
        s.depth_last = depth
        return RecognizerEvent(
            t,
            depth,
            _STATES[s.state],
            f,
            raw - bias,
            self._switch_view,
            s.stop,
            s.reason,
            s.tare_done,
        )

    def _accept(self, sample: Sample) -> tuple[float, float, float]:
        """Validate without changing anything; return time, depth and raw axial thrust."""
        t = sample.t_s
        depth = sample.depth_mm
        w = sample.wrench
        t_last = self._s.t_last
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
            depth_last = self._s.depth_last
            depth = (
                depth_last
                if t_last is None
                else depth_last + self._settings.feed_mm_s * (t - t_last)
            )
        return t, depth, raw

    def _tare(self, s: RecognizerState, t: float, raw: float) -> None:
        if s.t_first is None:
            s.t_first = t
        if in_tare(t, s.t_first, self._settings.tare_s):
            s.tare_q += quantize_thrust(raw)
            s.tare_n += 1
            s.bias = s.tare_q * THRUST_QUANTUM_N / s.tare_n
        else:
            s.tare_done = True

    def _filter(self, s: RecognizerState, t: float, raw: float) -> float:
        """Push ``raw`` into the window; return the mean over ``(t - window, t]``."""
        buf_t = s.filter_t
        buf_q = s.filter_q
        cap = self._cap
        total = s.filter_q_sum
        cut = t - self._settings.filter_window_s + _TIME_EPS_S
        while buf_t and (buf_t[0] <= cut or len(buf_t) == cap):
            buf_t.popleft()
            total -= buf_q.popleft()
        # quantize_thrust(raw), inlined on the common path
        q = round(raw * 1073741824.0) if -1e12 <= raw <= 1e12 else quantize_thrust(raw)
        buf_t.append(t)
        buf_q.append(q)
        total += q
        s.filter_q_sum = total
        return total * THRUST_QUANTUM_N / len(buf_t)

    def _step_state(self, s: RecognizerState, t: float, depth: float, f: float) -> None:
        state = s.state
        f_th1, f_th2, f_th3, f_th4 = self._th
        if state == 1:
            cond = f >= f_th1
        elif state == 2:
            if not s.armed and f >= f_th2:
                s.armed = True
            cond = s.armed and f < f_th2
        elif state == 3:
            if not s.armed and f < f_th3:
                s.armed = True
            cond = s.armed and f >= f_th3
        else:
            cond = f < f_th4
        if not cond:
            s.cand_t = None
            return
        if s.cand_t is None:
            s.cand_t = t
            s.cand_depth = depth
        if t - s.cand_t >= self._settings.debounce_s - _TIME_EPS_S:
            state += 1
            s.state = state
            switch = dict(s.switch_positions)
            switch[SWITCH_NAMES[state - 2]] = s.cand_depth
            self._set_switch(switch)
            s.cand_t = None
            s.armed = state == 4  # entering 4 proved f >= f_th3

    def _check_stops(self, s: RecognizerState, depth: float, f: float) -> None:
        stop_at = self._settings.stop_at
        if stop_at is not None and s.state >= stop_at:
            self._issue_stop(f"reached {_LABELS[s.state]} (stop_at={stop_at})")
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
        s = self._s
        if not s.stop:
            s.stop = True
            s.reason = reason

    def check_stall(self, t_now_s: float) -> RecognizerEvent | None:
        """Watchdog: issue STOP when no sample came for ``stall_timeout_s`` while drilling.

        Drilling means states 2..4. Returns the STOP event when this call issues the stop,
        otherwise None (no stall, not drilling, no sample yet, or already stopped: the stop
        was announced before and every later event carries it). ``t_now_s`` is in the
        samples' time base.
        """
        t_now = _check_finite("t_now_s", t_now_s)
        s = self._s
        if s.stop or s.t_last is None or not 2 <= s.state <= 4:
            return None
        gap = t_now - s.t_last
        timeout = self._settings.stall_timeout_s
        if gap < timeout - _TIME_EPS_S:
            return None
        self._issue_stop(
            f"stream stalled: no sample for {gap:.3f} s (timeout {timeout:.3f} s) "
            f"in {_LABELS[s.state]}"
        )
        return RecognizerEvent(
            t_now,
            s.depth_last,
            _STATES[s.state],
            s.f_last,
            s.raw_last,
            self._switch_view,
            True,
            s.reason,
            s.tare_done,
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
            **self._s.to_dict(),
        }

    @classmethod
    def from_state(cls, d: Mapping[str, Any]) -> Recognizer:
        """Rebuild a recognizer from :meth:`to_state` output (possibly through JSON)."""
        try:
            if d["version"] not in (1, _STATE_VERSION):
                raise InvalidParameters(
                    f"recognizer state version {d['version']!r} is not 1 or {_STATE_VERSION}"
                )
            r = cls(
                Thresholds(**d["thresholds"]),
                f_peak2_n=d["f_peak2_n"],
                plan_end_mm=d["plan_end_mm"],
                settings=RecognizerSettings.from_dict(d["settings"]),
            )
            version = d["version"]
            s = RecognizerState.from_v1(d) if version == 1 else RecognizerState.from_dict(d)
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, InvalidParameters):
                raise
            raise InvalidParameters(f"recognizer state is malformed: {exc!r}") from None
        if len(s.filter_t) != len(s.filter_q) or len(s.filter_t) > r._cap:
            raise InvalidParameters("recognizer state: filter buffer does not fit")
        if s.filter_q_sum != sum(s.filter_q):
            raise InvalidParameters("recognizer state: the filter sum does not match its window")
        if s.state not in range(1, 6):
            raise InvalidParameters(f"recognizer state: state {s.state!r} is not 1..5")
        r._set_state(s)
        return r


def _opt_float(v: object) -> float | None:
    return None if v is None else float(v)  # type: ignore[arg-type]


def _nonfinite_message(sample: Sample) -> str:
    names = ("fx", "fy", "fz", "tx", "ty", "tz")
    values: list[tuple[str, Any]] = [("t_s", sample.t_s), ("depth_mm", sample.depth_mm)]
    values += [(f"wrench {n}", v) for n, v in zip(names, sample.wrench, strict=True)]
    bad = [n for n, v in values if v is not None and not math.isfinite(v)]
    return f"sample has non-finite values in {', '.join(bad)}: {sample!r}"


# -- the sample schedule shared by the wrench simulator and the prediction -------------------


def tip_schedule(
    start_depth_mm: float, end_depth_mm: float, *, feed_mm_s: float, rate_hz: float
) -> int:
    """Number of samples while the tip advances from ``start_depth_mm`` to ``end_depth_mm``.

    Sample ``i`` is at ``t = i / rate_hz`` (s) and ``depth = start_depth_mm + feed_mm_s * t``
    (mm); the wrench simulator and :func:`services.prediction.predict_switch_positions` share
    this schedule so a live run and its prediction see the same depths.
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
