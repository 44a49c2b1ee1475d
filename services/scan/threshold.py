"""Otsu's threshold on integer or float intensities, slab by slab."""

from __future__ import annotations

import math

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
