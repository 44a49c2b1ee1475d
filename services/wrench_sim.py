"""Realistic live wrench streams from a simulated plan (spec section 9 of ``drilling-model.md``).

The thrust of a :class:`~services.force.SimulationResult` is sampled at the sensor rate while the
tip advances at the feed speed, then dressed as a force/torque sensor would see it: Gaussian
noise, the spindle's vibration line, a constant bias, the thrust along a configurable sensor
axis, small lateral forces and torques. To mimic model error, pass a result simulated with the
"true" material (``force.simulate(..., material=true_material)``) while the recognizer uses the
plan's thresholds.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import numpy as np

from services.errors import InvalidParameters
from services.force import SimulationResult
from services.geometry import orthonormal_frame
from services.recognizer import Sample, tip_schedule

__all__ = ["orthonormal_frame", "simulate_wrench"]

_CHUNK = 4096


def _nonneg(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0):
        raise InvalidParameters(f"{name} must be finite and >= 0, got {value!r}")
    return v


def simulate_wrench(
    result: SimulationResult,
    *,
    rate_hz: float = 1000.0,
    seed: int = 0,
    noise_n: float = 0.05,
    vibration_n: float = 0.2,
    spindle_rpm: float | None = None,
    bias_n: float | Sequence[float] = (0.0, 0.0, 1.3),
    axis_sensor: Sequence[float] = (0.0, 0.0, 1.0),
    lateral_n: float = 0.3,
    torque_nm: float = 0.02,
    include_depth: bool = True,
    start_depth_mm: float | None = None,
    t0_s: float = 0.0,
) -> Iterator[Sample]:
    """Stream the wrench a sensor would measure while the plan is drilled (spec section 9).

    Sample ``i`` is at ``t = t0_s + i / rate_hz`` with the tip at
    ``depth = start + feed * i / rate_hz`` (``start`` defaults to ``result.depth_mm[0]``; the
    stream ends at ``result.depth_mm[-1]``; the same schedule as
    :func:`services.prediction.predict_switch_positions`). With ``F`` the model thrust
    interpolated linearly at that depth, the wrench in the sensor frame is::

        force  = (F + A sin(2 pi f_spindle t + phi) + noise) n
                 + lateral_n (cos(2 pi f_spindle t + phi) e1 + sin(...) e2)
                 + noise_n (g1 e1 + g2 e2) + bias
        torque = torque_nm (F / F_max) n + 0.1 torque_nm (g3, g4, g5)

    ``n`` is the drill axis in the sensor frame and ``e1, e2`` complete it
    (:func:`orthonormal_frame`); ``noise`` and ``g*`` are independent standard Gaussian
    draws (``noise`` with std ``noise_n``); ``phi`` is drawn once from the seed. The lateral
    force rotates with the spindle (a runout), the torque about the axis follows the thrust.

    Parameters
    ----------
    result : SimulationResult
        The simulated thrust along the path (its ``depth_mm``, ``force_n`` and
        ``drill.feed_mm_s``, ``drill.spindle_rpm``).
    rate_hz : float
        Sensor rate (Hz).
    seed : int
        Seed of ``np.random.default_rng``; the stream is a deterministic function of it.
    noise_n : float
        Standard deviation of the Gaussian noise on each force component (N).
    vibration_n : float
        Amplitude ``A`` of the spindle-frequency sinusoid on the thrust (N).
    spindle_rpm : float or None
        Spindle speed; default ``result.drill.spindle_rpm`` (8000 rpm -> 133 Hz).
    bias_n : float or sequence of 3 floats
        Constant sensor bias: a 3-vector in the sensor frame (N), or a scalar along the axis.
    axis_sensor : sequence of 3 floats
        Drill axis in the sensor frame (normalised here).
    lateral_n : float
        Amplitude of the rotating lateral force (N).
    torque_nm : float
        Torque about the axis at the peak thrust (N m).
    include_depth : bool
        Put the tip depth into the samples; False leaves it None (the recognizer integrates).
    start_depth_mm : float or None
        Depth of the first sample (mm); default ``result.depth_mm[0]``.
    t0_s : float
        Time of the first sample (s).

    Yields
    ------
    Sample
        One per sensor period, generated in chunks of 4096 (no array of the whole run).
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InvalidParameters(f"rate_hz must be finite and > 0, got {rate_hz!r}")
    noise_n = _nonneg("noise_n", noise_n)
    vibration_n = _nonneg("vibration_n", vibration_n)
    lateral_n = _nonneg("lateral_n", lateral_n)
    torque_nm = _nonneg("torque_nm", torque_nm)
    rpm = result.drill.spindle_rpm if spindle_rpm is None else _nonneg("spindle_rpm", spindle_rpm)
    if not math.isfinite(t0_s):
        raise InvalidParameters(f"t0_s must be finite, got {t0_s!r}")
    e1, e2, n_axis = orthonormal_frame(axis_sensor)
    if isinstance(bias_n, int | float):
        bias = _nonfinite_guard("bias_n", float(bias_n)) * n_axis
    else:
        bias = np.asarray(bias_n, dtype=np.float64)
        if bias.shape != (3,) or not np.all(np.isfinite(bias)):
            raise InvalidParameters(f"bias_n must be a number or three numbers, got {bias_n!r}")
    depth_grid = np.asarray(result.depth_mm, dtype=np.float64)
    force_grid = np.asarray(result.force_n, dtype=np.float64)
    if depth_grid.ndim != 1 or depth_grid.size < 2 or depth_grid.shape != force_grid.shape:
        raise InvalidParameters("result.depth_mm and result.force_n must be 1-D of equal length")
    d0 = float(depth_grid[0]) if start_depth_mm is None else float(start_depth_mm)
    feed = result.drill.feed_mm_s
    count = tip_schedule(d0, float(depth_grid[-1]), feed_mm_s=feed, rate_hz=rate_hz)
    f_max = max(float(np.max(force_grid)), 1e-12)
    omega = 2.0 * math.pi * rpm / 60.0
    return _stream(
        np.random.default_rng(seed),
        count=count,
        rate_hz=rate_hz,
        t0_s=t0_s,
        d0=d0,
        feed=feed,
        depth_grid=depth_grid,
        force_grid=force_grid,
        frame=(e1, e2, n_axis),
        bias=bias,
        omega=omega,
        noise_n=noise_n,
        vibration_n=vibration_n,
        lateral_n=lateral_n,
        torque_per_n=torque_nm / f_max,
        torque_noise=0.1 * torque_nm,
        include_depth=include_depth,
    )


def _nonfinite_guard(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise InvalidParameters(f"{name} must be finite, got {value!r}")
    return value


def _stream(
    rng: np.random.Generator,
    *,
    count: int,
    rate_hz: float,
    t0_s: float,
    d0: float,
    feed: float,
    depth_grid: np.ndarray,
    force_grid: np.ndarray,
    frame: tuple[np.ndarray, np.ndarray, np.ndarray],
    bias: np.ndarray,
    omega: float,
    noise_n: float,
    vibration_n: float,
    lateral_n: float,
    torque_per_n: float,
    torque_noise: float,
    include_depth: bool,
) -> Iterator[Sample]:
    e1, e2, n_axis = frame
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    basis = np.stack([e1, e2, n_axis])  # (3, 3): rows are e1, e2, n in the sensor frame
    for start in range(0, count, _CHUNK):
        i = np.arange(start, min(start + _CHUNK, count))
        t_rel = i / rate_hz
        depth = d0 + feed * t_rel
        thrust = np.interp(depth, depth_grid, force_grid)
        g = rng.standard_normal((i.size, 6))
        angle = omega * t_rel + phase
        local = np.empty((i.size, 3))
        local[:, 0] = lateral_n * np.cos(angle) + noise_n * g[:, 0]
        local[:, 1] = lateral_n * np.sin(angle) + noise_n * g[:, 1]
        local[:, 2] = thrust + vibration_n * np.sin(angle) + noise_n * g[:, 2]
        force = local @ basis + bias
        torque = np.outer(torque_per_n * thrust, n_axis) + torque_noise * g[:, 3:]
        wrench = np.hstack([force, torque]).tolist()
        times = (t0_s + t_rel).tolist()
        depths = depth.tolist() if include_depth else [None] * i.size
        for t, d, w in zip(times, depths, wrench, strict=True):
            yield Sample(t, d, tuple(w))
