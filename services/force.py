"""Thrust force along a screw path (paper eqs. 1, 2, 3, 5), key parameters and thresholds (eq. 6).

Spec sections 5 and 6 of ``drilling-model.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.errors import InvalidParameters
from services.geometry import Drill, ScrewPath
from services.path import Boundaries

__all__ = [
    "KeyParameters",
    "Material",
    "SimulationResult",
    "Thresholds",
    "thresholds_from_key",
]


@dataclass(frozen=True)
class Material:
    """Per-layer material parameters (paper II.D; pig lamellar bone defaults).

    ``K_*`` is the cutting energy *per point and per simulation step* (N per point, see spec
    section 5), so its value is tied to the cloud's point density and to the step ``dx``;
    ``E_*`` the elastic modulus of eq. 3 in N/mm^2.
    """

    K_p1: float = 0.0049
    K_s: float = 0.0035
    K_p2: float = 0.0043
    E_p1: float = 0.1185
    E_p2: float = 0.3424

    def __post_init__(self) -> None:
        for name in ("K_p1", "K_s", "K_p2", "E_p1", "E_p2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InvalidParameters(f"material {name} must be finite and >= 0, got {value!r}")

    def scaled(self, factor: float) -> Material:
        return Material(*(factor * v for v in self.as_tuple()))

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        return (self.K_p1, self.K_s, self.K_p2, self.E_p1, self.E_p2)


@dataclass(frozen=True)
class KeyParameters:
    """Paper III.A: peak forces in the cortices, cancellous mean force (N), layer thicknesses (mm).

    A value that cannot be computed (its layer was not found) is None.
    """

    f_peak1: float | None
    f_peak2: float | None
    f_s: float | None
    h_p1: float | None
    h_s: float | None
    h_p2: float | None


@dataclass(frozen=True)
class Thresholds:
    """Paper eq. 6: ``f_th1 = f_s``, ``f_th2 = f_s + (f_peak1 - f_s) k1``,
    ``f_th3 = f_s + (f_peak2 - f_s) k2``, ``f_th4 = f_s`` (N)."""

    f_th1: float
    f_th2: float
    f_th3: float
    f_th4: float


def thresholds_from_key(key: KeyParameters, *, k1: float = 0.5, k2: float = 0.3) -> Thresholds | None:
    """Eq. 6 thresholds; None when a key force is missing (no cancellous layer or cortex)."""
    if not (0 < k1 < 1 and 0 < k2 < 1):
        raise InvalidParameters(f"k1 and k2 must lie in (0, 1), got k1={k1!r}, k2={k2!r}")
    if key.f_s is None or key.f_peak1 is None or key.f_peak2 is None:
        return None
    f_s = key.f_s
    return Thresholds(
        f_th1=f_s,
        f_th2=f_s + (key.f_peak1 - f_s) * k1,
        f_th3=f_s + (key.f_peak2 - f_s) * k2,
        f_th4=f_s,
    )


LAYER_AIR, LAYER_CORTICAL1, LAYER_CANCELLOUS, LAYER_CORTICAL2 = 0, 1, 2, 3
"""Codes of ``SimulationResult.tip_layer`` (air before and after the bone is 0)."""


@dataclass(frozen=True)
class SimulationResult:
    """The simulated thrust along one path (spec section 5), sampled at tip depths ``depth_mm``.

    Attributes
    ----------
    depth_mm : ndarray, shape (M,)
        Tip depths ``x_i = x_start + i dx`` along the path axis (mm, 0 at the entry).
    force_n : ndarray, shape (M,)
        Thrust ``F_t = a F_c + (1 - a) F_e`` (N), eq. 1.
    cutting_n, elastic_n : ndarray, shape (M,)
        ``F_c`` (eq. 2) and ``F_e`` (eq. 3), before weighting by ``a``.
    density_per_mm3 : ndarray, shape (M,)
        Point density ``rho`` in the drill's cylinder, bins ``(x_i - dx/2, x_i + dx/2]`` by the
        points' axial coordinate ``s`` (spec section 3).
    n_removed : ndarray, shape (M, 3)
        Summed weight of points removed in step i (their ``x*`` in ``(x_{i-1}, x_i]``), split by
        the layer each point lies in: cortical 1, cancellous, cortical 2.
    indentation_mm : ndarray, shape (M,)
        ``d_i`` of eq. 5: depth of the tip into its cortical layer capped at ``h`` (0 elsewhere).
    tip_layer : ndarray, shape (M,), int8
        Layer of the tip (LAYER_* codes).
    boundaries : Boundaries
        ``B1..B4`` (spec section 4) and which were found.
    key : KeyParameters
    thresholds : Thresholds or None
        Eq. 6 with ``k1, k2``; None when a key force is missing.
    """

    depth_mm: np.ndarray
    force_n: np.ndarray
    cutting_n: np.ndarray
    elastic_n: np.ndarray
    density_per_mm3: np.ndarray
    n_removed: np.ndarray
    indentation_mm: np.ndarray
    tip_layer: np.ndarray
    boundaries: Boundaries
    key: KeyParameters
    thresholds: Thresholds | None
    path: ScrewPath
    drill: Drill
    material: Material
    step_mm: float
    a: float
    k1: float
    k2: float
    layer_rule: Literal["point", "tip"]
    point_volume_mm3: float | None
    predicted_switch_mm: dict[str, float | None] | None = None
    warnings: tuple[str, ...] = field(default=())
