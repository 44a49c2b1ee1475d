"""A synthetic lamellar bone (like the paper's pig lamellar bone) with a known truth.

Two cortical plates around a trabecular core, optionally tilted and curved, rendered as a
Micro-CT-like volume with partial-volume blur and noise. The bone is defined by a continuous
geometry (layer surfaces plus smooth random fields on a fixed physical grid), so the same
``seed`` gives the same bone at any voxel size: only the sampling changes. That is what lets
the resolution-independence test of spec section 5 compare two voxel sizes honestly.

Layer surfaces: with the plate normal ``n`` and the centre ``c`` of the near surface, the
signed coordinate across the plates is

    g(p) = n . (p - c) - (kappa / 2) |q|^2,   q = (p - c) - (n . (p - c)) n

and the surfaces are ``g = 0`` (near surface, B1), ``g = t1`` (B2), ``g = t1 + ts`` (B3) and
``g = t1 + ts + t2`` (far surface, B4): thicknesses are measured along the normal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage, optimize

from services.errors import InvalidParameters
from services.geometry import ScrewPath, as_xyz
from services.scan import Volume

__all__ = ["Phantom", "PhantomSpec", "PhantomTruth", "make_phantom"]

_FIELD_MM = 0.1  # physical grid of the random fields: fixed, so the bone does not depend on voxels
_BONE, _MARROW, _AIR = 1000.0, 120.0, 0.0  # intensities (raw units) before blur and noise


@dataclass(frozen=True)
class PhantomSpec:
    """Generator options (all lengths in mm).

    Defaults give a 8 x 8 mm plate, 1.5 / 4.0 / 1.5 mm thick, at 0.05 mm voxels.
    """

    seed: int = 0
    cortical1_mm: float = 1.5
    cancellous_mm: float = 4.0
    cortical2_mm: float = 1.5
    bv_tv: float = 0.25
    trabecular_spacing_mm: float = 0.7
    cortical_porosity: float = 0.04
    voxel_mm: float = 0.05
    lateral_mm: float = 8.0
    margin_mm: float = 1.5
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    curvature_per_mm: float = 0.0
    blur_voxels: float = 0.6
    noise: float = 0.03

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "seed" and not math.isfinite(value):
                raise InvalidParameters(f"phantom {f.name} must be finite, got {value!r}")
        positive = ("cortical1_mm", "cancellous_mm", "cortical2_mm", "voxel_mm", "lateral_mm")
        for name in positive:
            if getattr(self, name) <= 0:
                raise InvalidParameters(f"phantom {name} must be > 0, got {getattr(self, name)!r}")
        if not 0.05 <= self.bv_tv <= 0.6:
            raise InvalidParameters(f"phantom bv_tv must lie in [0.05, 0.6], got {self.bv_tv!r}")
        if not 0 <= self.cortical_porosity < 0.5:
            raise InvalidParameters("phantom cortical_porosity must lie in [0, 0.5)")
        if not 0 <= self.tilt_deg <= 45:
            raise InvalidParameters(f"phantom tilt_deg must lie in [0, 45], got {self.tilt_deg!r}")
        if abs(self.curvature_per_mm) > 0.05:
            raise InvalidParameters("phantom curvature_per_mm must lie in [-0.05, 0.05]")
        if self.margin_mm < 0 or self.blur_voxels < 0 or self.noise < 0:
            raise InvalidParameters("phantom margin_mm, blur_voxels and noise must be >= 0")
        if self.trabecular_spacing_mm < 4 * _FIELD_MM:
            raise InvalidParameters("phantom trabecular_spacing_mm must be >= 0.4")
        n_vox = self.shape_zyx()
        if int(np.prod(n_vox)) > 400_000_000:
            raise InvalidParameters(
                f"phantom of {n_vox} voxels is too large; raise voxel_mm or lower lateral_mm"
            )

    @property
    def total_mm(self) -> float:
        return self.cortical1_mm + self.cancellous_mm + self.cortical2_mm

    def extent_mm(self) -> tuple[float, float, float]:
        """Size of the volume ``(x, y, z)``: the plates plus their tilt, sag and the margins."""
        tilt = math.radians(self.tilt_deg)
        half_diag = self.lateral_mm / math.sqrt(2.0)
        sag = abs(self.curvature_per_mm) * half_diag**2 / 2.0
        z = self.total_mm / math.cos(tilt) + 2 * half_diag * math.tan(tilt) + sag
        return (self.lateral_mm, self.lateral_mm, z + 2 * self.margin_mm)

    def shape_zyx(self) -> tuple[int, int, int]:
        ex, ey, ez = self.extent_mm()
        return tuple(max(1, round(e / self.voxel_mm)) for e in (ez, ey, ex))  # type: ignore[return-value]


@dataclass(frozen=True)
class PhantomTruth:
    """The layer surfaces of a phantom, from which any path's true boundary depths follow."""

    normal: tuple[float, float, float]
    centre_mm: tuple[float, float, float]
    curvature_per_mm: float
    offsets_mm: tuple[float, float, float, float]
    """``g`` of the surfaces B1, B2, B3, B4 (0, t1, t1 + ts, t1 + ts + t2)."""

    def g(self, p_mm: np.ndarray) -> np.ndarray:
        """Signed coordinate across the plates (mm) of points ``p_mm`` (..., 3)."""
        n = np.asarray(self.normal)
        d = np.asarray(p_mm, dtype=np.float64) - np.asarray(self.centre_mm)
        along = d @ n
        q = d - along[..., None] * n
        return along - 0.5 * self.curvature_per_mm * np.sum(q * q, axis=-1)

    def boundary_depths(
        self, path: ScrewPath, *, depth_range_mm: tuple[float, float] | None = None
    ) -> dict[str, float | None]:
        """True depths of ``B1..B4`` along ``path`` (first crossing of each surface).

        Parameters
        ----------
        path : ScrewPath
        depth_range_mm : (float, float), optional
            Depths searched; default ``(-1, length + 2)`` as the simulation's range.
        """
        lo, hi = depth_range_mm or (-1.0, path.length_mm + 2.0)
        x = np.linspace(lo, hi, max(2, int((hi - lo) / 0.01) + 1))
        gx = self.g(path.entry + x[:, None] * path.axis)
        out: dict[str, float | None] = {}
        for name, off in zip(("B1", "B2", "B3", "B4"), self.offsets_mm, strict=True):
            sign = np.sign(gx - off)
            idx = np.flatnonzero(sign[:-1] * sign[1:] <= 0)
            if idx.size == 0:
                out[name] = None
                continue
            i = int(idx[0])

            def f(xx: float, off: float = off) -> float:
                return float(self.g(path.entry + xx * path.axis) - off)

            a, b = float(x[i]), float(x[i + 1])
            fa, fb = f(a), f(b)
            out[name] = a if fa == 0 else b if fb == 0 else float(optimize.brentq(f, a, b))
        return out


@dataclass(frozen=True)
class Phantom:
    volume: Volume
    truth: PhantomTruth
    spec: PhantomSpec

    def default_path(self) -> ScrewPath:
        """A path along the plate normal through the centre, 1 mm of air on either side."""
        n = np.asarray(self.truth.normal)
        c = np.asarray(self.truth.centre_mm)
        entry = c - 1.0 * n
        target = c + (self.spec.total_mm + 1.5) * n
        return ScrewPath(as_xyz(entry), as_xyz(target))


def _smooth_field(
    rng: np.random.Generator, shape: tuple[int, ...], sigma_cells: float
) -> np.ndarray:
    """A zero-mean, unit-variance smooth Gaussian random field on the physical grid."""
    f = ndimage.gaussian_filter(rng.standard_normal(shape).astype(np.float32), sigma_cells)
    f -= f.mean()
    f /= max(float(f.std()), 1e-12)
    return f


def make_phantom(spec: PhantomSpec | None = None) -> Phantom:
    """Build a lamellar bone phantom volume and its truth.

    Parameters
    ----------
    spec : PhantomSpec, optional
        Generator options; defaults to ``PhantomSpec()``.

    Returns
    -------
    Phantom
        ``volume`` (uint16, ``(nz, ny, nx)``, spacing ``voxel_mm``, origin at voxel centre 0),
        ``truth`` (the surfaces) and ``spec``.

    Examples
    --------
    >>> ph = make_phantom(PhantomSpec(voxel_mm=0.1, lateral_mm=4.0))
    >>> ph.volume.data.dtype
    dtype('uint16')
    """
    spec = spec or PhantomSpec()
    rng = np.random.default_rng(spec.seed)
    vox = spec.voxel_mm
    nz, ny, nx = spec.shape_zyx()
    extent = np.array(spec.extent_mm())

    tilt, az = math.radians(spec.tilt_deg), math.radians(spec.tilt_azimuth_deg)
    normal = np.array(
        [math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)]
    )
    middle = np.array([(nx - 1) * vox / 2, (ny - 1) * vox / 2, (nz - 1) * vox / 2])
    centre = middle - (spec.total_mm / 2) * normal
    t1, ts = spec.cortical1_mm, spec.cancellous_mm
    offsets = (0.0, t1, t1 + ts, spec.total_mm)
    truth = PhantomTruth(
        normal=as_xyz(normal),
        centre_mm=as_xyz(centre),
        curvature_per_mm=spec.curvature_per_mm,
        offsets_mm=offsets,
    )

    # Random fields on a fixed 0.1 mm grid (z, y, x) covering the volume, sampled trilinearly.
    field_shape = tuple(int(math.ceil(e / _FIELD_MM)) + 3 for e in extent[::-1])
    trab = _smooth_field(rng, field_shape, 0.25 * spec.trabecular_spacing_mm / _FIELD_MM)
    pores = _smooth_field(rng, field_shape, 0.06 / _FIELD_MM + 0.5)
    # Sheet-like trabeculae: the band |f| < eps, eps set for the wanted bone volume fraction.
    trab_eps = float(np.quantile(np.abs(trab), spec.bv_tv))
    pore_level = float(np.quantile(pores, 1.0 - spec.cortical_porosity))

    data = np.empty((nz, ny, nx), dtype=np.float32)
    yy, xx = np.meshgrid(np.arange(ny) * vox, np.arange(nx) * vox, indexing="ij")
    for k in range(nz):
        p = np.stack([xx, yy, np.full_like(xx, k * vox)], axis=-1)
        g = truth.g(p)
        coords = (
            np.stack([np.full_like(xx, k * vox), yy, xx], axis=0) / _FIELD_MM + 1.0
        )  # +1: the field has a one-cell border
        is_trab = np.abs(ndimage.map_coordinates(trab, coords, order=1)) < trab_eps
        is_pore = ndimage.map_coordinates(pores, coords, order=1) > pore_level
        cortical = ((g >= 0) & (g < t1)) | ((g >= t1 + ts) & (g < spec.total_mm))
        cancellous = (g >= t1) & (g < t1 + ts)
        sl = np.full(g.shape, _AIR, dtype=np.float32)
        sl[cortical] = _BONE
        sl[cortical & is_pore] = _MARROW
        sl[cancellous] = np.where(is_trab[cancellous], _BONE, _MARROW)
        data[k] = sl

    if spec.blur_voxels > 0:
        data = ndimage.gaussian_filter(data, spec.blur_voxels)
    if spec.noise > 0:
        data += rng.normal(0.0, spec.noise * _BONE, size=data.shape).astype(np.float32)
    volume = Volume(
        data=np.clip(data + 100.0, 0, 65535).astype(np.uint16),
        spacing_mm=(vox, vox, vox),
        origin_mm=(0.0, 0.0, 0.0),
        units="raw",
    )
    return Phantom(volume=volume, truth=truth, spec=spec)
