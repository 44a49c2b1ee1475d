"""Otsu's threshold on integer or float intensities, slab by slab, and the two-phase calibration
of grey values to bone volume fractions (spec section 11)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.errors import InvalidScan
from services.scan.volume import _check_finite, _flat_chunks, _numeric_data

#: Integer histograms use one bin per value up to this span, then equal-width groups.
_MAX_INT_SPAN = 1 << 20


def _otsu_split(counts: np.ndarray, sums: np.ndarray) -> int:
    """Index k of the first bin of the upper class maximising the between-class variance."""
    counts = counts.astype(np.float64)
    w0 = np.cumsum(counts)[:-1]
    s0 = np.cumsum(sums)[:-1]
    n, s = counts.sum(), float(np.sum(sums))
    w1 = n - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = w0 * w1 * (s0 / w0 - (s - s0) / w1) ** 2
    between[~((w0 > 0) & (w1 > 0))] = -1.0
    first = int(np.argmax(between))
    # Well-separated classes leave a plateau of equal scores across the empty bins between
    # them; take its middle, so the threshold lies midway in the gap, not at its lower end.
    tied = between[first:] >= between[first] * (1.0 - 1e-12)
    run = int(np.argmin(tied)) if not tied.all() else int(tied.size)
    return first + (run - 1) // 2 + 1


def _int_histogram(
    values: np.ndarray, above: float | None
) -> tuple[np.ndarray, int] | tuple[None, int]:
    """Counts per integer from ``lo`` (returned) upward; ``(None, lo)`` if the span is too big."""
    floor = None if above is None else math.floor(above) + 1
    lo, hi, n = None, None, 0
    for chunk in _flat_chunks(values):
        sel = chunk if floor is None else chunk[chunk >= floor]
        if sel.size:
            n += sel.size
            cmin, cmax = int(sel.min()), int(sel.max())
            lo = cmin if lo is None else min(lo, cmin)
            hi = cmax if hi is None else max(hi, cmax)
    if lo is None or hi is None:
        raise InvalidScan(f"no value above {above:g} to compute an Otsu threshold from")
    if hi - lo + 1 > _MAX_INT_SPAN:
        return None, lo
    hist = np.zeros(hi - lo + 1, dtype=np.int64)
    direct = values.dtype.kind == "u" and hi < _MAX_INT_SPAN
    for chunk in _flat_chunks(values):
        sel = chunk if floor is None else chunk[chunk >= floor]
        if not sel.size:
            continue
        if direct:
            hist += np.bincount(sel, minlength=hi + 1)[lo:]
        else:
            hist += np.bincount(sel.astype(np.int64) - lo, minlength=hi - lo + 1)
    return hist, lo


def otsu_threshold(values: np.ndarray, *, bins: int = 256, above: float | None = None) -> float:
    """Otsu's threshold: the split of the histogram maximising the between-class variance.

    Foreground is ``values >= threshold``. Integer values are binned on whole numbers (one
    bin per value when their span is at most ``bins``, else groups of equal width), so the
    threshold is an integer and class means are exact; float values use ``bins`` equal-width
    bins on ``[min, max]`` and the threshold is a bin edge. Where several splits score the
    same (empty bins between two well-separated classes), the middle one is taken, so the
    threshold lies midway in the gap (scikit-image takes the first, at the gap's lower end).

    Parameters
    ----------
    values : ndarray, any shape
        Intensities (integers or floats, finite).
    bins : int
        Number of histogram bins, >= 2.
    above : float, optional
        Use only the values strictly greater than this (e.g. -200 HU to leave air out).

    Returns
    -------
    float
        The threshold, in the values' units.

    Raises
    ------
    InvalidScan
        No values (above ``above``), NaN, a single intensity level.

    Examples
    --------
    >>> otsu_threshold(np.array([10, 11, 12, 50, 51, 52]))
    31.0
    """
    arr = _numeric_data(np.asarray(values), "values")
    if not (isinstance(bins, int | np.integer) and bins >= 2):
        raise InvalidScan(f"bins must be an integer >= 2, got {bins!r}")
    if arr.size == 0:
        raise InvalidScan("no values to compute an Otsu threshold from")
    if above is not None and not math.isfinite(above):
        raise InvalidScan(f"above must be finite, got {above!r}")
    if arr.dtype.kind in "iu":
        hist, lo = _int_histogram(arr, above)
        if hist is not None:
            span = hist.size
            width = -(-span // bins)
            groups = -(-span // width)
            padded = np.zeros(groups * width, dtype=np.float64)
            padded[:span] = hist
            level = lo + np.arange(groups * width, dtype=np.float64)
            counts = padded.reshape(groups, width).sum(axis=1)
            sums = (padded * level).reshape(groups, width).sum(axis=1)
            if groups < 2:
                raise InvalidScan(
                    f"all values equal {lo}; Otsu needs two intensity levels, give a threshold"
                )
            return float(lo + _otsu_split(counts, sums) * width)
    _check_finite(arr, "values")
    lo_f, hi_f = math.inf, -math.inf
    for chunk in _flat_chunks(arr):
        sel = chunk if above is None else chunk[chunk > above]
        if sel.size:
            lo_f, hi_f = min(lo_f, float(sel.min())), max(hi_f, float(sel.max()))
    if lo_f > hi_f:
        raise InvalidScan(f"no value above {above:g} to compute an Otsu threshold from")
    if lo_f == hi_f:
        raise InvalidScan(
            f"all values equal {lo_f:g}; Otsu needs two intensity levels, give a threshold"
        )
    counts_i = np.zeros(bins, dtype=np.int64)
    edges = np.linspace(lo_f, hi_f, bins + 1)
    for chunk in _flat_chunks(arr):
        sel = chunk if above is None else chunk[chunk > above]
        counts_i += np.histogram(sel, bins=bins, range=(lo_f, hi_f))[0]
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = _otsu_split(counts_i, counts_i * centres)
    return float(edges[k])


# --------------------------------------------------------------------------------------------
# Bone volume fraction (spec section 11)
# --------------------------------------------------------------------------------------------

#: HU calibration of a clinical CT (spec section 11): marrow, fat and soft tissue (about
#: -100..100 HU) map to 0, dense cortical bone to 1. 1700 HU is the middle of the 1500-2000 HU
#: range of compact bone; below 100 HU nothing is mineralised bone.
HU_BONE_FRACTION_0 = 100.0
HU_BONE_FRACTION_1 = 1700.0

#: Voxels whose bone volume fraction is below this are left out of the cloud (memory).
MIN_BONE_FRACTION = 0.1


@dataclass(frozen=True)
class Calibration:
    """Grey value -> bone volume fraction: ``phi = clip((v - low) / (high - low), 0, 1)``.

    Attributes
    ----------
    low, high : float
        The levels of ``phi = 0`` (background, marrow) and ``phi = 1`` (mineralised bone), in
        the volume's units (``units``).
    units : {"raw", "HU"}
    source : str
        Where the levels come from, in words (for the scan's answer).
    min_fraction : float
        Voxels with ``phi`` below this were dropped.
    """

    low: float
    high: float
    units: str
    source: str
    min_fraction: float = MIN_BONE_FRACTION

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high) and self.high > self.low):
            raise InvalidScan(
                f"bone fraction levels must be finite with high > low, got low={self.low!r}, "
                f"high={self.high!r}"
            )
        if not (math.isfinite(self.min_fraction) and 0 < self.min_fraction < 1):
            raise InvalidScan(f"min_fraction must lie in (0, 1), got {self.min_fraction!r}")

    @property
    def cutoff(self) -> float:
        """Grey value at ``phi = min_fraction``: the lowest value kept."""
        return self.low + self.min_fraction * (self.high - self.low)

    def fraction(self, values: np.ndarray) -> np.ndarray:
        """``phi`` of ``values`` (float32, clipped to [0, 1])."""
        out = np.asarray(values, dtype=np.float32) - np.float32(self.low)
        out *= np.float32(1.0 / (self.high - self.low))
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def as_dict(self) -> dict[str, float | str]:
        return {
            "low": self.low,
            "high": self.high,
            "units": self.units,
            "source": self.source,
            "min_fraction": self.min_fraction,
        }


def class_means(
    values: np.ndarray, split: float, *, above: float | None = None
) -> tuple[float, float]:
    """Mean of the values below ``split`` and of those at or above it (Otsu's two classes).

    ``above``: use only the values strictly greater than this. Raises InvalidScan when a
    class is empty.
    """
    n0 = n1 = 0
    s0 = s1 = 0.0
    for chunk in _flat_chunks(np.asarray(values)):
        sel = chunk if above is None else chunk[chunk > above]
        hi = sel >= split
        c1 = int(np.count_nonzero(hi))
        n1 += c1
        n0 += sel.size - c1
        t1 = float(sel[hi].sum(dtype=np.float64))
        s1 += t1
        s0 += float(sel.sum(dtype=np.float64)) - t1
    if n0 == 0 or n1 == 0:
        raise InvalidScan(
            f"the split {split:g} leaves one class empty: give the bone fraction levels"
        )
    return s0 / n0, s1 / n1


def two_phase_calibration(
    data: np.ndarray,
    *,
    units: str,
    threshold: float | None = None,
    levels: tuple[float, float] | None = None,
    min_fraction: float = MIN_BONE_FRACTION,
    hu_floor: float = -200.0,
) -> Calibration:
    """The calibration of a volume (spec section 11), in the order of precedence:

    1. ``levels = (low, high)`` given: used as they are ("given").
    2. ``threshold`` given: the two class means on either side of it (for HU, among the voxels
       above ``hu_floor`` only, leaving the air out).
    3. A CT in HU: the linear map ``HU_BONE_FRACTION_0`` (100 HU) -> 0,
       ``HU_BONE_FRACTION_1`` (1700 HU) -> 1.
    4. Otherwise (Micro-CT grey values): the means of Otsu's two classes. Before clipping,
       the mean bone fraction of the volume then equals the fraction of voxels in Otsu's
       bone class (the mixture's mean is ``w0 m0 + w1 m1``), so BV/TV agrees with the usual
       binarised value; clipping (bone brighter than its class mean, marrow darker than
       its own) moves it by a few hundredths.
    """
    if levels is not None:
        low, high = (float(v) for v in levels)
        return Calibration(low, high, units, "given levels", min_fraction)
    above = hu_floor if units == "HU" else None
    if threshold is not None:
        t = float(threshold)
        if not math.isfinite(t):
            raise InvalidScan(f"threshold must be finite, got {threshold!r}")
        low, high = class_means(data, t, above=above)
        return Calibration(
            low,
            high,
            units,
            f"means of the two classes split at the given threshold {t:g}",
            min_fraction,
        )
    if units == "HU":
        return Calibration(
            HU_BONE_FRACTION_0,
            HU_BONE_FRACTION_1,
            "HU",
            f"CT linear map: {HU_BONE_FRACTION_0:g} HU (marrow, soft tissue) -> 0, "
            f"{HU_BONE_FRACTION_1:g} HU (dense cortical bone) -> 1",
            min_fraction,
        )
    t = otsu_threshold(data)
    low, high = class_means(data, t)
    return Calibration(
        low, high, units, f"means of Otsu's two classes (split at {t:g})", min_fraction
    )
