"""Thrust force along a screw path (paper eqs. 1, 2, 3, 5), key parameters and thresholds (eq. 6).

Spec sections 5, 6 and 11 of ``drilling-model.md``, in physical units: the points' weights are
bone volume fractions, the profile is the swept BV/TV and the bone cross-section removed per
mm of feed (mm^2), the material is ``K_area`` and ``E`` in N/mm^2. Nothing depends on how many
points a voxel produced, so the same bone at another voxel size gives the same force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit

from services.errors import InvalidParameters
from services.geometry import Drill, ScrewPath
from services.path import (
    BONE_BVTV,
    CORTICAL_BVTV,
    Boundaries,
    CloudIndex,
    Layer,
    NearPoints,
    SegmentationLevels,
    _pairwise_sum,
    layers_along,
    segment_layers,
)
from services.path import warm_up as path_warm_up
from services.scan import PointCloud

__all__ = [
    "KeyParameters",
    "Layer",
    "Material",
    "SimulationResult",
    "Thresholds",
    "default_step_mm",
    "key_parameters",
    "simulate",
    "thresholds_from_key",
    "warm_up",
]


@dataclass(frozen=True)
class Material:
    """Per-layer material parameters in physical units (spec section 11).

    ``K_*`` is the specific cutting energy ``K_area``: N of cutting force per mm^2 of bone
    cross-section removed per mm of feed (N/mm^2), so ``F_c = 0.5 D sin(beta/2) K_area
    A_removed`` does not depend on the voxel size or the step. ``E_*`` is the elastic modulus
    of eq. 3 (N/mm^2).

    Defaults (cortical 1 / cancellous / cortical 2): ``K_area = 1.96 / 1.40 / 1.72 N/mm^2``,
    the paper's pig lamellar bone constants (Jin et al. 2016, K = 0.0049 / 0.0035 / 0.0043 N
    per point per step, identified at 0.05 mm voxels and a 0.05 mm step) converted with
    ``K_area = K dx / v_point``; ``E_p1 = 0.1185, E_p2 = 0.3424 N/mm^2`` from the same paper.
    With a 3 mm, 118 deg twist drill (0.5 mm/s, 8000 rpm) they give about 9 N on solid
    cortex, inside the 8-11 N measured on porcine femur cortex at comparable feed and speed
    (J Healthc Eng 2020, 8817422, Table 6), and about 2 N in cancellous bone of BV/TV 0.3.
    """

    K_p1: float = 1.96
    K_s: float = 1.40
    K_p2: float = 1.72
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

    @classmethod
    def from_per_point(
        cls,
        K_p1: float,
        K_s: float,
        K_p2: float,
        E_p1: float = 0.1185,
        E_p2: float = 0.3424,
        *,
        point_volume_mm3: float,
        step_mm: float,
    ) -> Material:
        """Convert the old per-point, per-step K (N) to ``K_area = K dx / v_point`` (N/mm^2).

        For plans stored before spec section 11: their K was tied to their own cloud's
        ``v_point`` (mm^3) and step ``dx`` (mm). E is unchanged.
        """
        if not (
            math.isfinite(point_volume_mm3)
            and point_volume_mm3 > 0
            and math.isfinite(step_mm)
            and step_mm > 0
        ):
            raise InvalidParameters("point_volume_mm3 and step_mm must be finite and > 0")
        f = step_mm / point_volume_mm3
        return cls(K_p1 * f, K_s * f, K_p2 * f, E_p1, E_p2)

    def per_point(self, *, point_volume_mm3: float, step_mm: float) -> tuple[float, float, float]:
        """The per-point, per-step K (N) of ``(K_p1, K_s, K_p2)`` for a cloud and step."""
        if not (point_volume_mm3 > 0 and step_mm > 0):
            raise InvalidParameters("point_volume_mm3 and step_mm must be > 0")
        f = point_volume_mm3 / step_mm
        return (self.K_p1 * f, self.K_s * f, self.K_p2 * f)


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
    """The simulated thrust along one path (spec sections 5 and 11), at tip depths ``depth_mm``.

    Attributes
    ----------
    depth_mm : ndarray, shape (M,)
        Tip depths ``x_i = x_start + i dx`` along the path axis (mm, 0 at the entry).
    force_n : ndarray, shape (M,)
        Thrust ``F_t = a F_c + (1 - a) F_e`` (N), eq. 1.
    cutting_n, elastic_n : ndarray, shape (M,)
        ``F_c`` (eq. 2) and ``F_e`` (eq. 3) in N, before weighting by ``a``.
    bvtv : ndarray, shape (M,)
        Swept bone volume fraction in the drill's cylinder (0..1), bins ``(x_i - dx/2,
        x_i + dx/2]`` by the points' axial coordinate ``s`` (spec section 11).
    bvtv_smoothed : ndarray, shape (M,)
        ``bvtv`` after the moving median of width ``w_seg_mm`` the layers are judged on.
    n_removed : ndarray, shape (M, 3)
        Summed bone volume fraction of the points removed in step i (their ``x*`` in
        ``(x_{i-1}, x_i]``), split by the layer each point lies in: cortical 1, cancellous
        (or marrow, or trabecular bone without cortex), cortical 2. Depends on the voxel size;
        ``area_removed_mm2`` does not.
    area_removed_mm2 : ndarray, shape (M, 3)
        ``A_removed = v_point n_removed / dx``: bone cross-section removed per mm of feed
        (mm^2), per layer as ``n_removed``.
    indentation_mm : ndarray, shape (M,)
        ``d_i`` of eq. 5: depth of the tip into its cortical layer capped at ``h`` (0 elsewhere).
    tip_layer : ndarray, shape (M,), int8
        Layer of the tip (LAYER_* codes); bone without a cortex counts as cancellous.
    boundaries : Boundaries
        ``B1..B4`` (spec section 4) and which were found.
    layers : tuple of Layer
        What the path crosses, in depth order (kind, start_mm, end_mm, mean BV/TV).
    key : KeyParameters
        None for the values of a missing layer.
    thresholds : Thresholds or None
        Eq. 6 with ``k1, k2``; None when a key force is missing.
    step_mm, w_seg_mm : float
        Step and smoothing window used (mm), from the scan unless given.
    voxel_extent_mm : float or None
        The voxel's extent along the path direction ``sum_k |u_k| spacing_k`` (mm).
    point_volume_mm3 : float
        Volume one point stands for (mm^3), the cloud's or an estimate (see ``warnings``).
    warnings : tuple of str
        Plain sentences on missing or doubtful layers and on the scan.
    """

    depth_mm: np.ndarray
    force_n: np.ndarray
    cutting_n: np.ndarray
    elastic_n: np.ndarray
    bvtv: np.ndarray
    bvtv_smoothed: np.ndarray
    n_removed: np.ndarray
    area_removed_mm2: np.ndarray
    indentation_mm: np.ndarray
    tip_layer: np.ndarray
    boundaries: Boundaries
    layers: tuple[Layer, ...]
    key: KeyParameters
    thresholds: Thresholds | None
    path: ScrewPath
    drill: Drill
    material: Material
    step_mm: float
    w_seg_mm: float
    a: float
    k1: float
    k2: float
    layer_rule: Literal["point", "tip"]
    point_volume_mm3: float
    voxel_extent_mm: float | None = None
    levels: SegmentationLevels | None = None
    predicted_switch_mm: dict[str, float | None] | None = None
    warnings: tuple[str, ...] = field(default=())


def _tip_layers(depth_mm: np.ndarray, b: Boundaries, layers: tuple[Layer, ...]) -> np.ndarray:
    """LAYER_* code of the tip at each depth; a missing far boundary means bone to the end.

    Without a cortex (no B1), the tip counts as cancellous inside the layers found.
    """
    layer = np.full(depth_mm.shape, LAYER_AIR, dtype=np.int8)
    if b.B1 is None:
        for ly in layers:
            layer[(depth_mm >= ly.start_mm) & (depth_mm < ly.end_mm)] = LAYER_CANCELLOUS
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
    if force_n.dtype == np.float64 and tip_layer.dtype == np.int8 and force_n.size:
        # compiled: the same maxima, and the cancellous mean from numpy's pairwise sum
        n1, p1, n3, p3, n_s, sum_s = _key_kernel(
            np.ascontiguousarray(force_n), np.ascontiguousarray(tip_layer)
        )
        return KeyParameters(
            f_peak1=float(p1) if n1 else None,
            f_peak2=float(p3) if n3 else None,
            f_s=float(sum_s / n_s) if n_s else None,
            h_p1=None if b.B2 is None or b.B1 is None else b.B2 - b.B1,
            h_s=None if b.B3 is None or b.B2 is None else b.B3 - b.B2,
            h_p2=None if b.B4 is None or b.B3 is None else b.B4 - b.B3,
        )
    return _key_parameters_numpy(force_n, tip_layer, b)


@njit(cache=True, nogil=True, fastmath=False)
def _key_kernel(
    force_n: np.ndarray, tip_layer: np.ndarray
) -> tuple[int, float, int, float, int, float]:  # pragma: no cover - compiled (numba)
    """Count and maximum of the thrust in the first and second cortex, count and
    ``numpy.sum`` (pairwise order) in the cancellous layer."""
    buf = np.empty(force_n.size)
    n1 = n3 = n_s = 0
    p1 = p3 = 0.0
    for i in range(force_n.size):
        code = tip_layer[i]
        f = force_n[i]
        if code == _CORTICAL1:
            p1 = f if n1 == 0 else max(p1, f)
            n1 += 1
        elif code == _CORTICAL2:
            p3 = f if n3 == 0 else max(p3, f)
            n3 += 1
        elif code == _CANCELLOUS:
            buf[n_s] = f
            n_s += 1
    return n1, p1, n3, p3, n_s, (_pairwise_sum(buf, 0, n_s) if n_s else 0.0)


def _key_parameters_numpy(
    force_n: np.ndarray, tip_layer: np.ndarray, b: Boundaries
) -> KeyParameters:
    """:func:`key_parameters` in numpy (other dtypes; the compiled form's oracle)."""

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


MIN_STEP_MM = 0.05
"""Finest default step (mm); the scan's voxel extent along the path raises it (spec 11)."""
MIN_W_SEG_MM = 0.3
"""Narrowest default smoothing window (mm)."""
SMALL_DRILL_MM = 1.0
"""Below this drill diameter (mm) BV/TV over the drill's cross-section is not a bone property."""
COARSE_VOXEL_MM = 0.5
"""A scan with a voxel edge at least this long (mm) cannot resolve a thin (~1 mm) cortex."""


def voxel_extent_mm(axis: np.ndarray, spacing_mm: tuple[float, float, float]) -> float:
    """The voxel's extent along a unit direction: ``sum_k |u_k| spacing_k`` (mm)."""
    return float(np.abs(np.asarray(axis, dtype=np.float64)) @ np.asarray(spacing_mm))


def default_step_mm(path: ScrewPath, spacing_mm: tuple[float, float, float] | None) -> float:
    """Spec section 11: ``max(0.05 mm, sum_k |u_k| spacing_k)``; 0.05 mm without a spacing."""
    if spacing_mm is None:
        return MIN_STEP_MM
    return max(MIN_STEP_MM, voxel_extent_mm(path.axis, spacing_mm))


def _cloud_spacing(cloud: PointCloud) -> tuple[float, float, float] | None:
    """The cloud's voxel spacing (mm), or an isotropic one from its point volume, or None."""
    spacing = getattr(cloud, "spacing_mm", None)
    if spacing is not None:
        return (float(spacing[0]), float(spacing[1]), float(spacing[2]))
    pv = cloud.point_volume_mm3
    if pv is not None and pv > 0:
        side = float(pv) ** (1.0 / 3.0)
        return (side, side, side)
    return None


def _estimated_point_volume(rho: np.ndarray) -> float:
    """For a cloud that does not state its point volume: take its densest stretch (99th
    percentile of the point density ``rho`` along the path, per mm^3) as solid bone (mm^3)."""
    top = float(np.percentile(rho, 99)) if rho.size else 0.0
    return 1.0 / top if top > 0 else 1.0


def _layer_words(layers: tuple[Layer, ...]) -> str:
    if not layers:
        return "no bone"
    return ", ".join(f"{ly.kind} {ly.start_mm:.2f}-{ly.end_mm:.2f} mm" for ly in layers)


def _warnings(
    *,
    boundaries: Boundaries,
    layers: tuple[Layer, ...],
    smoothed: np.ndarray,
    cortical_level: float,
    step_mm: float,
    step_given: bool,
    extent: float | None,
    coarsest_mm: float | None,
    drill_mm: float,
    pv_estimated: bool,
) -> list[str]:
    out: list[str] = []
    b = boundaries
    if pv_estimated:
        out.append(
            "The point cloud does not say what volume one point stands for: its densest "
            "stretch along this path was taken as solid bone, so forces and layers are only "
            "as good as that guess."
        )
    if step_given and extent is not None and step_mm < 0.999 * extent:
        out.append(
            f"The step {step_mm:g} mm is finer than the voxel along the path ({extent:.3g} mm): "
            "the profile aliases voxel layers into spikes; leave the step unset to use the "
            "scan's."
        )
    peak = float(smoothed.max()) if smoothed.size else 0.0
    if drill_mm < SMALL_DRILL_MM:
        out.append(
            f"The drill ({drill_mm:g} mm) is not much wider than the spacing of trabeculae "
            "(about 0.5-1 mm): a single trabecula can fill its cross-section and look like "
            "cortex."
        )
    if not layers:
        if peak > 0:
            out.append(
                "The path meets no more than traces of bone: the bone volume fraction in the "
                f"drill's cross-section stays below {BONE_BVTV:g} over any stretch longer than "
                f"the smoothing window (at most {peak:.2f}); a sample smaller than the drill "
                "looks like this."
            )
        else:
            out.append("The path does not meet bone: there is no bone in the drill's path.")
        return out
    if b.B1 is None:
        out.append(
            "No cortical bone along this path: the bone volume fraction never reaches the "
            f"cortical level {cortical_level:g} (at most {peak:.2f}); the path crosses "
            f"{_layer_words(layers)}. There are no cortices, no layer boundaries B1-B4 and no "
            "peak forces, so there is no layer to stop at."
        )
        if coarsest_mm is not None and coarsest_mm >= COARSE_VOXEL_MM:
            out.append(
                f"This scan is coarse (voxels up to {coarsest_mm:.2g} mm): a cortex thinner than "
                "about two voxels is blurred below the cortical level, so a thin cortex may be "
                "there and not be seen. Do not rely on this path's layers."
            )
        return out
    if b.B2 is None and b.B4 is not None:
        out.append(
            "Only one solid plate of bone along this path (no cancellous bone or canal "
            "behind it): B2 and B3 are not defined."
        )
    elif b.B2 is not None and b.B3 is None:
        out.append(
            "Only one cortex along this path: after it the path stays in cancellous bone or a "
            "marrow canal to its end (or the far cortex is too thin or porous to reach the "
            f"cortical level {cortical_level:g}). There is no second cortex (B3, B4) to stop at."
        )
    elif b.B2 is None and b.B4 is None:
        out.append("The path ends inside the first cortex: lengthen it to reach what lies behind.")
    if b.B3 is not None and b.B4 is None:
        out.append(
            "The path ends inside the second cortex: its far surface (B4) is not reached, "
            "so the margin to it is unknown; lengthen the path."
        )
    for ly in layers:
        if ly.kind == "cortical" and extent is not None and ly.thickness_mm < 2 * extent:
            out.append(
                f"The cortex at {ly.start_mm:.2f}-{ly.end_mm:.2f} mm is {ly.thickness_mm:.2f} mm "
                f"thick, less than two voxels along the path ({extent:.2f} mm each): the scan is "
                "too coarse to place its boundaries reliably."
            )
        if ly.kind == "cortical" and ly.bvtv < cortical_level:
            out.append(
                f"The cortex at {ly.start_mm:.2f}-{ly.end_mm:.2f} mm is porous (mean bone "
                f"volume fraction {ly.bvtv:.2f}, below {cortical_level:g}): doubtful as cortex."
            )
    return out


@njit(cache=True, nogil=True, fastmath=False)
def _removed_kernel(
    s: np.ndarray,
    r: np.ndarray,
    weights: np.ndarray,
    cot_half: np.float32,
    x_start: np.float32,
    inv_step: np.float32,
    m: int,
    first_layer: int,
    b2: np.float32,
    b3: np.float32,
    flat: np.ndarray,
    squared: bool,
) -> None:  # pragma: no cover - compiled (numba)
    """``flat[3 (k + 1) + layer] += weight`` per point, k its step (float32 arithmetic), the
    sums in point order. ``squared``: ``r`` holds ``r^2`` (its root is taken here, SIMD).

    Block by block: the slots of a block first, in a loop without branches (SIMD), then the
    sums (a plain scatter: the slots of neighbouring points differ, r differs, so keeping
    the last slot in a register, as the profile does, mispredicts more than it saves)."""
    weighted = weights.size > 0
    top = np.float32(m)
    slot = np.empty(min(s.size, _BLOCK), dtype=np.uint32)  # >= 0: no wraparound checks
    for lo in range(0, s.size, _BLOCK):
        hi = min(lo + _BLOCK, s.size)
        for i in range(lo, hi):
            x = np.sqrt(r[i]) if squared else r[i]
            x = x * cot_half
            x = x + s[i]
            x = x - x_start
            x = x * inv_step
            x = x - np.float32(1e-4)  # in steps: a point on a step boundary is in that step
            x = np.ceil(x)
            x = max(x, np.float32(-1.0))
            x = min(x, top)
            layer = first_layer
            if first_layer == 0:
                layer += int(s[i] >= b2) + int(s[i] >= b3)
            slot[i - lo] = np.uint32(3 * (np.int32(x) + 1) + layer)
        for i in range(lo, hi):
            flat[slot[i - lo]] += np.float64(weights[i]) if weighted else 1.0


_BLOCK = 2048  # points per block of slots (8 kB of them: in the L1 cache)


def _removed_per_step(
    near: NearPoints,
    boundaries: Boundaries,
    *,
    x_start_mm: float,
    step_mm: float,
    m: int,
    half_angle_rad: float,
) -> np.ndarray:
    """Summed weights removed in each step, by the layer each point lies in, shape (m, 3).

    Removed in step i: the cone's surface at radius r trails the tip by r / tan(beta/2).
    A point's step index + 1 lies in [0, m + 1]: slot 0 holds points removed before the
    first step and slot m + 1 those after the last; both are dropped. The step arithmetic
    is float32, one compiled pass over the points (``_removed_kernel``).
    """
    return _removed_counts(
        near.s_mm,
        near.r_mm,
        near.weights,
        boundaries,
        squared=False,
        x_start_mm=x_start_mm,
        step_mm=step_mm,
        m=m,
        half_angle_rad=half_angle_rad,
    )


def _removed_counts(
    s_mm: np.ndarray,
    r_mm: np.ndarray,
    weights: np.ndarray | None,
    boundaries: Boundaries,
    *,
    squared: bool,
    x_start_mm: float,
    step_mm: float,
    m: int,
    half_angle_rad: float,
) -> np.ndarray:
    """:func:`_removed_per_step` of points given by ``s``, ``r`` (``r^2`` if ``squared``)."""
    flat = np.zeros(3 * (m + 2), dtype=np.float64)
    inf = np.float32(np.inf)
    if boundaries.B1 is None:  # no cortex: every removed point is cancellous bone (or marrow)
        first, b2, b3 = 1, inf, inf
    else:  # 0 cortical 1, 1 cancellous, 2 cortical 2: how many of B2, B3 lie at or before s
        first = 0
        b2 = inf if boundaries.B2 is None else np.float32(boundaries.B2)
        b3 = inf if boundaries.B3 is None else np.float32(boundaries.B3)
    w = _NO_WEIGHTS32 if weights is None else np.asarray(weights)
    if w.dtype != np.float32 and w.dtype != np.float64:
        w = w.astype(np.float64)
    _removed_kernel(
        np.ascontiguousarray(s_mm, dtype=np.float32),
        np.ascontiguousarray(r_mm, dtype=np.float32),
        w,
        np.float32(1.0 / math.tan(half_angle_rad)),
        np.float32(x_start_mm),
        np.float32(1.0 / step_mm),
        m,
        first,
        b2,
        b3,
        flat,
        squared,
    )
    return flat[3 : 3 * (m + 1)].reshape(m, 3)


_NO_WEIGHTS32 = np.zeros(0, dtype=np.float32)


def _force_numpy(
    depth: np.ndarray,
    tip_layer: np.ndarray,
    cutting: np.ndarray,
    boundaries: Boundaries,
    material: Material,
    h: float,
    half: float,
    a: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Indentation, elastic force and thrust (eqs. 1, 3, 5) in numpy: ``_force_kernel``'s
    oracle in the tests."""
    m = depth.size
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
    return indentation, elastic, force


@njit(cache=True, nogil=True, fastmath=False)
def _force_kernel(
    depth: np.ndarray,
    tip_layer: np.ndarray,
    cutting: np.ndarray,
    has_b1: bool,
    b1: float,
    has_b3: bool,
    b3: float,
    e_p1: float,
    e_p2: float,
    h: float,
    tan_half: float,
    a: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled (numba)
    """:func:`_force_numpy` in one pass, the same operations in the same order: in a
    cortex (``tip_layer`` 1 from ``b1``, 3 from ``b3``) ``d = min(x - start, h)`` and
    ``((pi / 2) E) d^2 tan(beta / 2)``, else 0; ``a F_c + (1 - a) F_e``."""
    m = depth.size
    indentation = np.zeros(m)
    elastic = np.empty(m)
    force = np.empty(m)
    c = math.pi / 2
    b = 1 - a
    for i in range(m):
        e_mod = 0.0
        code = tip_layer[i]
        if code == _CORTICAL1 and has_b1:
            indentation[i] = min(depth[i] - b1, h)
            e_mod = e_p1
        elif code == _CORTICAL2 and has_b3:
            indentation[i] = min(depth[i] - b3, h)
            e_mod = e_p2
        d = indentation[i]
        elastic[i] = c * e_mod * (d * d) * tan_half
        force[i] = a * cutting[i] + b * elastic[i]
    return indentation, elastic, force


_CORTICAL1 = LAYER_CORTICAL1
_CORTICAL2 = LAYER_CORTICAL2
_CANCELLOUS = LAYER_CANCELLOUS


def simulate(
    index: CloudIndex,
    path: ScrewPath,
    *,
    drill: Drill | None = None,
    material: Material | None = None,
    step_mm: float | None = None,
    a: float = 0.5,
    layer_rule: Literal["point", "tip"] = "point",
    k1: float = 0.5,
    k2: float = 0.3,
    x_start_mm: float = -1.0,
    overrun_mm: float = 2.0,
    w_seg_mm: float | None = None,
    levels: SegmentationLevels | None = None,
    point_volume_mm3: float | None = None,
    spacing_mm: tuple[float, float, float] | None = None,
) -> SimulationResult:
    """Simulate the thrust force along ``path`` (paper eqs. 1, 2, 3, 5; spec sections 5, 11).

    Parameters
    ----------
    index : CloudIndex
        The scan's point cloud (weights = bone volume fractions), indexed once.
    path : ScrewPath
        Entry and target in the image frame (mm).
    drill : Drill, optional
        Diameter ``D``, vertex angle ``beta``, feed.
    material : Material, optional
        ``K_area`` (N/mm^2) and ``E`` (N/mm^2) per layer; :class:`Material` defaults.
    step_mm : float, optional
        Simulation step ``dx`` (mm). None: from the scan, ``max(0.05, sum_k |u_k|
        spacing_k)``. A step finer than the voxel along the path aliases voxel layers into
        spikes; the result then carries a warning.
    a : float
        Ratio of eq. 1, in (0, 1).
    layer_rule : {"point", "tip"}
        Which layer's K a removed point uses: the layer the point lies in (default), or the
        layer of the tip at ``x_i`` (the paper's rule).
    k1, k2 : float
        Ratios of eq. 6.
    x_start_mm, overrun_mm : float
        Depth range: from ``x_start_mm`` to the path's end plus ``overrun_mm`` (mm).
    w_seg_mm : float, optional
        Segmentation window (mm). None: ``max(0.3, 2 x`` the voxel extent along the path``)``.
    levels : SegmentationLevels, optional
        BV/TV levels of the segmentation (cortical level default 0.6).
    point_volume_mm3 : float, optional
        Volume one point stands for (mm^3); defaults to the cloud's, else estimated from the
        point spacing (with a warning).
    spacing_mm : (float, float, float), optional
        Voxel spacing for the defaults; defaults to the cloud's.

    Returns
    -------
    SimulationResult
        ``F_t,i = a F_c,i + (1 - a) F_e,i`` with
        ``F_c,i = 0.5 D sin(beta/2) sum_layers K_area,layer A_removed,layer,i`` (eq. 2 in
        physical units) and ``F_e,i = (pi/2) E d_i^2 tan(beta/2)`` (eqs. 3 and 5) in the
        cortical layers.
    """
    drill = drill or Drill()
    material = material or Material()
    if not (math.isfinite(a) and 0 < a < 1):
        raise InvalidParameters(f"a must lie in (0, 1), got {a!r}")
    if layer_rule not in ("point", "tip"):
        raise InvalidParameters(f"layer_rule must be 'point' or 'tip', got {layer_rule!r}")
    if not (math.isfinite(x_start_mm) and math.isfinite(overrun_mm) and overrun_mm >= 0):
        raise InvalidParameters("x_start_mm must be finite and overrun_mm >= 0")
    if point_volume_mm3 is not None and not (
        math.isfinite(point_volume_mm3) and point_volume_mm3 > 0
    ):
        raise InvalidParameters(f"point_volume_mm3 must be > 0, got {point_volume_mm3!r}")
    spacing = spacing_mm if spacing_mm is not None else _cloud_spacing(index.cloud)
    # default_step_mm(path, spacing) from the extent computed once, here
    extent = voxel_extent_mm(path.axis, spacing) if spacing is not None else None
    step_given = step_mm is not None
    if step_mm is None:
        step_mm = MIN_STEP_MM if extent is None else max(MIN_STEP_MM, extent)
    if not (math.isfinite(step_mm) and 0 < step_mm <= 5.0):
        raise InvalidParameters(f"step_mm must lie in (0, 5] mm, got {step_mm!r}")
    if w_seg_mm is None:
        w_seg_mm = max(MIN_W_SEG_MM, 2 * extent) if extent is not None else MIN_W_SEG_MM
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
    # one pass over the points read: the points inside and their density profile
    kept = index.cylinder_pass(
        path,
        radius_mm=radius,
        s_range_mm=(x_start_mm - h - step_mm, float(depth[-1])),
        depth_mm=depth,
        step_mm=step_mm,
    )
    rho = kept.density
    assert rho is not None
    pv = point_volume_mm3 if point_volume_mm3 is not None else index.cloud.point_volume_mm3
    pv_estimated = pv is None
    if pv is None:
        pv = _estimated_point_volume(rho)
    pv = float(pv)
    bvtv = rho * pv  # bvtv_profile: v_point * weight per mm^3
    boundaries, smooth, used = segment_layers(depth, bvtv, w_seg_mm=w_seg_mm, levels=levels)
    layers = layers_along(depth, smooth, boundaries, w_seg_mm=w_seg_mm)
    tip_layer = _tip_layers(depth, boundaries, layers)

    n_removed = _removed_counts(
        kept.s_mm,
        kept.r2_mm2,
        kept.weights,
        boundaries,
        squared=True,
        x_start_mm=x_start_mm,
        step_mm=step_mm,
        m=m,
        half_angle_rad=half,
    )
    area = n_removed * (pv / step_mm)

    cut_coef = 0.5 * drill.diameter_mm * math.sin(half)
    if layer_rule == "point":
        k_vec = np.array([material.K_p1, material.K_s, material.K_p2])
        cutting = cut_coef * (area @ k_vec)
    else:
        k_tip = np.array([0.0, material.K_p1, material.K_s, material.K_p2])[tip_layer]
        cutting = cut_coef * area.sum(axis=1) * k_tip

    b1, b3 = boundaries.B1, boundaries.B3
    indentation, elastic, force = _force_kernel(
        depth,
        tip_layer,
        np.ascontiguousarray(cutting, dtype=np.float64),
        b1 is not None,
        0.0 if b1 is None else float(b1),
        b3 is not None,
        0.0 if b3 is None else float(b3),
        float(material.E_p1),
        float(material.E_p2),
        float(h),
        math.tan(half),
        float(a),
    )

    key = key_parameters(depth, force, tip_layer, boundaries)
    cortical_level = used.cortical if used.cortical is not None else CORTICAL_BVTV
    warnings = _warnings(
        boundaries=boundaries,
        layers=layers,
        smoothed=smooth,
        cortical_level=cortical_level,
        step_mm=step_mm,
        step_given=step_given,
        extent=extent,
        coarsest_mm=max(spacing) if spacing is not None else None,
        drill_mm=drill.diameter_mm,
        pv_estimated=pv_estimated,
    )
    return SimulationResult(
        depth_mm=depth,
        force_n=force,
        cutting_n=cutting,
        elastic_n=elastic,
        bvtv=bvtv,
        bvtv_smoothed=smooth,
        n_removed=n_removed,
        area_removed_mm2=area,
        indentation_mm=indentation,
        tip_layer=tip_layer,
        boundaries=boundaries,
        layers=layers,
        key=key,
        thresholds=thresholds_from_key(key, k1=k1, k2=k2),
        path=path,
        drill=drill,
        material=material,
        step_mm=float(step_mm),
        w_seg_mm=float(w_seg_mm),
        a=a,
        k1=k1,
        k2=k2,
        layer_rule=layer_rule,
        point_volume_mm3=pv,
        voxel_extent_mm=extent,
        levels=used,
        warnings=tuple(warnings),
    )


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) every kernel a simulation runs: the
    cylinder query's and the density profile's (:func:`services.path.warm_up`), the
    removal histogram's and the prediction's (:func:`services.prediction.warm_up`). Call
    once at start-up (and in each pool worker) so that no request pays the compilation."""
    from services.prediction import warm_up as prediction_warm_up  # it imports this module

    path_warm_up()
    prediction_warm_up()
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 4, size=(500, 3)).astype(np.float32)
    for weights in (None, rng.uniform(0, 1, size=500).astype(np.float32)):
        index = CloudIndex(PointCloud(pts, weights=weights, point_volume_mm3=0.001), cell_mm=0.4)
        simulate(index, ScrewPath((2.0, 2.0, 0.0), (2.0, 2.0, 4.0)))
