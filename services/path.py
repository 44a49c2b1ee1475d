"""Points near a screw path, the bone volume fraction profile along it and its layers.

Spec sections 3, 4 and 11 of ``drilling-model.md``: the profile is the swept bone volume
fraction ``bvtv`` (0..1, independent of the voxel size), the boundaries follow section 4's
half-maximum rules applied to it, and a layer is cortical only where the smoothed ``bvtv``
reaches the cortical level (default 0.6: compact bone has a porosity of a few to ~15 %,
trabecular bone a BV/TV of about 0.05-0.4).

The spatial index is a uniform grid whose points are stored sorted by cell, so the points of a
cell are one contiguous slice and a row of cells along x is one slice too. A cylinder query
reads only the rows the cylinder crosses (O(length x radius / cell^2) rows, any orientation),
so one path costs the same on a 1 M or a 29 M point cloud, and the whole index is two plain
arrays besides the sorted points (cheap to cache on disk). The rows are enumerated and each
point read is handled once by compiled kernels (numba, ``_rows_kernel`` and
``_cylinder_kernel``): the point's path-frame coordinates in float32 (fused multiply-adds, the
bits a BLAS sgemm gave the earlier numpy form), the inside test, and for a simulation its fine
density bin, so ``simulate`` gets the points and the profile from one pass. Measured with
``bench/bench_core.py --quick`` (phantom paths through its plate, vertical 9.5 mm and at 45 deg
13.4 mm, 1.5 mm radius, 427-448 k points read, ~281 k inside; 2 cores shared with other jobs,
load average 1.1-1.6): the query 1.38-1.49 ms of CPU, 4.2-4.7x the memory-bandwidth floor (443
k x 12 B at 16 GB/s = 0.33 ms), against 4.27-4.95 ms for the numpy form in the same interleaved
runs; the point pass alone is 3.7-4.2x the floor. Earlier (``--alternatives``, load 2.6-2.8,
1.5 and 5.8 M points) the numpy grid query took 4.5-4.7 ms, scipy's
``cKDTree.query_ball_point`` over balls along the axis 221-292 ms (build 0.6 / 2.3 s) and
open3d's batched ``core.nns.fixed_radius_search`` 217-220 ms (build 0.5 / 2.1 s): both return
each point of overlapping balls several times and need a de-duplication the grid does not; the
grid wins because a cylinder is a union of whole rows of cells here. Since issue 18's seventh
round a row's x range holds only the cells that can hold a kept point (``_rows_kernel``): the
phantom's vertical plan reads 389 k points instead of 433 k for the same 279 k kept; and the
segmentation of the profile (``segment_layers``) is compiled too (``_segment_kernel``, the
numpy form's bits).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import llvmlite.ir as llvm_ir
import numba
import numpy as np
from numba import njit
from numba.core import cgutils
from numba.extending import intrinsic
from scipy import ndimage

from services.errors import InvalidParameters, InvalidScan
from services.geometry import ScrewPath
from services.scan import Calibration, PointCloud, otsu_threshold

__all__ = [
    "CORTICAL_BVTV",
    "Boundaries",
    "CloudIndex",
    "CylinderPass",
    "Layer",
    "LayerKind",
    "NearPoints",
    "SegmentationLevels",
    "bvtv_profile",
    "density_profile",
    "layers_along",
    "segment_layers",
    "warm_up",
]

CORTICAL_BVTV = 0.6
"""Default cortical level of the smoothed BV/TV (spec section 11)."""
BONE_BVTV = 0.05
"""Smoothed BV/TV at or above which a non-cortical stretch counts as bone (not air)."""
MARROW_BVTV = 0.05
"""Mean BV/TV below which a non-cortical stretch inside the bone is a marrow canal."""

LayerKind = Literal["cortical", "cancellous", "marrow"]


@dataclass(frozen=True)
class Layer:
    """One layer the path crosses: its kind, depth range (mm) and mean swept BV/TV (0..1)."""

    kind: LayerKind
    start_mm: float
    end_mm: float
    bvtv: float

    @property
    def thickness_mm(self) -> float:
        return self.end_mm - self.start_mm

    def as_dict(self) -> dict[str, float | str]:
        return {
            "kind": self.kind,
            "start_mm": self.start_mm,
            "end_mm": self.end_mm,
            "bvtv": self.bvtv,
        }


@dataclass(frozen=True)
class Boundaries:
    """Layer boundaries along a path (mm of depth): B1 start of cortical 1, B2 start of
    cancellous, B3 start of cortical 2, B4 far surface. A boundary not found is None."""

    B1: float | None
    B2: float | None
    B3: float | None
    B4: float | None

    @property
    def found(self) -> tuple[str, ...]:
        return tuple(n for n in ("B1", "B2", "B3", "B4") if getattr(self, n) is not None)

    def as_dict(self) -> dict[str, float | None]:
        return {"B1": self.B1, "B2": self.B2, "B3": self.B3, "B4": self.B4}


@dataclass(frozen=True)
class NearPoints:
    """Points inside a path's cylinder: axial ``s_mm`` and radial ``r_mm`` coordinates, weights.

    All arrays have shape (n,); ``weights`` is None when every point weighs 1.
    """

    s_mm: np.ndarray
    r_mm: np.ndarray
    weights: np.ndarray | None


@dataclass(frozen=True)
class CylinderPass:
    """The points inside a path's cylinder as :meth:`CloudIndex.cylinder_pass` gives them:
    ``s_mm`` and ``r2_mm2`` (the squared radial distance, float32) of shape (n,), float32
    ``weights`` (None when every point weighs 1) and the density profile (None when not
    asked for)."""

    s_mm: np.ndarray
    r2_mm2: np.ndarray
    weights: np.ndarray | None
    density: np.ndarray | None


class CloudIndex:
    """Uniform-grid index of a point cloud, built once per scan.

    Parameters
    ----------
    cloud : PointCloud
    cell_mm : float
        Edge of the grid cells (mm). About a third of the drill diameter keeps the points read
        beyond the cylinder under ~70 % of those inside it.

    Examples
    --------
    >>> pts = np.random.default_rng(0).uniform(0, 10, (1000, 3)).astype(np.float32)
    >>> idx = CloudIndex(PointCloud(pts))
    >>> near = idx.points_in_cylinder(ScrewPath((5, 5, 0), (5, 5, 10)), radius_mm=1.0)
    """

    def __init__(self, cloud: PointCloud, *, cell_mm: float = 0.4) -> None:
        if not (math.isfinite(cell_mm) and cell_mm > 0):
            raise InvalidParameters(f"cell_mm must be > 0, got {cell_mm!r}")
        pts = np.asarray(cloud.points_mm)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise InvalidScan("the point cloud must be a non-empty (N, 3) array")
        if not np.all(np.isfinite(pts)):
            raise InvalidScan("the point cloud holds NaN or inf coordinates")
        lo = pts.min(axis=0).astype(np.float64)
        cells = np.floor((pts - lo) / cell_mm).astype(np.int64)
        dims = cells.max(axis=0) + 1
        key = (cells[:, 2] * dims[1] + cells[:, 1]) * dims[0] + cells[:, 0]
        del cells
        order = np.argsort(key, kind="stable")
        key = key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        self.cell_mm = float(cell_mm)
        self.lo_mm = lo
        self.dims = dims
        self.points_mm = np.ascontiguousarray(pts[order], dtype=np.float32)
        w = cloud.weights
        self.weights = None if w is None else np.asarray(w, dtype=np.float32)[order]
        self.cell_keys = key[starts]
        self.cell_starts = np.r_[starts, key.size].astype(np.int64)
        # The cloud as the index holds it (sorted by cell): a view, not a second copy.
        self.cloud = PointCloud(
            self.points_mm,
            weights=self.weights,
            point_volume_mm3=cloud.point_volume_mm3,
            threshold=cloud.threshold,
            calibration=cloud.calibration,
            spacing_mm=cloud.spacing_mm,
        )

    @property
    def n_points(self) -> int:
        return int(self.points_mm.shape[0])

    def points_in_cylinder(
        self,
        path: ScrewPath,
        *,
        radius_mm: float,
        s_range_mm: tuple[float, float] | None = None,
    ) -> NearPoints:
        """Points with radial distance ``r <= radius_mm`` from the path axis (spec section 3).

        Parameters
        ----------
        path : ScrewPath
        radius_mm : float
            The cylinder's radius, ``D / 2`` for the drill.
        s_range_mm : (float, float), optional
            Axial range ``s`` kept (mm of depth from the entry); default ``(0, length)``.

        Returns
        -------
        NearPoints
            ``s = (p - E) . u`` and ``r = |(p - E) - s u|`` of the kept points, in the order
            of the index (cell by cell).

        Notes
        -----
        The cells read are those whose centre lies within ``radius_mm`` plus the largest
        distance from a cell's centre to its corners across the axis (``h sqrt(3 - m^2)``,
        ``h`` half a cell, between ``h sqrt(2)`` for an axis along a grid axis and half a
        cell diagonal), over ``s`` extended by the corners' reach along the axis: every cell
        that can hold a point of the cylinder (``_rows_kernel``). They are enumerated row by
        row (a row: the cells along x at one (y, z)), each row's x-range solved from the
        distance to the axis, and a row is one contiguous slice of the sorted points, so the
        work is O(rows), about
        ``length / cell * (2 radius / cell + 3)``, for any orientation. Each point read is
        then transformed, tested and kept in one compiled pass (``_cylinder_kernel``).
        """
        return self.cylinder_profile(path, radius_mm=radius_mm, s_range_mm=s_range_mm)[0]

    def cylinder_profile(
        self,
        path: ScrewPath,
        *,
        radius_mm: float,
        s_range_mm: tuple[float, float] | None = None,
        depth_mm: np.ndarray | None = None,
        step_mm: float | None = None,
    ) -> tuple[NearPoints, np.ndarray | None]:
        """The points of :meth:`points_in_cylinder` and, in the same pass, their density
        profile (what :func:`density_profile` gives for them) when ``depth_mm`` and
        ``step_mm`` are given (else None).

        The weights of the returned points are float32 (the index's own type), ``None``
        when every point weighs 1.
        """
        kept = self._pass(path, radius_mm, s_range_mm, depth_mm, step_mm, root=True)
        return NearPoints(s_mm=kept.s_mm, r_mm=kept.r2_mm2, weights=kept.weights), kept.density

    def cylinder_pass(
        self,
        path: ScrewPath,
        *,
        radius_mm: float,
        s_range_mm: tuple[float, float] | None = None,
        depth_mm: np.ndarray | None = None,
        step_mm: float | None = None,
    ) -> CylinderPass:
        """:meth:`cylinder_profile`'s one pass, the kept points' ``r^2`` not yet rooted
        (``simulate`` takes the roots in its removal pass)."""
        return self._pass(path, radius_mm, s_range_mm, depth_mm, step_mm, root=False)

    def _pass(
        self,
        path: ScrewPath,
        radius_mm: float,
        s_range_mm: tuple[float, float] | None,
        depth_mm: np.ndarray | None,
        step_mm: float | None,
        *,
        root: bool,
    ) -> CylinderPass:
        """The pass; ``r2_mm2`` of the answer holds ``r`` when ``root``."""
        s0, s1 = s_range_mm if s_range_mm is not None else (0.0, path.length_mm)
        if not (math.isfinite(radius_mm) and radius_mm > 0 and s1 > s0):
            raise InvalidParameters("radius_mm must be > 0 and the s range increasing")
        if (depth_mm is None) != (step_mm is None):
            raise InvalidParameters("a profile needs both depth_mm and step_mm")
        if depth_mm is not None and step_mm is not None:
            m = int(depth_mm.size)
            fine_lo, fine_scale = _fine_bins(depth_mm, step_mm)
            hist = np.zeros(m * _FINE_BINS + 2, dtype=np.float64)
        else:
            m = 0
            fine_lo = fine_scale = np.float32(0.0)
            hist = np.zeros(0, dtype=np.float64)
        e, u = path.entry, path.axis
        begin, end = self._row_slices(e, u, s0, s1, radius_mm)
        n_read = int((end - begin).sum()) if begin.size else 0
        weights = self.weights
        out_s = np.empty(n_read, dtype=np.float32)
        out_r = np.empty(n_read, dtype=np.float32)
        out_w = np.empty(0 if weights is None else n_read, dtype=np.float32)
        # Coordinates in the path's frame (u, e2, e1), in float32 as a BLAS sgemm of the
        # frame and the points gives them (fused multiply-adds, same bits).
        frame64 = _path_frame(u)  # rows: u, e2, e1
        frame = np.ascontiguousarray(frame64.astype(np.float32))
        c = (frame64 @ e).astype(np.float32)
        n = _cylinder_kernel(
            self.points_mm,
            _NO_WEIGHTS if weights is None else weights,
            begin,
            end,
            frame,
            c,
            np.float32(radius_mm * radius_mm),
            np.float32(s0),
            np.float32(s1),
            fine_lo,
            fine_scale,
            out_s,
            out_r,
            out_w,
            hist,
            root,
        )
        # views of the buffers sized for the points read (~12-16 B each, no copy)
        density = None
        if step_mm is not None:
            density = _coarse_density(hist, m, radius_mm=radius_mm, step_mm=step_mm)
        return CylinderPass(
            s_mm=out_s[:n],
            r2_mm2=out_r[:n],
            weights=None if weights is None else out_w[:n],
            density=density,
        )

    def _row_slices(
        self, e: np.ndarray, u: np.ndarray, s0: float, s1: float, radius_mm: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Slices ``points_mm[begin:end]`` of the occupied cells the cylinder can touch.

        One slice per row of cells (fixed y and z cell, a range of x cells), in key order
        (compiled: ``_rows_kernel``).
        """
        # fresh writable copies of the small vectors: one compiled signature whatever their
        # origin (a read-only memory map's lo_mm would compile another at the first query)
        return _rows_kernel(
            np.array(e, dtype=np.float64),
            np.array(u, dtype=np.float64),
            float(s0),
            float(s1),
            float(radius_mm),
            self.cell_mm,
            np.array(self.lo_mm, dtype=np.float64),
            int(self.dims[0]),
            int(self.dims[1]),
            int(self.dims[2]),
            self.cell_keys,
            self.cell_starts,
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The index as plain arrays (for an on-disk cache; see ``from_arrays``)."""
        arrays = {
            "points_mm": self.points_mm,
            "lo_mm": self.lo_mm,
            "dims": self.dims,
            "cell_keys": self.cell_keys,
            "cell_starts": self.cell_starts,
            "cell_mm": np.array(self.cell_mm),
            "point_volume_mm3": np.array(
                np.nan if self.cloud.point_volume_mm3 is None else self.cloud.point_volume_mm3
            ),
            "threshold": np.array(np.nan if self.cloud.threshold is None else self.cloud.threshold),
            # the voxel spacing sets the default step along a path (spec 11): keep it
            "spacing_mm": np.array(
                [np.nan] * 3 if self.cloud.spacing_mm is None else self.cloud.spacing_mm
            ),
        }
        cal = self.cloud.calibration
        if cal is not None:
            arrays["calibration_levels"] = np.array([cal.low, cal.high, cal.min_fraction])
            arrays["calibration_text"] = np.array([cal.units, cal.source])
        if self.weights is not None:
            arrays["weights"] = self.weights
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> CloudIndex:
        """Rebuild an index saved with ``to_arrays`` without sorting again."""
        self = cls.__new__(cls)
        pv = float(arrays["point_volume_mm3"])
        th = float(arrays["threshold"])
        self.points_mm = np.ascontiguousarray(arrays["points_mm"], dtype=np.float32)
        self.weights = arrays.get("weights")
        spacing = arrays.get("spacing_mm")  # absent from caches written before spec 11
        calibration = None
        if "calibration_levels" in arrays:
            low, high, min_fraction = (float(v) for v in arrays["calibration_levels"])
            units, source = (str(v) for v in arrays["calibration_text"])
            calibration = Calibration(low, high, units, source, min_fraction)
        self.cloud = PointCloud(
            self.points_mm,
            weights=self.weights,
            point_volume_mm3=None if math.isnan(pv) else pv,
            threshold=None if math.isnan(th) else th,
            calibration=calibration,
            spacing_mm=None
            if spacing is None or np.isnan(spacing).any()
            else (float(spacing[0]), float(spacing[1]), float(spacing[2])),
        )
        self.cell_mm = float(arrays["cell_mm"])
        self.lo_mm = np.asarray(arrays["lo_mm"], dtype=np.float64)
        self.dims = np.asarray(arrays["dims"], dtype=np.int64)
        self.cell_keys = np.asarray(arrays["cell_keys"], dtype=np.int64)
        self.cell_starts = np.asarray(arrays["cell_starts"], dtype=np.int64)
        return self


_CELL_EPS = 1e-9  # of a cell: a centre on a row's boundary (up to rounding) is read


@njit(cache=True, nogil=True, fastmath=False)
def _first_cell(coord: float, lo: float, cell: float) -> int:  # pragma: no cover - compiled
    """Index of the first cell whose centre is at or after ``coord`` (clipped)."""
    c = min(max(coord, -1e300), 1e300)
    f = np.ceil((c - lo) / cell - 0.5 - _CELL_EPS)  # a float: no int64 overflow
    return int(min(max(f, -1.0), 2.0**40))


@njit(cache=True, nogil=True, fastmath=False)
def _last_cell(coord: float, lo: float, cell: float) -> int:  # pragma: no cover - compiled
    """Index of the last cell whose centre is at or before ``coord`` (clipped)."""
    c = min(max(coord, -1e300), 1e300)
    f = np.floor((c - lo) / cell - 0.5 + _CELL_EPS)
    return int(min(max(f, -1.0), 2.0**40))


@njit(cache=True, nogil=True, fastmath=False)
def _rows_kernel(
    e: np.ndarray,
    u: np.ndarray,
    s0: float,
    s1: float,
    radius_mm: float,
    cell: float,
    lo: np.ndarray,
    nx: int,
    ny: int,
    nz: int,
    keys: np.ndarray,
    starts: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled (numba)
    """The rows of cells that can hold a point within ``radius`` of the axis with ``s`` in
    ``[s0, s1]`` (their centres within ``rho_r`` of the axis over ``s`` in ``[s0 - rho_s,
    s1 + rho_s]``, a capped cylinder), as slices ``[begin, end)`` of the sorted points, in
    key order.

    Per z slab, the part of the segment within ``rho sqrt(2)`` of the slab gives the y cells;
    per row (y, z), the x range solves ``|w|^2 - (w . u)^2 <= rho_r^2`` and
    ``s0 - rho_s <= w . u <= s1 + rho_s`` (``w`` the cell centre from the entry); the row's first
    occupied cell is a binary search of the cell keys, its last one the keys that follow
    within the row's x range. So the work is O(rows) for any orientation.
    """
    rho = radius_mm + cell * math.sqrt(3.0) / 2  # cell centres within rho of the axis
    # A point p = c + d of a cell (centre c, |d_k| <= h) is within the radius of the axis
    # only if c is within radius + max |d - (d . u) u| = radius + h sqrt(3 - m^2) (the max of
    # a convex function at a corner; m the smallest |+-u_x +- u_y +- u_z|), and has s in
    # [s0, s1] only if c's s is within h (|u_x| + |u_y| + |u_z|) of it: the rows' x ranges
    # use these (a vertical path's cells within 0.28 mm instead of 0.35 mm beyond its
    # radius; 5-8 % fewer points read), widened by far more than float32's rounding of the
    # kept points' test; the slabs and y ranges below keep the wider rho.
    h = cell / 2
    ua, ub, uc = abs(u[0]), abs(u[1]), abs(u[2])
    m = min(abs(ua - ub - uc), abs(ua - ub + uc), abs(ua + ub - uc), ua + ub + uc)
    scale = abs(e[0]) + abs(e[1]) + abs(e[2]) + abs(lo[0]) + abs(lo[1]) + abs(lo[2])
    margin = 1e-4 * cell + 1e-5 * (scale + cell * (nx + ny + nz))
    rho_r = min(rho, radius_mm + h * math.sqrt(max(3.0 - m * m, 0.0)) + margin)
    rho_s = min(rho, h * (ua + ub + uc) + margin)
    sa, sb = s0 - rho_s, s1 + rho_s  # ... over s extended: a capped cylinder
    # The capped cylinder lies within rho * sqrt(2) of the segment [s0, s1] of the axis.
    rho2 = rho * math.sqrt(2.0)
    pa2, pb2 = e[2] + s0 * u[2], e[2] + s1 * u[2]
    iz0 = max(0, _first_cell(min(pa2, pb2) - rho2, lo[2], cell))
    iz1 = min(nz - 1, _last_cell(max(pa2, pb2) + rho2, lo[2], cell))
    n_z = max(iz1 - iz0 + 1, 0)
    iy_lo = np.zeros(n_z, dtype=np.int64)
    iy_hi = np.full(n_z, -1, dtype=np.int64)
    total = 0
    for k in range(n_z):
        zc = lo[2] + (iz0 + k + 0.5) * cell
        # the part of the segment within rho2 of the z slab, and its y extent
        if abs(u[2]) > 1e-12:
            t1 = (zc - rho2 - e[2]) / u[2]
            t2 = (zc + rho2 - e[2]) / u[2]
            t_lo = max(min(t1, t2), s0)
            t_hi = min(max(t1, t2), s1)
        elif abs(zc - e[2]) <= rho2:
            t_lo, t_hi = s0, s1
        else:
            continue
        if not t_lo <= t_hi:
            continue
        y1, y2 = e[1] + t_lo * u[1], e[1] + t_hi * u[1]
        iy_lo[k] = max(0, _first_cell(min(y1, y2) - rho2, lo[1], cell))
        iy_hi[k] = min(ny - 1, _last_cell(max(y1, y2) + rho2, lo[1], cell))
        total += max(iy_hi[k] - iy_lo[k] + 1, 0)
    begin = np.empty(total, dtype=np.int64)
    end = np.empty(total, dtype=np.int64)
    n = 0
    after = 0  # every key before it is below the next row's keys (rows come in key order)
    a2 = u[1] * u[1] + u[2] * u[2]  # 1 - u_x^2, accurate near |u_x| = 1
    for k in range(n_z):
        iz = iz0 + k
        for iy in range(iy_lo[k], iy_hi[k] + 1):
            dy = lo[1] + (iy + 0.5) * cell - e[1]
            dz = lo[2] + (iz + 0.5) * cell - e[2]
            c0 = u[1] * dy + u[2] * dz
            const = dy * dy + dz * dz - c0 * c0 - rho_r * rho_r
            if a2 > 1e-12:
                half_b = -u[0] * c0
                disc = half_b * half_b - a2 * const
                if not disc >= 0:
                    continue
                root = math.sqrt(disc)
                x_lo = (-half_b - root) / a2
                x_hi = (-half_b + root) / a2
            elif const <= 0:  # along x: the distance does not depend on x
                x_lo, x_hi = -np.inf, np.inf
            else:
                continue
            if abs(u[0]) > 1e-12:
                xs1, xs2 = (sa - c0) / u[0], (sb - c0) / u[0]
                x_lo = max(x_lo, min(xs1, xs2))
                x_hi = min(x_hi, max(xs1, xs2))
            elif not (c0 >= sa and c0 <= sb):
                continue
            ix_lo = max(_first_cell(x_lo + e[0], lo[0], cell), 0)
            ix_hi = min(_last_cell(x_hi + e[0], lo[0], cell), nx - 1)
            if ix_lo > ix_hi:
                continue
            row_key = (iz * ny + iy) * nx
            key_hi = row_key + ix_hi
            p = _search_from(keys, row_key + ix_lo, after)
            q = p
            while q < keys.size and keys[q] <= key_hi:  # at most one key per cell of the row
                q += 1
            after = q
            if q > p:
                begin[n] = starts[p]
                end[n] = starts[q]
                n += 1
    return begin[:n], end[:n]


@njit(cache=True, nogil=True, fastmath=False)
def _search_from(keys: np.ndarray, key: int, after: int) -> int:  # pragma: no cover - compiled
    """``np.searchsorted(keys, key)`` (the first index whose key is >= ``key``) for a key
    above every key before ``after``: a galloping search forward from ``after``, then a binary
    one in the last step. The next row's keys are usually a few cells on, so this reads a few
    neighbouring keys instead of ~log2(cells) scattered ones (the rod's 120 mm path: ~3,000
    rows in 1 M keys)."""
    n = keys.size
    lo = after  # keys[lo - 1] < key (or lo == 0)
    step = 1
    hi = lo
    while hi < n and keys[hi] < key:
        lo = hi + 1
        hi = lo + step
        step *= 2
    hi = min(hi, n)
    while lo < hi:  # the first index in [lo, hi) with keys[i] >= key; keys[hi] >= key or hi == n
        mid = (lo + hi) // 2
        if keys[mid] < key:
            lo = mid + 1
        else:
            hi = mid
    return lo


_NO_WEIGHTS = np.zeros(0, dtype=np.float32)


def _path_frame(axis: np.ndarray) -> np.ndarray:
    """``np.stack(orthonormal_frame(axis)[::-1])`` (rows ``u, e2, e1``), the same operations
    (``np.linalg.norm`` is ``sqrt(x.dot(x))``, ``np.cross`` products and differences) without
    the numpy calls' overheads (~0.08 ms a query)."""
    v = np.asarray(axis, dtype=np.float64)
    n = v / math.sqrt(float(v.dot(v)))
    a0, a1, a2 = float(n[0]), float(n[1]), float(n[2])
    if abs(a0) < 0.9:  # the helper (1, 0, 0)
        e1 = np.array([a1 * 0.0 - a2 * 0.0, a2 * 1.0 - a0 * 0.0, a0 * 0.0 - a1 * 1.0])
    else:  # the helper (0, 1, 0)
        e1 = np.array([a1 * 0.0 - a2 * 1.0, a2 * 0.0 - a0 * 0.0, a0 * 1.0 - a1 * 0.0])
    e1 = e1 / math.sqrt(float(e1.dot(e1)))
    b0, b1, b2 = float(e1[0]), float(e1[1]), float(e1[2])
    e2 = [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]
    return np.array([[a0, a1, a2], e2, [b0, b1, b2]])


def _fma32_typer(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """``a * b + c`` rounded once (float32), as the fused multiply-adds of a BLAS sgemm."""
    sig = numba.float32(numba.float32, numba.float32, numba.float32)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        f32 = llvm_ir.FloatType()
        fn = cgutils.get_or_insert_function(
            builder.module, llvm_ir.FunctionType(f32, [f32, f32, f32]), "llvm.fma.f32"
        )
        return builder.call(fn, args)

    return sig, codegen


_fma32: Any = intrinsic(_fma32_typer)


@njit(cache=True, nogil=True, fastmath=False)
def _cylinder_kernel(
    points: np.ndarray,
    weights: np.ndarray,
    begin: np.ndarray,
    end: np.ndarray,
    frame: np.ndarray,
    c: np.ndarray,
    r_max2: np.float32,
    s0: np.float32,
    s1: np.float32,
    fine_lo: np.float32,
    fine_scale: np.float32,
    out_s: np.ndarray,
    out_r2: np.ndarray,
    out_w: np.ndarray,
    hist: np.ndarray,
    root: bool,
) -> int:  # pragma: no cover - compiled (numba); run by every query
    """One pass over the points ``points[begin[j]:end[j]]``: path-frame coordinates
    ``(s, r^2)`` in float32, the inside test, and for the points kept their ``s``, ``r``
    (``r^2`` unless ``root``: simulate takes the roots in its removal pass, SIMD), weight
    (into ``out_*`` from 0) and, when ``hist`` is not empty, their fine density bin
    (``hist[k + 1] += weight``, everything outside the bins in the two end slots). Returns
    the number of points kept."""
    weighted = weights.size > 0
    binned = hist.size > 0
    top = np.float32(hist.size - 2)
    f00, f01, f02 = frame[0, 0], frame[0, 1], frame[0, 2]
    f10, f11, f12 = frame[1, 0], frame[1, 1], frame[1, 2]
    f20, f21, f22 = frame[2, 0], frame[2, 1], frame[2, 2]
    c0, c1, c2 = c[0], c[1], c[2]
    n = 0
    # the bin last added to stays in a register (neighbouring points share a bin): the same
    # additions in the same order as hist[k] += w point by point, without waiting for memory
    cur_k = 0
    cur = hist[0] if binned else 0.0
    for j in range(begin.size):
        row = points[begin[j] : end[j]]  # a view indexed from 0: no negative-index checks
        row_w = weights[begin[j] : end[j]] if weighted else weights
        for t in range(row.shape[0]):
            x = row[t, 0]
            y = row[t, 1]
            z = row[t, 2]
            a = _fma32(f12, z, _fma32(f11, y, f10 * x)) - c1
            b = _fma32(f22, z, _fma32(f21, y, f20 * x)) - c2
            r2 = a * a + b * b
            if r2 > r_max2:
                continue
            s = _fma32(f02, z, _fma32(f01, y, f00 * x)) - c0
            if s < s0 or s > s1:
                continue
            i = np.uint64(n)  # unsigned: no negative-index wraparound per store
            out_s[i] = s
            out_r2[i] = np.sqrt(r2) if root else r2
            w = row_w[t] if weighted else np.float32(1.0)
            if weighted:
                out_w[i] = w
            n += 1
            if binned:
                u = (s - fine_lo) * fine_scale
                if u < np.float32(-1.0):
                    u = np.float32(-1.0)
                elif u > top:
                    u = top
                k = int(np.floor(u)) + 1
                if k != cur_k:
                    hist[cur_k] = cur
                    cur_k = k
                    cur = hist[k]
                cur += w
    if binned:
        hist[cur_k] = cur
    return n


@njit(cache=True, nogil=True, fastmath=False)
def _fine_kernel(
    s: np.ndarray,
    weights: np.ndarray,
    fine_lo: np.float32,
    fine_scale: np.float32,
    hist: np.ndarray,
) -> None:  # pragma: no cover - compiled (numba)
    """The fine density bins of ``_cylinder_kernel`` for points given by ``s`` (float32)."""
    weighted = weights.size > 0
    top = np.float32(hist.size - 2)
    for i in range(s.size):
        t = (s[i] - fine_lo) * fine_scale
        if t < np.float32(-1.0):
            t = np.float32(-1.0)
        elif t > top:
            t = top
        hist[int(np.floor(t)) + 1] += weights[i] if weighted else 1.0


_FINE_BINS = 8


def _fine_bins(depth_mm: np.ndarray, step_mm: float) -> tuple[np.float32, np.float32]:
    """Origin and scale (float32) of the fine bins of ``dx / 8`` for the bin centres."""
    return (
        np.float32(depth_mm[0] - 0.5 * step_mm / _FINE_BINS),
        np.float32(_FINE_BINS / step_mm),
    )


def _coarse_density(hist: np.ndarray, m: int, *, radius_mm: float, step_mm: float) -> np.ndarray:
    """The fine bins (with their two end slots) shared out linearly to the ``m`` centres,
    per mm^3 of the drill's cylinder."""
    return _coarse_kernel(hist, m, math.pi * radius_mm**2 * step_mm)


@njit(cache=True, nogil=True, fastmath=False)
def _coarse_kernel(hist: np.ndarray, m: int, volume: float) -> np.ndarray:  # pragma: no cover
    """:func:`_coarse_density` compiled: fine bin k's centre lies at ``k / 8`` coarse bins
    from ``x_0``; its weight goes ``1 - frac`` to the bin below and ``frac`` to the one
    above, each share summed over k in order (as two ``numpy.bincount`` calls do), then the
    two sums added: the bits of the numpy form."""
    fine = _FINE_BINS
    below = np.zeros(m + 1)
    above = np.zeros(m + 1)
    for k in range(m * fine):
        pos = k / fine
        lo = math.floor(pos)
        frac = pos - lo
        v = hist[k + 1]
        below[lo] += v * (1 - frac)
        above[lo + 1] += v * frac
    out = np.empty(m)
    for i in range(m):
        out[i] = (below[i] + above[i]) / volume
    return out


def density_profile(
    near: NearPoints, depth_mm: np.ndarray, *, radius_mm: float, step_mm: float
) -> np.ndarray:
    """Weight per mm^3 inside the drill's cylinder, binned along the path (spec section 3).

    With bone volume fractions as weights, ``density_profile * v_point`` is the swept BV/TV
    (see :func:`bvtv_profile`). :meth:`CloudIndex.cylinder_profile` computes the same in
    the query's pass.

    Parameters
    ----------
    near : NearPoints
        Points of the cylinder of radius ``radius_mm``.
    depth_mm : ndarray, shape (M,)
        Bin centres ``x_i``, evenly spaced by ``step_mm``.
    radius_mm, step_mm : float

    Returns
    -------
    ndarray, shape (M,)
        ``rho_i`` = weight in the bin of ``x_i`` / ``(pi r^2 dx)``.

    Notes
    -----
    Each point is shared between the two nearest bin centres in proportion to its distance
    (linear, "cloud-in-cell" binning) instead of falling wholly into one bin. The total weight
    is the same, but a path along a voxel axis whose bin edges coincide with the voxel layers
    no longer flips whole layers between neighbouring bins on rounding. For speed the points
    are first counted in bins of ``dx / 8`` and those are shared out (a position error of at
    most ``dx / 16``).
    """
    m = depth_mm.size
    fine_lo, fine_scale = _fine_bins(depth_mm, step_mm)
    hist = np.zeros(m * _FINE_BINS + 2, dtype=np.float64)
    s = np.ascontiguousarray(near.s_mm, dtype=np.float32)
    w = _NO_WEIGHTS64 if near.weights is None else np.asarray(near.weights, dtype=np.float64)
    _fine_kernel(s, w, fine_lo, fine_scale, hist)
    return _coarse_density(hist, m, radius_mm=radius_mm, step_mm=step_mm)


_NO_WEIGHTS64 = np.zeros(0, dtype=np.float64)


def bvtv_profile(
    near: NearPoints,
    depth_mm: np.ndarray,
    *,
    radius_mm: float,
    step_mm: float,
    point_volume_mm3: float,
) -> np.ndarray:
    """Swept bone volume fraction along the path (spec section 11), 0..1 for a calibrated scan.

    ``bvtv_i = v_point * sum(phi in the bin of x_i) / (pi r^2 dx)``: the bone volume in the
    drill's cylinder over the slice ``dx`` divided by the slice's volume. It does not depend on
    the voxel size (a voxel twice as large holds twice the bone and counts once).

    Parameters
    ----------
    near : NearPoints
        Points of the cylinder, weights = bone volume fractions (None = 1).
    depth_mm : ndarray, shape (M,)
        Bin centres, evenly spaced by ``step_mm`` (mm).
    radius_mm, step_mm : float
        Drill radius and step (mm).
    point_volume_mm3 : float
        Volume one point stands for (mm^3).
    """
    if not (math.isfinite(point_volume_mm3) and point_volume_mm3 > 0):
        raise InvalidParameters(f"point_volume_mm3 must be > 0, got {point_volume_mm3!r}")
    rho = density_profile(near, depth_mm, radius_mm=radius_mm, step_mm=step_mm)
    return rho * point_volume_mm3


@dataclass(frozen=True)
class SegmentationLevels:
    """BV/TV levels of spec sections 4 and 11 (0..1); None means the default rule.

    ``rho_max``: the cortical plateau (99th percentile of the smoothed profile); ``surface``:
    the half-maximum surface level; ``rho_cort``: the dense/porous split (Otsu); ``cortical``:
    the level a layer must reach to be cortical (default :data:`CORTICAL_BVTV`).
    """

    rho_max: float | None = None
    surface: float | None = None
    rho_cort: float | None = None
    cortical: float | None = None


def _crossing(x: np.ndarray, y: np.ndarray, i: int, level: float) -> float:
    """Depth where ``y`` crosses ``level`` between samples i-1 and i (linear interpolation)."""
    if i <= 0:
        return float(x[0])
    y0, y1 = y[i - 1], y[i]
    if y1 == y0:
        return float(x[i])
    return float(x[i - 1] + (level - y0) / (y1 - y0) * (x[i] - x[i - 1]))


def _first_run(mask: np.ndarray, start: int, min_len: int) -> int | None:
    """First index >= start where ``mask`` holds for ``min_len`` samples in a row."""
    m = mask[start:].astype(np.int8)
    if m.size < min_len:
        return None
    run = np.convolve(m, np.ones(min_len, dtype=np.int8), mode="valid")
    hits = np.flatnonzero(run == min_len)
    return None if hits.size == 0 else start + int(hits[0])


def _smoothed(depth_mm: np.ndarray, profile: np.ndarray, w_seg_mm: float) -> tuple[np.ndarray, int]:
    step = float(depth_mm[1] - depth_mm[0]) if depth_mm.size > 1 else 1.0
    if not (math.isfinite(w_seg_mm) and w_seg_mm > 0):
        raise InvalidParameters(f"w_seg_mm must be > 0, got {w_seg_mm!r}")
    n_win = max(1, round(w_seg_mm / step))
    size = n_win if n_win % 2 == 1 else n_win + 1
    smooth = ndimage.median_filter(np.asarray(profile, dtype=np.float64), size=size, mode="nearest")
    return smooth, n_win


def segment_layers(
    depth_mm: np.ndarray,
    density: np.ndarray,
    *,
    w_seg_mm: float = 0.3,
    levels: SegmentationLevels | None = None,
) -> tuple[Boundaries, np.ndarray, SegmentationLevels]:
    """Cortical boundaries ``B1..B4`` from a BV/TV profile (spec sections 4 and 11).

    Parameters
    ----------
    depth_mm : ndarray, shape (M,)
        Evenly spaced depths (mm).
    density : ndarray, shape (M,)
        Swept BV/TV (0..1), see :func:`bvtv_profile`.
    w_seg_mm : float
        Width of the centred moving median and the minimum run for B2/B3 (mm).
    levels : SegmentationLevels, optional
        Overrides of the plateau, surface, dense/porous and cortical levels.

    Returns
    -------
    boundaries : Boundaries
        Depths are interpolated linearly between samples; missing ones are None. No
        boundary at all when the smoothed profile never reaches the cortical level (bone
        without a cortex: trabecular bone, a marrow canal); B3/B4 are None when the second
        dense run does not reach it either.
    smoothed : ndarray, shape (M,)
        The median-smoothed profile.
    used : SegmentationLevels
        The levels actually used.
    """
    step = float(depth_mm[1] - depth_mm[0]) if depth_mm.size > 1 else 1.0
    if not (math.isfinite(w_seg_mm) and w_seg_mm > 0):
        raise InvalidParameters(f"w_seg_mm must be > 0, got {w_seg_mm!r}")
    lv = levels or SegmentationLevels()
    cortical = lv.cortical if lv.cortical is not None else CORTICAL_BVTV
    if not (math.isfinite(cortical) and cortical > 0):
        raise InvalidParameters(f"the cortical level must be > 0, got {cortical!r}")
    x = np.ascontiguousarray(depth_mm, dtype=np.float64)
    y = np.ascontiguousarray(density, dtype=np.float64)
    if x.size == 0 or not (np.isfinite(x).all() and np.isfinite(y).all()):
        return _segment_layers_numpy(depth_mm, density, w_seg_mm=w_seg_mm, levels=levels)
    n_win = max(1, round(w_seg_mm / step))
    nan = math.nan
    smooth, out = _segment_kernel(
        x,
        y,
        n_win,
        nan if lv.rho_max is None else float(lv.rho_max),
        nan if lv.surface is None else float(lv.surface),
        nan if lv.rho_cort is None else float(lv.rho_cort),
        float(cortical),
    )
    if out[3] == 1.0:
        return _segment_layers_numpy(depth_mm, density, w_seg_mm=w_seg_mm, levels=levels)
    rho_max = float(out[0])
    if math.isnan(out[1]):  # no cortex
        return (
            Boundaries(None, None, None, None),
            smooth,
            SegmentationLevels(rho_max, None, None, cortical),
        )
    b1, b2, b3, b4 = (None if math.isnan(v) else float(v) for v in out[4:8])
    used = SegmentationLevels(
        rho_max=rho_max, surface=float(out[1]), rho_cort=float(out[2]), cortical=cortical
    )
    return Boundaries(B1=b1, B2=b2, B3=b3, B4=b4), smooth, used


@njit(cache=True, nogil=True, fastmath=False)
def _block_sum(a: np.ndarray, lo: int, n: int) -> float:  # pragma: no cover - compiled
    """numpy's pairwise sum of ``a[lo:lo + n]`` for ``n <= 128``: below 8 in order, else
    eight running sums, combined in pairs, then the rest in order."""
    if n < 8:
        res = -0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, nogil=True, fastmath=False)
def _pairwise_sum(a: np.ndarray, lo: int, n: int) -> float:  # pragma: no cover - compiled
    """``numpy.sum`` of ``a[lo:lo + n]`` (float64, contiguous) in numpy's pairwise order:
    blocks of up to 128 (:func:`_block_sum`), above that the sum of the two halves (the
    first a multiple of 8 long), the same bits. Without recursion: numba's cache cannot
    load a recursive function (a crash at the first call in the next process)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    # post-order walk of numpy's recursion: tasks (lo, n, combine?) and a stack of sums
    t_lo = np.empty(128, dtype=np.int64)
    t_n = np.empty(128, dtype=np.int64)
    t_join = np.empty(128, dtype=np.bool_)
    sums = np.empty(64)
    n_t, n_s = 1, 0
    t_lo[0], t_n[0], t_join[0] = lo, n, False
    while n_t:
        n_t -= 1
        b, m, join = t_lo[n_t], t_n[n_t], t_join[n_t]
        if join:  # both halves done: left + right (addition commutes; the grouping counts)
            n_s -= 1
            sums[n_s - 1] = sums[n_s - 1] + sums[n_s]
        elif m <= 128:
            sums[n_s] = _block_sum(a, b, m)
            n_s += 1
        else:
            m2 = m // 2
            m2 -= m2 % 8
            t_lo[n_t], t_n[n_t], t_join[n_t] = b, m, True
            t_lo[n_t + 1], t_n[n_t + 1], t_join[n_t + 1] = b + m2, m - m2, False
            t_lo[n_t + 2], t_n[n_t + 2], t_join[n_t + 2] = b, m2, False
            n_t += 3
    return sums[0]


@njit(cache=True, nogil=True, fastmath=False)
def _median_nearest(y: np.ndarray, size: int) -> np.ndarray:  # pragma: no cover - compiled
    """``scipy.ndimage.median_filter(y, size, mode="nearest")`` for an odd ``size``: each
    output is an element of its window, so the same values."""
    n = y.size
    half = size // 2
    out = np.empty(n)
    win = np.empty(size)
    for i in range(n):
        for j in range(size):
            win[j] = y[min(max(i - half + j, 0), n - 1)]
        win.sort()
        out[i] = win[half]
    return out


@njit(cache=True, nogil=True, fastmath=False)
def _percentile99(y: np.ndarray) -> float:  # pragma: no cover - compiled
    """``numpy.percentile(y, 99)`` (method "linear"), numpy's arithmetic step by step."""
    a = np.sort(y)
    n = a.size
    virtual = (n - 1) * (99 / 100)
    prev = float(math.floor(virtual))
    nxt = prev + 1.0
    if virtual >= n - 1:  # numpy takes the last element, and its gamma from index -1
        prev = -1.0
        nxt = -1.0
    gamma = virtual - prev
    lo = a[int(prev)] if prev >= 0 else a[n - 1]
    hi = a[int(nxt)] if nxt >= 0 else a[n - 1]
    diff = hi - lo
    if gamma >= 0.5:
        return hi - diff * (1 - gamma)
    return lo + diff * gamma


@njit(cache=True, nogil=True, fastmath=False)
def _otsu256(v: np.ndarray) -> float:  # pragma: no cover - compiled
    """``services.scan.otsu_threshold(v)`` of float64 values with ``min < max`` (256 bins
    on ``[min, max]``, ``numpy.histogram``'s bin arithmetic, the split of ``_otsu_split``
    with ``numpy.sum``'s pairwise order): the same threshold, bit for bit."""
    bins = 256
    lo_f = v.min()
    hi_f = v.max()
    edges = np.empty(bins + 1)  # numpy.linspace(lo_f, hi_f, bins + 1)
    delta = hi_f - lo_f
    step = delta / bins
    for i in range(bins + 1):
        edges[i] = (i / bins) * delta + lo_f if step == 0 else i * step + lo_f
    edges[bins] = hi_f
    counts = np.zeros(bins, dtype=np.int64)
    for i in range(v.size):  # numpy.histogram's uniform-bin path (every value in range)
        a = v[i]
        k = int(((a - lo_f) / delta) * bins)
        if k == bins:
            k -= 1
        if a < edges[k]:
            k -= 1
        if a >= edges[k + 1] and k != bins - 1:
            k += 1
        counts[k] += 1
    sums = np.empty(bins)
    for k in range(bins):
        sums[k] = counts[k] * (0.5 * (edges[k] + edges[k + 1]))
    n_all = 0.0
    for k in range(bins):
        n_all += counts[k]  # integers: exact in any order
    s_all = _pairwise_sum(sums, 0, bins)
    between = np.empty(bins - 1)
    w0 = 0.0
    s0 = 0.0
    for k in range(bins - 1):
        w0 += counts[k]
        s0 += sums[k]
        w1 = n_all - w0
        if w0 > 0 and w1 > 0:
            d = s0 / w0 - (s_all - s0) / w1
            between[k] = w0 * w1 * (d * d)
        else:
            between[k] = -1.0
    first = 0
    for k in range(bins - 1):
        if between[k] > between[first]:
            first = k
    limit = between[first] * (1.0 - 1e-12)
    run = bins - 1 - first
    for k in range(first, bins - 1):
        if not between[k] >= limit:
            run = k - first
            break
    return edges[first + (run - 1) // 2 + 1]


@njit(cache=True, nogil=True, fastmath=False)
def _crossing_c(x: np.ndarray, y: np.ndarray, i: int, level: float) -> float:  # pragma: no cover
    """:func:`_crossing` compiled (the same operations)."""
    if i <= 0:
        return x[0]
    y0, y1 = y[i - 1], y[i]
    if y1 == y0:
        return x[i]
    return x[i - 1] + (level - y0) / (y1 - y0) * (x[i] - x[i - 1])


@njit(cache=True, nogil=True, fastmath=False)
def _first_run_c(mask: np.ndarray, start: int, min_len: int) -> int:  # pragma: no cover
    """:func:`_first_run` compiled; -1 for None."""
    run = 0
    for i in range(start, mask.size):
        run = run + 1 if mask[i] else 0
        if run == min_len:
            return i - min_len + 1
    return -1


@njit(cache=True, nogil=True, fastmath=False)
def _otsu_above(smooth: np.ndarray, cut: float, surface: float) -> float:  # pragma: no cover
    """Otsu's threshold of the values above ``cut`` (``surface`` without two distinct)."""
    m = 0
    for i in range(smooth.size):
        if smooth[i] > cut:
            m += 1
    above = np.empty(m)
    m = 0
    for i in range(smooth.size):
        if smooth[i] > cut:
            above[m] = smooth[i]
            m += 1
    return _otsu256(above) if m > 1 and above.min() < above.max() else surface


@njit(cache=True, nogil=True, fastmath=False)
def _segment_kernel(
    x: np.ndarray,
    y: np.ndarray,
    n_win: int,
    rho_max_in: float,
    surface_in: float,
    rho_cort_in: float,
    cortical: float,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled (numba)
    """:func:`_segment_layers_numpy` compiled, the same arithmetic: the smoothed profile and
    ``(rho_max, surface, rho_cort, flag, B1, B2, B3, B4)``, NaN for None (NaN ``surface``: no
    cortex; flag 1: no sample reaches the surface level given, for the numpy form to
    answer). The levels given are not NaN."""
    nan = np.nan
    out = np.full(8, nan)
    n = y.size
    size = n_win if n_win % 2 == 1 else n_win + 1
    smooth = _median_nearest(y, size)
    rho_max = rho_max_in if not math.isnan(rho_max_in) else _percentile99(smooth)
    out[0] = rho_max
    if rho_max <= 0 or smooth.max() < cortical:
        return smooth, out
    surface = surface_in if not math.isnan(surface_in) else rho_max / 2
    rho_cort = rho_cort_in
    if math.isnan(rho_cort):
        rho_cort = min(_otsu_above(smooth, 0.05 * rho_max, surface), cortical)
    out[1] = surface
    out[2] = rho_cort
    dense = smooth >= rho_cort
    i_solid = 0
    while smooth[i_solid] < cortical:
        i_solid += 1
    i1 = 0
    for i in range(i_solid, -1, -1):
        if smooth[i] < surface:
            i1 = i + 1
            break
    b1 = _crossing_c(x, smooth, i1, surface)
    i4 = n - 1
    while i4 >= 0 and not smooth[i4] >= surface:
        i4 -= 1
    if i4 < 0:  # a surface level above the profile: the numpy form's error
        out[3] = 1.0
        return smooth, out
    b4 = nan if i4 == n - 1 else _crossing_c(x, smooth, i4 + 1, surface)
    b2 = b3 = nan
    i2 = _first_run_c(~dense, i_solid, n_win)
    if i2 >= 0:
        i3 = _first_run_c(dense, i2, n_win)
        end3 = -1
        if i3 >= 0:
            gap = _first_run_c(~dense, i3, n_win)
            end3 = gap if gap >= 0 else n
        if i3 >= 0 and end3 >= 0 and smooth[i3:end3].max() >= cortical:
            b2 = _crossing_c(x, smooth, i2, rho_cort)
            b3 = _crossing_c(x, smooth, i3, rho_cort)
            if i4 < i3:
                b4 = nan
        elif (
            smooth[i2:].max() >= BONE_BVTV
            and _pairwise_sum(smooth, i2, n - i2) / (n - i2) >= 0.05 * rho_max
        ):
            b2 = _crossing_c(x, smooth, i2, rho_cort)
            b4 = nan
    out[4], out[5], out[6], out[7] = b1, b2, b3, b4
    return smooth, out


def _segment_layers_numpy(
    depth_mm: np.ndarray,
    density: np.ndarray,
    *,
    w_seg_mm: float = 0.3,
    levels: SegmentationLevels | None = None,
) -> tuple[Boundaries, np.ndarray, SegmentationLevels]:
    """:func:`segment_layers` in numpy (the compiled form's oracle; and for a profile
    holding NaN or inf, which the compiled form does not handle)."""
    smooth, n_win = _smoothed(depth_mm, density, w_seg_mm)
    lv = levels or SegmentationLevels()
    cortical = lv.cortical if lv.cortical is not None else CORTICAL_BVTV
    if not (math.isfinite(cortical) and cortical > 0):
        raise InvalidParameters(f"the cortical level must be > 0, got {cortical!r}")
    none = Boundaries(None, None, None, None)
    rho_max = lv.rho_max if lv.rho_max is not None else float(np.percentile(smooth, 99))
    if rho_max <= 0 or smooth.max() < cortical:
        return none, smooth, SegmentationLevels(rho_max, None, None, cortical)
    surface = lv.surface if lv.surface is not None else rho_max / 2
    if lv.rho_cort is not None:
        rho_cort = lv.rho_cort
    else:
        above = smooth[smooth > 0.05 * rho_max]
        distinct = above.size > 1 and above.min() < above.max()
        rho_cort = otsu_threshold(above) if distinct else surface
        rho_cort = min(rho_cort, cortical)
    used = SegmentationLevels(
        rho_max=rho_max, surface=surface, rho_cort=rho_cort, cortical=cortical
    )

    # the first cortex: the first dense run that reaches the cortical level
    dense = smooth >= rho_cort
    solid = np.flatnonzero(smooth >= cortical)
    i_solid = int(solid[0])
    before = np.flatnonzero(smooth[: i_solid + 1] < surface)
    i1 = int(before[-1]) + 1 if before.size else 0
    b1 = _crossing(depth_mm, smooth, i1, surface)
    at_surface = np.flatnonzero(smooth >= surface)
    i4 = int(at_surface[-1])
    b4 = None if i4 == smooth.size - 1 else _crossing(depth_mm, smooth, i4 + 1, surface)

    b2 = b3 = None
    i2 = _first_run(~dense, i_solid, n_win)
    if i2 is not None:
        i3 = _first_run(dense, i2, n_win)
        end3 = None
        if i3 is not None:
            gap = _first_run(~dense, i3, n_win)
            end3 = gap if gap is not None else smooth.size
        if i3 is not None and end3 is not None and smooth[i3:end3].max() >= cortical:
            # a second cortex follows: what lies between is cancellous bone or a marrow canal
            b2 = _crossing(depth_mm, smooth, i2, rho_cort)
            b3 = _crossing(depth_mm, smooth, i3, rho_cort)
            if i4 < i3:
                b4 = None
        elif smooth[i2:].max() >= BONE_BVTV and smooth[i2:].mean() >= 0.05 * rho_max:
            # bone, but no second cortex: cancellous to the end (or out through it)
            b2 = _crossing(depth_mm, smooth, i2, rho_cort)
            b4 = None
        # else: nothing but air after the cortex: a single plate with far surface B4
    return Boundaries(B1=b1, B2=b2, B3=b3, B4=b4), smooth, used


def _mean_between(x: np.ndarray, y: np.ndarray, lo: float, hi: float) -> float:
    if x.dtype == np.float64 and y.dtype == np.float64:  # compiled: the same sum and count
        total, count = _selected_sum(x, y, lo, hi)
        if count:
            return float(total / count)
        return float(np.interp(0.5 * (lo + hi), x, y))
    sel = (x >= lo) & (x < hi)
    if not sel.any():
        return float(np.interp(0.5 * (lo + hi), x, y))
    return float(y[sel].mean())


@njit(cache=True, nogil=True, fastmath=False)
def _selected_sum(
    x: np.ndarray, y: np.ndarray, lo: float, hi: float
) -> tuple[float, int]:  # pragma: no cover - compiled (numba)
    """``y[(x >= lo) & (x < hi)]``'s ``numpy.sum`` (pairwise, the same bits) and count."""
    buf = np.empty(x.size)
    c = 0
    for i in range(x.size):
        if x[i] >= lo and x[i] < hi:
            buf[c] = y[i]
            c += 1
    return (_pairwise_sum(buf, 0, c) if c else 0.0), c


@njit(cache=True, nogil=True, fastmath=False)
def _level_edges(y: np.ndarray, level: float) -> np.ndarray:  # pragma: no cover - compiled
    """``flatnonzero(diff(r_[0, y >= level, 0]))``: where the runs of ``y >= level`` start
    and end (one past their last sample)."""
    out = np.empty(y.size + 1, dtype=np.int64)
    c = 0
    prev = False
    for i in range(y.size + 1):
        cur = i < y.size and y[i] >= level
        if cur != prev:
            out[c] = i
            c += 1
        prev = cur
    return out[:c]


def layers_along(
    depth_mm: np.ndarray,
    smoothed: np.ndarray,
    boundaries: Boundaries,
    *,
    w_seg_mm: float,
) -> tuple[Layer, ...]:
    """The layers a path crosses, in depth order (spec section 11).

    Cortical layers are ``[B1, B2 or B4]`` and ``[B3, B4]``; every other stretch of bone
    (smoothed BV/TV at or above :data:`BONE_BVTV`, bounded by the bone level's crossings or
    by a cortex) is ``cancellous``, or ``marrow`` when its mean BV/TV is below
    :data:`MARROW_BVTV` and it lies between two cortices. Non-cortical stretches shorter
    than ``w_seg_mm`` (the surface ramp of a cortex) are not reported. A layer still open at
    the end of the profile ends there. ``bvtv`` is the mean smoothed BV/TV of the layer.
    """
    x, y = depth_mm, smoothed
    end_all = float(x[-1])
    b = boundaries
    cortices: list[tuple[float, float]] = []
    if b.B1 is not None:
        e1 = b.B2 if b.B2 is not None else (b.B4 if b.B4 is not None else end_all)
        cortices.append((b.B1, e1))
        if b.B3 is not None:
            cortices.append((b.B3, b.B4 if b.B4 is not None else end_all))
    layers = [Layer("cortical", lo, hi, _mean_between(x, y, lo, hi)) for lo, hi in cortices]
    # The stretch between two cortices is inside the bone even where BV/TV is ~0 (a canal).
    blocked = list(cortices)
    inner: list[tuple[float, float]] = []
    if len(cortices) == 2 and cortices[1][0] > cortices[0][1]:
        inner.append((cortices[0][1], cortices[1][0]))
        blocked.append(inner[0])
    # Elsewhere, non-cortical bone is a run of smoothed BV/TV >= BONE_BVTV outside the above.
    if y.dtype == np.float64:
        edges = _level_edges(np.ascontiguousarray(y), BONE_BVTV)
    else:
        edges = np.flatnonzero(np.diff(np.r_[0, (y >= BONE_BVTV).astype(np.int8), 0]))
    for i0, i1 in zip(edges[::2], edges[1::2], strict=True):
        lo = _crossing(x, y, int(i0), BONE_BVTV) if i0 > 0 else float(x[0])
        hi = end_all if i1 >= x.size else _crossing(x, y, int(i1), BONE_BVTV)
        pieces = [(lo, hi)]
        for c_lo, c_hi in blocked:
            cut: list[tuple[float, float]] = []
            for p_lo, p_hi in pieces:
                if c_hi <= p_lo or c_lo >= p_hi:
                    cut.append((p_lo, p_hi))
                    continue
                if p_lo < c_lo:
                    cut.append((p_lo, c_lo))
                if c_hi < p_hi:
                    cut.append((c_hi, p_hi))
            pieces = cut
        inner.extend(pieces)
    for lo, hi in inner:
        if hi - lo < w_seg_mm:
            continue
        mean = _mean_between(x, y, lo, hi)
        between = len(cortices) == 2 and cortices[0][1] - 1e-9 <= lo and hi <= cortices[1][0] + 1e-9
        kind: LayerKind = "marrow" if between and mean < MARROW_BVTV else "cancellous"
        layers.append(Layer(kind, lo, hi, mean))
    layers.sort(key=lambda layer: layer.start_mm)
    return tuple(layers)


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) the kernels of the cylinder query and
    the density profile, for the array types an index may hold: weighted or not, writable
    or read-only (memory-mapped ``.npy`` files). Call once at start-up so that no request
    pays the compilation; later calls cost microseconds."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 4, size=(500, 3)).astype(np.float32)
    w = rng.uniform(0, 1, size=500).astype(np.float32)
    path = ScrewPath((2.0, 2.0, 0.0), (2.0, 2.5, 4.0))
    depth = np.arange(-1.0, 5.0, 0.05)
    for weights in (None, w):
        index = CloudIndex(PointCloud(pts, weights=weights), cell_mm=0.4)
        for writable in (True, False):
            if not writable:  # as services.sweep's memory-mapped index holds them
                for name in ("points_mm", "weights", "cell_keys", "cell_starts"):
                    array = getattr(index, name)
                    if array is not None:
                        array = array.copy()
                        array.setflags(write=False)
                        setattr(index, name, array)
            near = index.points_in_cylinder(path, radius_mm=1.0, s_range_mm=(-2.0, 5.0))
            index.cylinder_profile(
                path, radius_mm=1.0, s_range_mm=(-2.0, 5.0), depth_mm=depth, step_mm=0.05
            )
            density_profile(near, depth, radius_mm=1.0, step_mm=0.05)
    y = np.sin(depth)  # layers_along's kernels
    _level_edges(y, BONE_BVTV)
    _selected_sum(depth, y, 0.0, 1.0)
