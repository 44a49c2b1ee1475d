"""The drill and the screw path (spec section 1): small frozen value types shared by the core."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from services.errors import InvalidParameters, InvalidPath

__all__ = ["MAX_COORD_MM", "Drill", "ScrewPath", "as_xyz", "orthonormal_frame"]

MAX_COORD_MM = 1e6
"""Largest coordinate accepted for a path point (1 km): beyond it lengths lose their meaning."""


def as_xyz(v: object) -> tuple[float, float, float]:
    """Three finite-or-not floats ``(x, y, z)`` from any 3-sequence or array."""
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise InvalidPath(f"expected three numbers [x, y, z], got {a.size}")
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class Drill:
    """A twist drill. Tip height ``h = (D/2) / tan(beta/2)`` (0.901 mm for the defaults)."""

    diameter_mm: float = 3.0
    vertex_angle_deg: float = 118.0
    feed_mm_s: float = 0.5
    spindle_rpm: float = 8000.0

    def __post_init__(self) -> None:
        for name in ("diameter_mm", "feed_mm_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InvalidPath(f"drill {name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.vertex_angle_deg) and 0 < self.vertex_angle_deg < 180):
            raise InvalidPath(
                f"drill vertex_angle_deg must lie in (0, 180), got {self.vertex_angle_deg!r}"
            )
        if not (math.isfinite(self.spindle_rpm) and self.spindle_rpm >= 0):
            raise InvalidPath(f"drill spindle_rpm must be >= 0, got {self.spindle_rpm!r}")

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0

    @property
    def half_angle_rad(self) -> float:
        return math.radians(self.vertex_angle_deg) / 2.0

    @property
    def tip_height_mm(self) -> float:
        return self.radius_mm / math.tan(self.half_angle_rad)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class ScrewPath:
    """Entry ``E`` and target ``T`` in the image frame (mm). Depth 0 is at E, along ``u``."""

    entry_mm: tuple[float, float, float]
    target_mm: tuple[float, float, float]

    def __post_init__(self) -> None:
        e = np.asarray(self.entry_mm, dtype=float)
        t = np.asarray(self.target_mm, dtype=float)
        if e.shape != (3,) or t.shape != (3,):
            raise InvalidPath("entry_mm and target_mm must each be three numbers [x, y, z]")
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(t))):
            raise InvalidPath("entry_mm and target_mm must be finite (no NaN or inf)")
        if np.max(np.abs(np.r_[e, t])) > MAX_COORD_MM:
            raise InvalidPath(
                f"entry_mm and target_mm must lie within +-{MAX_COORD_MM:g} mm of the image origin"
            )
        if float(np.linalg.norm(t - e)) < 1e-6:
            raise InvalidPath("entry_mm and target_mm coincide: the path has no direction")
        object.__setattr__(self, "entry_mm", tuple(float(v) for v in e))
        object.__setattr__(self, "target_mm", tuple(float(v) for v in t))

    # Computed once a path (a simulation reads them ~10 times; the norm was ~5 us each) and
    # read-only, since every caller shares them.

    @cached_property
    def entry(self) -> np.ndarray:
        return _read_only(np.asarray(self.entry_mm, dtype=np.float64))

    @cached_property
    def target(self) -> np.ndarray:
        return _read_only(np.asarray(self.target_mm, dtype=np.float64))

    @cached_property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.target - self.entry))

    @cached_property
    def axis(self) -> np.ndarray:
        """Unit vector ``u = (T - E) / |T - E|``."""
        return _read_only((self.target - self.entry) / self.length_mm)

    def point_at(self, depth_mm: float) -> np.ndarray:
        """The tip position in the image frame at ``depth_mm``."""
        return self.entry + depth_mm * self.axis


def _unit(axis: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(axis, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InvalidParameters(f"{name} must be three finite numbers (x, y, z), got {axis!r}")
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise InvalidParameters(f"{name} must not be the zero vector")
    return v / n


def orthonormal_frame(
    axis_sensor: Sequence[float] | np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors ``(e1, e2, n)``: ``n`` along ``axis_sensor``, ``e1, e2`` orthogonal to it.

    Returns
    -------
    e1, e2, n : ndarray, shape (3,)
        A right-handed orthonormal frame in the sensor frame.
    """
    n = _unit(axis_sensor, "axis_sensor")
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return e1, e2, n
