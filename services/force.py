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
from services.path import (
    Boundaries,
    CloudIndex,
    SegmentationLevels,
    density_profile,
    segment_layers,
)

__all__ = [
    "KeyParameters",
    "Material",
    "SimulationResult",
    "Thresholds",
    "key_parameters",
    "material_from_k_area",
    "simulate",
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

    def k_area(self, *, point_volume_mm3: float, step_mm: float) -> dict[str, float]:
        """Resolution-independent cutting energies ``K_area = K dx / v_point`` (N/mm^2).

        ``F_c = 0.5 A_removed K_area D sin(beta/2)`` with ``A_removed = v_point N / dx`` the
        bone cross-section removed per unit feed (spec section 5).
        """
        f = step_mm / point_volume_mm3
        return {"K_p1": self.K_p1 * f, "K_s": self.K_s * f, "K_p2": self.K_p2 * f}


def material_from_k_area(
    k_area: dict[str, float],
    *,
    point_volume_mm3: float,
    step_mm: float,
    E_p1: float = Material.E_p1,
    E_p2: float = Material.E_p2,
) -> Material:
    """The per-point, per-step ``Material`` for a cloud and step, from ``K_area`` (N/mm^2)."""
    if not (point_volume_mm3 > 0 and step_mm > 0):
        raise InvalidParameters("point_volume_mm3 and step_mm must be > 0")
    f = point_volume_mm3 / step_mm
    return Material(
        K_p1=k_area["K_p1"] * f,
        K_s=k_area["K_s"] * f,
        K_p2=k_area["K_p2"] * f,
        E_p1=E_p1,
        E_p2=E_p2,
    )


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


def thresholds_from_key(
    key: KeyParameters, *, k1: float = 0.5, k2: float = 0.3
) -> Thresholds | None:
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


def _tip_layers(depth_mm: np.ndarray, b: Boundaries) -> np.ndarray:
    """LAYER_* code of the tip at each depth; a missing far boundary means bone to the end."""
    layer = np.full(depth_mm.shape, LAYER_AIR, dtype=np.int8)
    if b.B1 is None:
        return layer
    inf = np.inf
    b2 = b.B2 if b.B2 is not None else (b.B4 if b.B4 is not None else inf)
    if b.B2 is None:
        layer[(depth_mm >= b.B1) & (depth_mm < b2)] = LAYER_CORTICAL1
        return layer
    b3 = b.B3 if b.B3 is not None else inf
    b4 = b.B4 if b.B4 is not None else inf
    layer[(depth_mm >= b.B1) & (depth_mm < b.B2)] = LAYER_CORTICAL1
    layer[(depth_mm >= b.B2) & (depth_mm < b3)] = LAYER_CANCELLOUS
    layer[(depth_mm >= b3) & (depth_mm < b4)] = LAYER_CORTICAL2
    return layer


def key_parameters(
    depth_mm: np.ndarray, force_n: np.ndarray, tip_layer: np.ndarray, b: Boundaries
) -> KeyParameters:
    """Paper III.A key parameters from a thrust curve and its tip layers (spec section 6)."""

    def _max(code: int) -> float | None:
        sel = tip_layer == code
        return float(force_n[sel].max()) if sel.any() else None

    canc = tip_layer == LAYER_CANCELLOUS
    f_s = float(force_n[canc].mean()) if canc.any() else None

    def _diff(hi: float | None, lo: float | None) -> float | None:
        return None if hi is None or lo is None else hi - lo

    return KeyParameters(
        f_peak1=_max(LAYER_CORTICAL1),
        f_peak2=_max(LAYER_CORTICAL2),
        f_s=f_s,
        h_p1=_diff(b.B2, b.B1),
        h_s=_diff(b.B3, b.B2),
        h_p2=_diff(b.B4, b.B3),
    )


def simulate(
    index: CloudIndex,
    path: ScrewPath,
    *,
    drill: Drill | None = None,
    material: Material | None = None,
    step_mm: float = 0.05,
    a: float = 0.5,
    layer_rule: Literal["point", "tip"] = "point",
    k1: float = 0.5,
    k2: float = 0.3,
    x_start_mm: float = -1.0,
    overrun_mm: float = 2.0,
    w_seg_mm: float = 0.3,
    levels: SegmentationLevels | None = None,
    point_volume_mm3: float | None = None,
) -> SimulationResult:
    """Simulate the thrust force along ``path`` (paper eqs. 1, 2, 3, 5; spec section 5).

    Parameters
    ----------
    index : CloudIndex
        The scan's point cloud, indexed once.
    path : ScrewPath
        Entry and target in the image frame (mm).
    drill : Drill, optional
        Diameter ``D``, vertex angle ``beta``, feed.
    material : Material, optional
        ``K`` (N per point per step) and ``E`` per layer; the paper's values by default.
    step_mm : float
        Simulation step ``dx`` (mm). A step finer than the point spacing aliases the voxel
        layers into spikes of the density profile; the result then carries a warning.
    a : float
        Ratio of eq. 1, in (0, 1).
    layer_rule : {"point", "tip"}
        Which layer's K a removed point uses: the layer the point lies in (default), or the
        layer of the tip at ``x_i`` (the paper's rule).
    k1, k2 : float
        Ratios of eq. 6.
    x_start_mm, overrun_mm : float
        Depth range: from ``x_start_mm`` to the path's end plus ``overrun_mm``.
    w_seg_mm, levels
        Segmentation options (spec section 4).
    point_volume_mm3 : float, optional
        Volume one point stands for; defaults to the cloud's.

    Returns
    -------
    SimulationResult
        ``F_t,i = a F_c,i + (1 - a) F_e,i`` with
        ``F_c,i = 0.5 D sin(beta/2) sum_layers K_layer N_layer,i`` (eq. 2) and
        ``F_e,i = (pi/2) E d_i^2 tan(beta/2)`` (eqs. 3 and 5) in the cortical layers.
    """
    drill = drill or Drill()
    material = material or Material()
    if not (math.isfinite(step_mm) and 0 < step_mm <= 1.0):
        raise InvalidParameters(f"step_mm must lie in (0, 1] mm, got {step_mm!r}")
    if not (math.isfinite(a) and 0 < a < 1):
        raise InvalidParameters(f"a must lie in (0, 1), got {a!r}")
    if layer_rule not in ("point", "tip"):
        raise InvalidParameters(f"layer_rule must be 'point' or 'tip', got {layer_rule!r}")
    if not (math.isfinite(x_start_mm) and math.isfinite(overrun_mm) and overrun_mm >= 0):
        raise InvalidParameters("x_start_mm must be finite and overrun_mm >= 0")
    x_end = path.length_mm + overrun_mm
    if x_end <= x_start_mm:
        raise InvalidParameters("x_start_mm must lie before the path's end plus overrun")
    m = int(math.floor((x_end - x_start_mm) / step_mm + 1e-9)) + 1
    if m > 200_000:
        raise InvalidParameters(f"{m} simulation steps: raise step_mm or shorten the path")
    depth = x_start_mm + step_mm * np.arange(m)

    radius = drill.radius_mm
    half = drill.half_angle_rad
    h = drill.tip_height_mm
    near = index.points_in_cylinder(
        path, radius_mm=radius, s_range_mm=(x_start_mm - h - step_mm, float(depth[-1]))
    )
    rho = density_profile(near, depth, radius_mm=radius, step_mm=step_mm)
    boundaries, _, _ = segment_layers(depth, rho, w_seg_mm=w_seg_mm, levels=levels)
    tip_layer = _tip_layers(depth, boundaries)

    # Removed in step i: the cone's surface at radius r trails the tip by r / tan(beta/2).
    # step index + 1 in [0, m + 1]: slot 0 holds points removed before the first step and
    # slot m + 1 those after the last; both are dropped below.
    inv = np.float32(1.0 / step_mm)
    x_star = near.r_mm * np.float32(1.0 / math.tan(half))
    x_star += near.s_mm
    x_star -= np.float32(x_start_mm)
    x_star *= inv
    x_star -= np.float32(1e-4)  # in steps: a point on a step boundary belongs to that step
    slot = np.clip(np.ceil(x_star), -1, m).astype(np.int64) + 1
    b2 = boundaries.B2 if boundaries.B2 is not None else np.inf
    b3 = boundaries.B3 if boundaries.B3 is not None else np.inf
    # 0 cortical 1, 1 cancellous, 2 cortical 2: how many of B2, B3 lie at or before s
    point_layer = (near.s_mm >= b2).view(np.int8) + (near.s_mm >= b3).view(np.int8)
    slot *= 3
    slot += point_layer
    flat = np.bincount(slot, weights=near.weights, minlength=3 * (m + 2))[3 : 3 * (m + 1)]
    n_removed = flat.reshape(m, 3).astype(np.float64)

    cut_coef = 0.5 * drill.diameter_mm * math.sin(half)
    if layer_rule == "point":
        k_vec = np.array([material.K_p1, material.K_s, material.K_p2])
        cutting = cut_coef * (n_removed @ k_vec)
    else:
        k_tip = np.array([0.0, material.K_p1, material.K_s, material.K_p2])[tip_layer]
        cutting = cut_coef * n_removed.sum(axis=1) * k_tip

    indentation = np.zeros(m)
    e_mod = np.zeros(m)
    for code, start, e_val in (
        (LAYER_CORTICAL1, boundaries.B1, material.E_p1),
        (LAYER_CORTICAL2, boundaries.B3, material.E_p2),
    ):
        sel = tip_layer == code
        if start is not None and sel.any():
            indentation[sel] = np.minimum(depth[sel] - start, h)
            e_mod[sel] = e_val
    elastic = (math.pi / 2) * e_mod * indentation**2 * math.tan(half)
    force = a * cutting + (1 - a) * elastic

    key = key_parameters(depth, force, tip_layer, boundaries)
    pv = point_volume_mm3 if point_volume_mm3 is not None else index.cloud.point_volume_mm3
    warnings: list[str] = []
    if pv is not None and step_mm < 0.999 * pv ** (1 / 3):
        warnings.append(
            f"step {step_mm:g} mm is finer than the point spacing {pv ** (1 / 3):.3g} mm: "
            "the density profile aliases voxel layers into spikes"
        )
    if len(boundaries.found) < 4:
        missing = [n for n in ("B1", "B2", "B3", "B4") if n not in boundaries.found]
        warnings.append("boundaries not found along the path: " + ", ".join(missing))
    return SimulationResult(
        depth_mm=depth,
        force_n=force,
        cutting_n=cutting,
        elastic_n=elastic,
        density_per_mm3=rho,
        n_removed=n_removed,
        indentation_mm=indentation,
        tip_layer=tip_layer,
        boundaries=boundaries,
        key=key,
        thresholds=thresholds_from_key(key, k1=k1, k2=k2),
        path=path,
        drill=drill,
        material=material,
        step_mm=step_mm,
        a=a,
        k1=k1,
        k2=k2,
        layer_rule=layer_rule,
        point_volume_mm3=pv,
        warnings=tuple(warnings),
    )
