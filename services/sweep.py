"""Trajectory sweep: candidate screw paths around a plan, each simulated and judged (issue 18.4).

Candidates
    The plan's path ``E -> T`` (axis ``u``, length ``L``) meets the bone surface at
    ``S0 = E + B1 u`` (its simulated first boundary). Candidate ``k`` goes through
    ``Q_k = S0 + offset_k`` (``offset_k`` in the plane through ``S0`` perpendicular to ``u``,
    ``|offset_k| <= radius_mm``) along ``u_k`` (within ``cone_deg`` of ``u``); its entry is
    ``Q_k - B1 u_k`` and its length ``L``, so every candidate keeps the plan's standoff and
    depth behind the surface. Offsets are uniform on the disk and directions uniform in solid
    angle on the cone's cap, from the first ``n`` points of an unscrambled 4-D Halton
    sequence: the same plan gives the same candidates everywhere, and candidate 0 (the
    sequence's first point, zero offset and tilt) is the plan itself. Where the bone surface
    is not flat, ``Q_k`` is not on it: each candidate reports its own simulated surface point
    (``surface_entry_mm``), and a candidate that starts inside bone says so in its verdict.

Each candidate
    ``force.simulate`` with the plan's options, the predicted switches of the noise-free
    recognizer and ``services.safety.safety_verdict`` for the plan's ``stop_at`` and debounce.
    Reported: the verdict and its reasons, the cortical purchase ``h_p1 + h_p2`` (mm of cortex
    along the path a screw holds in), the threshold margins (for each eq. 6 threshold, the
    smaller of its distances to the two force levels it separates, N: how much force error
    the recognition of that switch tolerates), the predicted stop depth and the margin to the
    far surface.

Ranking
    Feasible candidates only, best first: larger cortical purchase (in 0.1 mm bins), then a
    larger smallest threshold margin among the switches up to the stop (0.1 N bins), then a
    larger margin to the far surface (0.1 mm bins; not for a stop at the exit), then closer
    to the plan (``|offset| / radius + tilt / cone``), then the candidate number.

Where it runs
    ``sweep(..., executor=None)`` evaluates in the calling process; with any
    ``concurrent.futures.Executor`` (a local ``ProcessPoolExecutor``, or a Dask
    ``Client.get_executor()``), chunks of candidates are evaluated there. The index travels as
    :class:`IndexFiles`, a directory of ``.npy`` files the workers memory-map (each worker
    opens it once), so a 30 M point cloud is not pickled per chunk; the workers must see that
    directory (a shared file system for a cluster). Each candidate's numbers depend only on
    the candidate, so every executor, chunk size and order gives identical results.

Order and chunks
    The candidates are evaluated in a locality order (:func:`locality_order`, a Z-order of
    where each line crosses the plan's surface plane and its target plane), cut into
    contiguous chunks: neighbouring candidates, whose cylinders overlap, run one after
    another in the same worker and read points that are still in its caches. The chunks
    shrink towards the end (:func:`chunk_sizes`) so that no worker is left with a long last
    chunk while the others idle. The result is in candidate order whatever the order of
    evaluation.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.stats import qmc

from services.errors import DomainError, InvalidParameters
from services.force import Material, SimulationResult, simulate
from services.geometry import Drill, ScrewPath, orthonormal_frame
from services.path import CloudIndex, SegmentationLevels
from services.prediction import predict_switch_positions
from services.recognizer import RecognizerSettings
from services.safety import safety_verdict

__all__ = [
    "MAX_CANDIDATES",
    "MAX_CONE_DEG",
    "MAX_RADIUS_MM",
    "IndexFiles",
    "SimulationOptions",
    "SweepCandidate",
    "SweepResult",
    "candidate_paths",
    "chunk_sizes",
    "evaluate_path",
    "locality_order",
    "load_index_files",
    "rank_candidates",
    "sweep",
    "write_index_files",
]

MAX_CANDIDATES = 100_000
"""Most candidates one sweep accepts in the core (the web API allows fewer)."""
MAX_RADIUS_MM = 20.0
"""Largest entry radius (mm)."""
MAX_CONE_DEG = 45.0
"""Largest cone half-angle (deg)."""


# --- options and results ------------------------------------------------------------------


@dataclass(frozen=True)
class SimulationOptions:
    """The plan's simulation and recognition options, applied to every candidate.

    The fields are those of :func:`services.force.simulate` (None: from the scan) and the
    recognizer settings whose ``stop_at`` and ``debounce_s`` the verdict uses.
    """

    drill: Drill = field(default_factory=Drill)
    material: Material = field(default_factory=Material)
    step_mm: float | None = None
    w_seg_mm: float | None = None
    a: float = 0.5
    layer_rule: Literal["point", "tip"] = "point"
    k1: float = 0.5
    k2: float = 0.3
    x_start_mm: float = -1.0
    overrun_mm: float = 2.0
    spacing_mm: tuple[float, float, float] | None = None
    levels: SegmentationLevels | None = None
    recognizer: RecognizerSettings = field(default_factory=RecognizerSettings)

    @property
    def stop_at(self) -> int | None:
        return self.recognizer.stop_at


@dataclass(frozen=True)
class SweepCandidate:
    """One candidate path and how it would drill.

    Attributes
    ----------
    number : int
        Position in the candidate sequence (0 is the plan).
    entry_mm, target_mm : (float, float, float)
        The candidate's path in the image frame (mm).
    offset_mm : (float, float)
        Offset of its line from the plan's surface point, in the plan's frame ``(e1, e2)``
        (mm) of :attr:`SweepResult.frame`: the coordinates of the map around the entry.
    tilt_deg, tilt_azimuth_deg : float
        Angle between its axis and the plan's (deg), and the azimuth of the tilt from
        ``e1`` towards ``e2`` (deg).
    surface_entry_mm : (float, float, float) or None
        Where it meets the bone surface (its ``B1``), None without a first cortex.
    stop_feasible : bool
    reasons : tuple of str
        Why the automatic stop cannot work (plain sentences), empty when feasible.
    h_p1_mm, h_p2_mm : float or None
        Cortical thicknesses along the path (mm), None for a missing cortex.
    cortical_purchase_mm : float or None
        ``h_p1 + h_p2`` over the cortices found (mm), None when there is none.
    margin_th1_n .. margin_th4_n : float or None
        Threshold margins (N): ``min(f_th1, f_peak1 - f_th1)``, ``min(f_peak1 - f_th2,
        f_th2 - f_s)``, ``min(f_peak2 - f_th3, f_th3 - f_s)``, ``min(f_th4, f_peak2 - f_th4)``;
        None when a threshold or a force it separates is missing.
    predicted_switch_mm : dict
        ``P_s2..P_s5`` (mm) of the noise-free recognizer, None for a state not reached.
    stop_depth_mm : float or None
        Predicted tip depth at STOP (mm along the candidate, 0 at its entry).
    margin_to_far_surface_mm : float or None
        Far surface minus the stop depth (mm).
    """

    number: int
    entry_mm: tuple[float, float, float]
    target_mm: tuple[float, float, float]
    offset_mm: tuple[float, float]
    tilt_deg: float
    tilt_azimuth_deg: float
    surface_entry_mm: tuple[float, float, float] | None
    stop_feasible: bool
    reasons: tuple[str, ...]
    h_p1_mm: float | None
    h_p2_mm: float | None
    cortical_purchase_mm: float | None
    margin_th1_n: float | None
    margin_th2_n: float | None
    margin_th3_n: float | None
    margin_th4_n: float | None
    predicted_switch_mm: dict[str, float | None]
    stop_depth_mm: float | None
    margin_to_far_surface_mm: float | None

    @property
    def offset_norm_mm(self) -> float:
        return math.hypot(*self.offset_mm)

    def as_dict(self) -> dict[str, object]:
        return {
            "number": self.number,
            "entry_mm": list(self.entry_mm),
            "target_mm": list(self.target_mm),
            "offset_mm": list(self.offset_mm),
            "tilt_deg": self.tilt_deg,
            "tilt_azimuth_deg": self.tilt_azimuth_deg,
            "surface_entry_mm": None
            if self.surface_entry_mm is None
            else list(self.surface_entry_mm),
            "stop_feasible": self.stop_feasible,
            "reasons": list(self.reasons),
            "h_p1_mm": self.h_p1_mm,
            "h_p2_mm": self.h_p2_mm,
            "cortical_purchase_mm": self.cortical_purchase_mm,
            "margin_th1_n": self.margin_th1_n,
            "margin_th2_n": self.margin_th2_n,
            "margin_th3_n": self.margin_th3_n,
            "margin_th4_n": self.margin_th4_n,
            "predicted_switch_mm": dict(self.predicted_switch_mm),
            "stop_depth_mm": self.stop_depth_mm,
            "margin_to_far_surface_mm": self.margin_to_far_surface_mm,
        }


@dataclass(frozen=True)
class SweepResult:
    """All candidates of a sweep and the ranking of the feasible ones.

    Attributes
    ----------
    candidates : tuple of SweepCandidate
        In candidate order (``candidates[0]`` is the plan).
    ranking : tuple of int
        Candidate numbers of the feasible ones, best first (see the module docstring).
    surface_point_mm : (float, float, float)
        ``S0``, the plan's surface point the offsets are measured from.
    frame : tuple of three (float, float, float)
        ``(e1, e2, u)``: the map's axes and the plan's axis, image frame.
    radius_mm, cone_deg : float
    warnings : tuple of str
        Plain sentences (the plan's path meets no cortex, nothing feasible...).
    """

    candidates: tuple[SweepCandidate, ...]
    ranking: tuple[int, ...]
    surface_point_mm: tuple[float, float, float]
    frame: tuple[tuple[float, float, float], ...]
    radius_mm: float
    cone_deg: float
    warnings: tuple[str, ...] = ()

    @property
    def best(self) -> SweepCandidate | None:
        return self.candidates[self.ranking[0]] if self.ranking else None

    @property
    def n_feasible(self) -> int:
        return len(self.ranking)


# --- the index as memory-mapped files -----------------------------------------------------


@dataclass(frozen=True)
class IndexFiles:
    """A directory holding a :class:`CloudIndex` as ``.npy`` files (:func:`write_index_files`)."""

    directory: str


def write_index_files(index: CloudIndex, directory: str | os.PathLike[str]) -> IndexFiles:
    """Save ``index`` as one ``.npy`` file per array under ``directory`` (created, atomically).

    A directory that already holds a complete index is kept as it is (an index never
    changes for a scan). Workers open it with :func:`load_index_files`, memory-mapped.
    """
    target = Path(directory)
    if (target / "points_mm.npy").is_file():
        return IndexFiles(str(target))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=target.name + ".", dir=target.parent))
    for name, array in index.to_arrays().items():
        np.save(tmp / f"{name}.npy", np.asarray(array), allow_pickle=False)
    try:
        tmp.rename(target)
    except OSError:  # another process wrote it first: keep theirs
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    return IndexFiles(str(target))


def load_index_files(files: IndexFiles) -> CloudIndex:
    """The index saved under ``files.directory``, its large arrays memory-mapped read-only.

    One process opens a directory once (an LRU of four); later calls return the same index.
    """
    points = Path(files.directory) / "points_mm.npy"
    if not points.is_file():
        raise InvalidParameters(f"no saved cloud index in {files.directory!r}")
    return _load_index(str(Path(files.directory).resolve()), points.stat().st_mtime_ns)


_MAPPED_BYTES = 4096
"""Arrays of at least a page are memory-mapped; smaller ones (the grid's origin and shape,
the scalars) are read into memory: mapped, these read-only arrays made numba compile
another kernel variant in the first simulation on a mapped index (1.6-1.9 s, once per
machine while numba's on-disk cache keeps it)."""


@lru_cache(maxsize=4)
def _load_index(directory: str, mtime_ns: int) -> CloudIndex:
    del mtime_ns  # part of the cache key only: a rewritten directory is opened again
    arrays = {}
    for f in sorted(Path(directory).glob("*.npy")):
        a = np.load(f, mmap_mode="r", allow_pickle=False)
        arrays[f.stem] = a if a.nbytes >= _MAPPED_BYTES else np.array(a)
    return CloudIndex.from_arrays(arrays)


IndexSource = CloudIndex | IndexFiles


def _index_of(source: IndexSource) -> CloudIndex:
    return source if isinstance(source, CloudIndex) else load_index_files(source)


# --- candidates ---------------------------------------------------------------------------


def _check(name: str, value: float, low: float, high: float) -> float:
    if not (math.isfinite(value) and low <= value <= high):
        raise InvalidParameters(f"{name} must lie in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def _check_extent(radius_mm: float, cone_deg: float, n_candidates: int) -> tuple[float, float]:
    radius_mm = _check("radius_mm", radius_mm, 0.0, MAX_RADIUS_MM)
    cone_deg = _check("cone_deg", cone_deg, 0.0, MAX_CONE_DEG)
    if isinstance(n_candidates, bool) or not isinstance(n_candidates, int | np.integer):
        raise InvalidParameters(f"n_candidates must be an integer, got {n_candidates!r}")
    if not 1 <= n_candidates <= MAX_CANDIDATES:
        raise InvalidParameters(
            f"n_candidates must lie in [1, {MAX_CANDIDATES}], got {n_candidates!r}"
        )
    return radius_mm, cone_deg


def candidate_paths(
    path: ScrewPath,
    *,
    surface_depth_mm: float,
    radius_mm: float,
    cone_deg: float,
    n_candidates: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidate entries and targets around ``path`` (see the module docstring).

    Parameters
    ----------
    path : ScrewPath
        The plan's path.
    surface_depth_mm : float
        Depth of the plan's surface point ``S0`` along ``path`` (its ``B1``, mm).
    radius_mm : float
        Largest offset of a candidate's line from ``S0`` in the plane perpendicular to the
        plan (mm).
    cone_deg : float
        Largest angle between a candidate's axis and the plan's (deg).
    n_candidates : int
        How many (candidate 0 is the plan).

    Returns
    -------
    entries_mm, targets_mm : ndarray, shape (n, 3)
    offsets_mm : ndarray, shape (n, 2)
        Offsets in the plan's frame ``(e1, e2)`` (mm).
    tilts_deg : ndarray, shape (n, 2)
        Tilt angle and its azimuth (deg).
    """
    radius_mm, cone_deg = _check_extent(radius_mm, cone_deg, n_candidates)
    if not math.isfinite(surface_depth_mm):
        raise InvalidParameters(f"surface_depth_mm must be finite, got {surface_depth_mm!r}")
    h = qmc.Halton(d=4, scramble=False).random(int(n_candidates))
    e1, e2, u = orthonormal_frame(path.axis)
    r = radius_mm * np.sqrt(h[:, 0])
    phi = 2 * np.pi * h[:, 1]
    offsets = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    cos_max = math.cos(math.radians(cone_deg))
    cos_t = 1.0 - h[:, 2] * (1.0 - cos_max)
    sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, 1.0))
    az = 2 * np.pi * h[:, 3]
    axes = (
        cos_t[:, None] * u + (sin_t * np.cos(az))[:, None] * e1 + (sin_t * np.sin(az))[:, None] * e2
    )
    s0 = path.point_at(surface_depth_mm)
    through = s0 + offsets[:, :1] * e1 + offsets[:, 1:] * e2
    entries = through - surface_depth_mm * axes
    targets = entries + path.length_mm * axes
    tilts = np.column_stack([np.degrees(np.arccos(np.clip(cos_t, -1.0, 1.0))), np.degrees(az)])
    # candidate 0 is the plan exactly, not a rounding of it
    entries[0], targets[0] = path.entry, path.target
    return entries, targets, offsets, tilts


def _morton_key(q: np.ndarray, bits: int) -> np.ndarray:
    """Z-order key of integer coordinates ``q`` (n, d), ``bits`` bits each (d * bits <= 64)."""
    key = np.zeros(q.shape[0], dtype=np.uint64)
    d = q.shape[1]
    for b in range(bits - 1, -1, -1):
        for j in range(d):
            key = (key << np.uint64(1)) | ((q[:, j] >> np.uint64(b)) & np.uint64(1))
    return key


def locality_order(
    entries_mm: np.ndarray, targets_mm: np.ndarray, path: ScrewPath, *, surface_depth_mm: float
) -> np.ndarray:
    """An evaluation order of the candidates that keeps neighbours together.

    Each candidate line is described by where it crosses the plane through the plan's
    surface point ``S0`` and the plane through its target, both perpendicular to the plan's
    axis (4 coordinates in the plan's frame ``(e1, e2)``, mm); the candidates are sorted by
    the Z-order (Morton) key of these coordinates on a 2^16 grid over their range. Lines
    close in this order have close cylinders, which read mostly the same points.

    Returns
    -------
    ndarray of int, shape (n,)
        A permutation of ``range(n)`` (ties: candidate order).
    """
    entries, targets = np.asarray(entries_mm, float), np.asarray(targets_mm, float)
    e1, e2, u = orthonormal_frame(path.axis)
    axes = targets - entries
    along = (entries - path.entry) @ u
    step = axes @ u  # > 0: the lines are within 45 deg of the plan's axis
    coords = []
    for s in (surface_depth_mm, path.length_mm):
        t = (s - along) / np.where(np.abs(step) > 1e-12, step, 1.0)
        p = entries + t[:, None] * axes - path.entry  # each line's point at plan depth s
        coords += [p @ e1, p @ e2]
    c = np.column_stack(coords)
    lo, span = c.min(axis=0), np.ptp(c, axis=0)
    q = np.floor((c - lo) / np.where(span > 0, span, 1.0) * 65535.0).astype(np.uint64)
    return np.argsort(_morton_key(q, 16), kind="stable")


def chunk_sizes(n: int, chunk_size: int) -> list[int]:
    """Sizes of the chunks ``n`` candidates are cut into: ``chunk_size`` each, then smaller
    towards the end (an eighth of what remains, at least ``chunk_size / 8``), so the last
    tasks are short and the workers finish together."""
    sizes: list[int] = []
    floor = max(1, -(-chunk_size // 8))
    left = n
    while left > 0:
        size = min(left, chunk_size, max(floor, -(-left // 8)))
        sizes.append(size)
        left -= size
    return sizes


# --- one candidate ------------------------------------------------------------------------


def evaluate_path(
    index: CloudIndex, path: ScrewPath, options: SimulationOptions
) -> tuple[SimulationResult, dict[str, float | None]]:
    """Simulate ``path`` with ``options`` and predict its switch positions."""
    result = simulate(
        index,
        path,
        drill=options.drill,
        material=options.material,
        step_mm=options.step_mm,
        a=options.a,
        layer_rule=options.layer_rule,
        k1=options.k1,
        k2=options.k2,
        x_start_mm=options.x_start_mm,
        overrun_mm=options.overrun_mm,
        w_seg_mm=options.w_seg_mm,
        levels=options.levels,
        spacing_mm=options.spacing_mm,
    )
    predicted = predict_switch_positions(result, settings=options.recognizer)
    return result, predicted


def _opt(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _margins(result: SimulationResult) -> tuple[float | None, ...]:
    th, key = result.thresholds, result.key
    if th is None or key.f_s is None:
        return (None, None, None, None)
    f_s, p1, p2 = key.f_s, key.f_peak1, key.f_peak2
    m1 = None if p1 is None else min(th.f_th1, p1 - th.f_th1)
    m2 = None if p1 is None else min(p1 - th.f_th2, th.f_th2 - f_s)
    m3 = None if p2 is None else min(p2 - th.f_th3, th.f_th3 - f_s)
    m4 = None if p2 is None else min(th.f_th4, p2 - th.f_th4)
    return (_opt(m1), _opt(m2), _opt(m3), _opt(m4))


def _xyz(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _candidate(
    index: CloudIndex,
    number: int,
    entry: np.ndarray,
    target: np.ndarray,
    offset: np.ndarray,
    tilt: np.ndarray,
    options: SimulationOptions,
) -> SweepCandidate:
    path = ScrewPath(_xyz(entry), _xyz(target))
    common = {
        "number": number,
        "entry_mm": path.entry_mm,
        "target_mm": path.target_mm,
        "offset_mm": (float(offset[0]), float(offset[1])),
        "tilt_deg": float(tilt[0]),
        "tilt_azimuth_deg": float(tilt[1]),
    }
    try:
        result, predicted = evaluate_path(index, path, options)
        verdict = safety_verdict(
            result,
            predicted,
            stop_at=options.stop_at,
            debounce_s=options.recognizer.debounce_s,
        )
    except DomainError as exc:  # a candidate the core refuses is not feasible, for that reason
        return SweepCandidate(
            **common,  # type: ignore[arg-type]
            surface_entry_mm=None,
            stop_feasible=False,
            reasons=(f"This path cannot be simulated: {exc}",),
            h_p1_mm=None,
            h_p2_mm=None,
            cortical_purchase_mm=None,
            margin_th1_n=None,
            margin_th2_n=None,
            margin_th3_n=None,
            margin_th4_n=None,
            predicted_switch_mm={},
            stop_depth_mm=None,
            margin_to_far_surface_mm=None,
        )
    key, b1 = result.key, result.boundaries.B1
    cortices = [v for v in (key.h_p1, key.h_p2) if v is not None]
    m1, m2, m3, m4 = _margins(result)
    return SweepCandidate(
        **common,  # type: ignore[arg-type]
        surface_entry_mm=None if b1 is None else _xyz(path.point_at(b1)),
        stop_feasible=verdict.stop_feasible,
        reasons=verdict.reasons,
        h_p1_mm=_opt(key.h_p1),
        h_p2_mm=_opt(key.h_p2),
        cortical_purchase_mm=float(sum(cortices)) if cortices else None,
        margin_th1_n=m1,
        margin_th2_n=m2,
        margin_th3_n=m3,
        margin_th4_n=m4,
        predicted_switch_mm={k: _opt(v) for k, v in predicted.items()},
        stop_depth_mm=_opt(verdict.stop_depth_mm),
        margin_to_far_surface_mm=_opt(verdict.margin_to_far_surface_mm),
    )


def _evaluate_chunk(
    source: IndexSource,
    numbers: np.ndarray,
    entries: np.ndarray,
    targets: np.ndarray,
    offsets: np.ndarray,
    tilts: np.ndarray,
    options: SimulationOptions,
) -> list[SweepCandidate]:
    """Evaluate a chunk of candidates (runs in a worker)."""
    index = _index_of(source)
    return [
        _candidate(index, int(k), entries[i], targets[i], offsets[i], tilts[i], options)
        for i, k in enumerate(numbers)
    ]


# --- ranking and the sweep ----------------------------------------------------------------


def _bin(value: float | None, width: float) -> float:
    return -math.inf if value is None else math.floor(value / width + 1e-9)


def rank_candidates(
    candidates: Sequence[SweepCandidate],
    *,
    stop_at: int | None,
    radius_mm: float,
    cone_deg: float,
) -> tuple[int, ...]:
    """Numbers of the feasible candidates, best first (the rule of the module docstring)."""
    relevant = {3: 2, 4: 3, 5: 4}.get(stop_at or 0, 4)

    def key(c: SweepCandidate) -> tuple[float, ...]:
        margins = [c.margin_th1_n, c.margin_th2_n, c.margin_th3_n, c.margin_th4_n][:relevant]
        smallest = (
            None if any(m is None for m in margins) else min(m for m in margins if m is not None)
        )
        far = None if stop_at == 5 else c.margin_to_far_surface_mm
        closeness = (c.offset_norm_mm / radius_mm if radius_mm > 0 else 0.0) + (
            c.tilt_deg / cone_deg if cone_deg > 0 else 0.0
        )
        return (
            -_bin(c.cortical_purchase_mm, 0.1),
            -_bin(smallest, 0.1),
            -_bin(far, 0.1) if stop_at != 5 else 0.0,
            closeness,
            float(c.number),
        )

    return tuple(c.number for c in sorted((c for c in candidates if c.stop_feasible), key=key))


def _plan_surface(
    source: IndexSource, path: ScrewPath, options: SimulationOptions
) -> tuple[float, list[str]]:
    """Depth of the plan's surface point ``S0`` along its path, and what to warn about."""
    result, _ = evaluate_path(_index_of(source), path, options)
    if result.boundaries.B1 is not None:
        return float(result.boundaries.B1), []
    if result.layers:
        msg = (
            "The plan's path meets no cortex: the candidates are placed around where it "
            "first meets bone."
        )
        return float(result.layers[0].start_mm), [msg]
    return 0.0, ["The plan's path does not meet bone: the candidates are placed around its entry."]


def sweep(
    source: IndexSource,
    path: ScrewPath,
    *,
    options: SimulationOptions | None = None,
    radius_mm: float = 2.0,
    cone_deg: float = 10.0,
    n_candidates: int = 1000,
    executor: Executor | None = None,
    chunk_size: int = 50,
) -> SweepResult:
    """Evaluate candidate trajectories around ``path`` and rank the feasible ones.

    Parameters
    ----------
    source : CloudIndex or IndexFiles
        The scan's index; pass :class:`IndexFiles` with an ``executor`` so the workers
        memory-map it instead of receiving a pickled copy per chunk.
    path : ScrewPath
        The plan's path.
    options : SimulationOptions, optional
        The plan's simulation and recognition options.
    radius_mm, cone_deg, n_candidates
        Entry radius (mm), cone half-angle (deg) and number of candidates (see
        :func:`candidate_paths`).
    executor : concurrent.futures.Executor, optional
        Where the chunks run; None: in this process.
    chunk_size : int
        Most candidates per task (the last tasks are smaller: :func:`chunk_sizes`).

    Returns
    -------
    SweepResult

    Examples
    --------
    >>> from services.phantom import PhantomSpec, make_phantom
    >>> from services.scan import volume_to_cloud
    >>> ph = make_phantom(PhantomSpec(voxel_mm=0.1, lateral_mm=5.0))
    >>> res = sweep(CloudIndex(volume_to_cloud(ph.volume)), ph.default_path(), n_candidates=8)
    >>> len(res.candidates), res.candidates[0].tilt_deg
    (8, 0.0)
    """
    options = options or SimulationOptions()
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise InvalidParameters(f"chunk_size must be an integer >= 1, got {chunk_size!r}")
    _check_extent(radius_mm, cone_deg, n_candidates)
    if executor is None:
        surface, warnings = _plan_surface(_index_of(source), path, options)
    else:  # the plan's own simulation runs there too: the caller's process only waits
        surface, warnings = executor.submit(_plan_surface, source, path, options).result()
    entries, targets, offsets, tilts = candidate_paths(
        path,
        surface_depth_mm=surface,
        radius_mm=radius_mm,
        cone_deg=cone_deg,
        n_candidates=n_candidates,
    )
    order = locality_order(entries, targets, path, surface_depth_mm=surface)
    bounds = np.cumsum([0, *chunk_sizes(len(order), chunk_size)])
    chunks = [order[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    evaluated: list[SweepCandidate] = []
    if executor is None:
        for c in chunks:
            evaluated.extend(
                _evaluate_chunk(source, c, entries[c], targets[c], offsets[c], tilts[c], options)
            )
    else:
        futures = [
            executor.submit(
                _evaluate_chunk, source, c, entries[c], targets[c], offsets[c], tilts[c], options
            )
            for c in chunks
        ]
        for fut in futures:
            evaluated.extend(fut.result())
    candidates = sorted(evaluated, key=lambda c: c.number)
    ranking = rank_candidates(
        candidates, stop_at=options.stop_at, radius_mm=radius_mm, cone_deg=cone_deg
    )
    if not ranking:
        warnings.append(
            "No candidate within the radius and the cone lets the automatic stop work: "
            "plan this screw by hand or widen the search."
        )
    e1, e2, u = orthonormal_frame(path.axis)
    return SweepResult(
        candidates=tuple(candidates),
        ranking=ranking,
        surface_point_mm=_xyz(path.point_at(surface)),
        frame=(_xyz(e1), _xyz(e2), _xyz(u)),
        radius_mm=float(radius_mm),
        cone_deg=float(cone_deg),
        warnings=tuple(warnings),
    )
