"""Least-squares identification of the material parameters from measured thrust (paper eq. 4).

Spec section 7 of ``drilling-model.md``. With the ratio ``a`` of eq. 1 fixed, the simulated
thrust is linear in the five parameters ``(K_p1, K_s, K_p2, E_p1, E_p2)``::

    F = a 0.5 D sin(beta/2) (K_p1 A1 + K_s As + K_p2 A2)                 (point rule)
      + (1 - a) (pi/2) tan(beta/2) d^2 (E_p1 [tip in c1] + E_p2 [tip in c2])

with ``K`` the ``K_area`` (N/mm^2), ``A*`` the bone cross-section removed per mm of feed in each
layer (mm^2, ``SimulationResult.area_removed_mm2``: spec section 11) and ``d``
the indentation (``SimulationResult.indentation_mm``). Under the tip rule the K of the tip's
layer multiplies the total N, so the K columns are ``N_total [tip in layer]``. These five
*design columns* depend only on the cloud, the path and the drill, not on the material, so a
simulation of the planned path with any material gives them. A measured curve ``(x_j, f_j)``
comes at its own depths; each column is interpolated linearly at ``x_j``, which is exactly how
the model's thrust is read between simulation steps (the wrench simulator does the same).

Fit, bounded linear least squares (``K, E >= 0``, :func:`scipy.optimize.lsq_linear`):

- point rule: all five parameters jointly over every sample of every curve (several paths of
  one bone are fitted together by stacking their rows, as the paper averaged its paths).
  Samples in air are *used*: before contact their model is 0 and they only add residual,
  after the exit the shoulder still cuts the far cortex and they constrain ``K_p2``.
- tip rule: layer by layer as eq. 4: cortical 1 -> ``(K_p1, E_p1)`` on the samples with the
  tip in cortical 1, cancellous -> ``K_s``, cortical 2 -> ``(K_p2, E_p2)``. A sample whose two
  neighbouring simulation steps lie in different layers mixes two layers' parameters and is
  left out of both; samples in air have a model of 0 and are in no layer fit. Both still count
  in the overall RMSE. Inside cortex 1 the tip rule's K column (the cone's growing cross
  section) and the E column (``d^2``) are nearly collinear, so ``E_p1`` is poorly determined
  by the tip rule; the point rule separates them because the shoulder keeps cutting cortex 1
  after the tip has left it. ``MaterialFit.stderr`` shows it.

``a`` is not identifiable separately from K and E: scaling ``a`` changes only the scale of the
K columns against the E columns, which the fitted K and E absorb. It stays at the value the
design was simulated with (``MaterialFit.a_fixed``).

A layer with fewer than ``min_samples`` samples with the tip in it, or whose column carries no
signal (for example no point removed in it), is reported as not fitted, with the reason, and
its parameters stay at the prior; nothing is raised from inside scipy.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.optimize import lsq_linear

from services.errors import InvalidParameters
from services.force import (
    LAYER_CANCELLOUS,
    LAYER_CORTICAL1,
    LAYER_CORTICAL2,
    Material,
    SimulationResult,
)
from services.recognizer import tare_bias_n

__all__ = [
    "A_NOT_IDENTIFIABLE",
    "PARAMETER_NAMES",
    "LayerFit",
    "MaterialFit",
    "design_matrix",
    "fit_material",
    "read_force_csv",
]

PARAMETER_NAMES = ("K_p1", "K_s", "K_p2", "E_p1", "E_p2")
"""Order of the design columns and of ``Material.as_tuple()``."""

A_NOT_IDENTIFIABLE = (
    "a (eq. 1) is not identifiable separately from K and E: the fit absorbs it into their "
    "scale, so it stays fixed at a_fixed and the fitted K and E hold only with that a"
)

_LAYERS: tuple[tuple[str, int, tuple[int, ...]], ...] = (
    ("cortical1", LAYER_CORTICAL1, (0, 3)),
    ("cancellous", LAYER_CANCELLOUS, (1,)),
    ("cortical2", LAYER_CORTICAL2, (2, 4)),
)
"""Layer name, its ``tip_layer`` code and the indices of its parameters in PARAMETER_NAMES."""

_STRADDLE = -1  # sample layer code: between two simulation steps of different tip layers
_WRENCH_HEADER = ("t_s", "depth_mm", "fx", "fy", "fz", "tx", "ty", "tz")
_FORCE_HEADER = ("depth_mm", "force_n")

Curve = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class LayerFit:
    """Goodness of fit in one layer.

    Attributes
    ----------
    rmse_n : float or None
        RMS residual (N) over the layer's samples; None without samples.
    r2 : float or None
        Coefficient of determination over the layer's samples; None when it is undefined
        (fewer than 2 samples or a constant measured force).
    n : int
        Samples with the tip in the layer (tip rule: those used by the layer's fit).
    fitted : bool
        Whether the layer's parameters were fitted (False: kept at the prior).
    reason : str or None
        Why the layer was not fitted.
    parameters : tuple of str
        The layer's parameters (``("K_p1", "E_p1")`` for cortical 1...).
    """

    rmse_n: float | None
    r2: float | None
    n: int
    fitted: bool
    reason: str | None
    parameters: tuple[str, ...] = ()


@dataclass(frozen=True)
class MaterialFit:
    """The identified material and how well it explains the measured curves (spec section 7).

    Attributes
    ----------
    material : Material
        Fitted parameters; those of a layer not fitted are the prior's.
    stderr : dict of str to float or None
        Standard error of each fitted parameter (same unit as the parameter), from the
        residual variance and ``(A^T A)^-1`` of its least squares, bounds ignored; None for a
        parameter not fitted. It tells which parameters the data really determine: under the
        tip rule ``E_p1`` is nearly collinear with ``K_p1`` inside cortex 1 (both grow as
        ``d^2`` while the cone enters) and comes out with a large error.
    layers : dict of str to LayerFit
        ``"cortical1"``, ``"cancellous"``, ``"cortical2"``.
    rmse_n : float
        RMS residual (N) over every sample used, air included.
    n_samples : int
        Samples inside the simulated depth range, over all curves.
    converged : bool
        True when every fitted layer's least squares succeeded and at least one layer was fitted.
    message : str
        The solver's outcome, in words, and samples dropped outside the simulated range.
    a_fixed : float
        The ratio ``a`` of eq. 1 the design was built with.
    layer_rule : {"point", "tip"}
    note : str
        ``a`` is not identifiable separately from K and E.
    """

    material: Material
    stderr: dict[str, float | None]
    layers: dict[str, LayerFit]
    rmse_n: float
    n_samples: int
    converged: bool
    message: str
    a_fixed: float
    layer_rule: Literal["point", "tip"]
    note: str = field(default=A_NOT_IDENTIFIABLE)


def _grid_design(result: SimulationResult, layer_rule: Literal["point", "tip"]) -> np.ndarray:
    """The five design columns at the simulation's own depths, shape (M, 5)."""
    drill = result.drill
    half = drill.half_angle_rad
    cut = result.a * 0.5 * drill.diameter_mm * math.sin(half)
    elastic = (1.0 - result.a) * (math.pi / 2) * math.tan(half)
    n = np.asarray(result.area_removed_mm2, dtype=np.float64)
    tip = np.asarray(result.tip_layer)
    d2 = np.asarray(result.indentation_mm, dtype=np.float64) ** 2
    g = np.zeros((n.shape[0], 5))
    if layer_rule == "point":
        g[:, :3] = cut * n
    else:
        total = n.sum(axis=1)
        for col, code in enumerate((LAYER_CORTICAL1, LAYER_CANCELLOUS, LAYER_CORTICAL2)):
            g[:, col] = cut * total * (tip == code)
    g[:, 3] = elastic * d2 * (tip == LAYER_CORTICAL1)
    g[:, 4] = elastic * d2 * (tip == LAYER_CORTICAL2)
    return g


def _locate(grid_mm: np.ndarray, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left grid index ``i`` and weight ``w`` with ``x = (1 - w) grid[i] + w grid[i + 1]``."""
    i = np.clip(np.searchsorted(grid_mm, depth_mm, side="right") - 1, 0, grid_mm.size - 2)
    w = (depth_mm - grid_mm[i]) / (grid_mm[i + 1] - grid_mm[i])
    return i, w


def design_matrix(
    result: SimulationResult,
    depth_mm: np.ndarray,
    *,
    layer_rule: Literal["point", "tip"] | None = None,
) -> np.ndarray:
    """The model's design columns read at measured depths (linear interpolation).

    ``design_matrix(result, x) @ material.as_tuple()`` is the simulated thrust at ``x`` for
    that material (with the result's ``a``, drill and boundaries).

    Parameters
    ----------
    result : SimulationResult
        Simulation of the path (any material).
    depth_mm : ndarray, shape (n,)
        Tip depths (mm) within ``[result.depth_mm[0], result.depth_mm[-1]]``.
    layer_rule : {"point", "tip"}, optional
        Default the result's.

    Returns
    -------
    ndarray, shape (n, 5)
        Columns in the order of ``PARAMETER_NAMES`` (N per unit of each parameter).
    """
    rule = _rule(layer_rule if layer_rule is not None else result.layer_rule)
    x = np.asarray(depth_mm, dtype=np.float64)
    grid = np.asarray(result.depth_mm, dtype=np.float64)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise InvalidParameters("depth_mm must be a 1-D array of finite depths (mm)")
    if x.size and (x.min() < grid[0] or x.max() > grid[-1]):
        raise InvalidParameters(
            f"depth_mm must lie within the simulated range [{grid[0]:g}, {grid[-1]:g}] mm"
        )
    g = _grid_design(result, rule)
    i, w = _locate(grid, x)
    return (1.0 - w)[:, None] * g[i] + w[:, None] * g[i + 1]


def _rule(value: str) -> Literal["point", "tip"]:
    if value == "point":
        return "point"
    if value == "tip":
        return "tip"
    raise InvalidParameters(f"layer_rule must be 'point' or 'tip', got {value!r}")


def _as_curve(curve: object, k: int) -> Curve:
    try:
        pair = list(curve)  # type: ignore[call-overload]
        if len(pair) != 2:
            raise ValueError(f"got {len(pair)} items")
        x = np.asarray(pair[0], dtype=np.float64)
        f = np.asarray(pair[1], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidParameters(
            f"curve {k} must be a pair (depth_mm, force_n) of numeric arrays: {exc}"
        ) from None
    if x.ndim != 1 or f.ndim != 1 or x.shape != f.shape:
        raise InvalidParameters(
            f"curve {k}: depth_mm {x.shape} and force_n {f.shape} must be 1-D of equal length"
        )
    if x.size < 2:
        raise InvalidParameters(f"curve {k} has {x.size} samples; at least 2 are needed")
    for name, arr in (("depth_mm", x), ("force_n", f)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise InvalidParameters(
                f"curve {k}: {name} sample {int(bad[0])} is not finite ({arr[bad[0]]!r})"
            )
    return x, f


def _normalise_inputs(
    results: SimulationResult | Sequence[SimulationResult],
    curves: object,
) -> tuple[list[SimulationResult], list[Curve]]:
    if isinstance(results, SimulationResult):
        res_list = [results]
        curve_list = [curves]
    else:
        res_list = list(results)
        if not res_list or not all(isinstance(r, SimulationResult) for r in res_list):
            raise InvalidParameters("results must be a SimulationResult or a non-empty sequence")
        try:
            curve_list = list(curves)  # type: ignore[call-overload]
        except TypeError:
            raise InvalidParameters("curves must be a sequence of (depth_mm, force_n)") from None
        if len(curve_list) != len(res_list):
            raise InvalidParameters(
                f"{len(res_list)} results but {len(curve_list)} curves: give one curve per result"
            )
    return res_list, [_as_curve(c, k) for k, c in enumerate(curve_list)]


def _check_compatible(results: list[SimulationResult]) -> None:
    """One material for several paths needs one ``a`` (K_area and E carry across voxel sizes
    and steps, spec section 11)."""
    first = results[0]
    for k, r in enumerate(results[1:], start=1):
        if not math.isclose(r.a, first.a, rel_tol=1e-12):
            raise InvalidParameters(f"result {k} has a={r.a:g} but result 0 has a={first.a:g}")


def _layer_stats(residual: np.ndarray, measured: np.ndarray) -> tuple[float | None, float | None]:
    if residual.size == 0:
        return None, None
    rmse = float(np.sqrt(np.mean(residual**2)))
    ss_tot = float(np.sum((measured - measured.mean()) ** 2))
    r2 = 1.0 - float(np.sum(residual**2)) / ss_tot if residual.size >= 2 and ss_tot > 0 else None
    return rmse, r2


def _solve(a: np.ndarray, y: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None, str, bool]:
    """Bounded (>= 0) least squares on unit-norm columns.

    Returns the solution, its standard errors (from the residual variance and the
    unconstrained covariance ``sigma^2 (A^T A)^-1``; NaN without degrees of freedom), the
    solver's message and success. The solution is None when the columns are dependent.
    """
    norms = np.linalg.norm(a, axis=0)
    if not np.all(norms > 0):
        return None, None, "the columns are linearly dependent (a column is all zero)", False
    scaled = a / norms
    sv = np.linalg.svd(scaled, compute_uv=False)
    if sv[-1] < 1e-9 * sv[0]:
        # a zero singular value means an infinite condition number (no division warning)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
        msg = f"the columns are linearly dependent (condition number {cond:.3g})"
        return None, None, msg, False
    sol = lsq_linear(scaled, y, bounds=(0.0, np.inf), method="bvls")
    n, p = scaled.shape
    se = np.full(p, np.nan)
    if n > p:
        sigma2 = float(np.sum((scaled @ sol.x - y) ** 2)) / (n - p)
        se = np.sqrt(sigma2 * np.diag(np.linalg.inv(scaled.T @ scaled))) / norms
    return sol.x / norms, se, str(sol.message), bool(sol.success)


def fit_material(
    results: SimulationResult | Sequence[SimulationResult],
    curves: Curve | Sequence[Curve],
    *,
    layer_rule: Literal["point", "tip"] | None = None,
    min_samples: int = 20,
    prior: Material | None = None,
) -> MaterialFit:
    """Fit ``(K_p1, K_s, K_p2, E_p1, E_p2)`` to measured thrust curves (paper eq. 4, spec 7).

    Parameters
    ----------
    results : SimulationResult or sequence of SimulationResult
        Simulations of the drilled paths (any material: only their design columns are used).
        Several results (several paths of one bone) must share ``a``, ``step_mm`` and the point
        volume.
    curves : (depth_mm, force_n) or sequence of them
        The measured thrust, one curve per result: ``depth_mm`` shape (n,) tip depths (mm) and
        ``force_n`` shape (n,) thrust (N, bias removed). Depths need not be sorted or on the
        simulation grid; samples outside the simulated depth range are dropped.
    layer_rule : {"point", "tip"}, optional
        Which model to fit; default the results' (they must agree).
    min_samples : int
        Fewest samples with the tip in a layer for its parameters to be fitted.
    prior : Material, optional
        Values kept for the layers not fitted; default ``Material()``.

    Returns
    -------
    MaterialFit
        The material, per-layer RMSE / R^2 / sample counts, the overall RMSE and whether the
        fit converged. A layer that cannot be fitted is reported so, never raised.

    Raises
    ------
    InvalidParameters
        Mismatched or non-finite curves, fewer than 2 samples, incompatible results.

    Examples
    --------
    >>> fit = fit_material(result, (result.depth_mm, result.force_n))  # doctest: +SKIP
    >>> fit.material.K_s, fit.layers["cancellous"].r2  # doctest: +SKIP
    """
    if isinstance(min_samples, bool) or not isinstance(min_samples, int) or min_samples < 1:
        raise InvalidParameters(f"min_samples must be an integer >= 1, got {min_samples!r}")
    prior = prior if prior is not None else Material()
    res_list, curve_list = _normalise_inputs(results, curves)
    _check_compatible(res_list)
    if layer_rule is None:
        rules = {r.layer_rule for r in res_list}
        if len(rules) > 1:
            raise InvalidParameters("the results mix layer rules: pass layer_rule explicitly")
        layer_rule = res_list[0].layer_rule
    rule = _rule(layer_rule)
    a_mat, y, sample_layer, dropped = _stack(res_list, curve_list, rule)

    reasons = _screen_layers(a_mat, sample_layer, rule=rule, min_samples=min_samples)
    theta = np.array(prior.as_tuple())
    se = np.full(5, np.nan)
    if rule == "point":
        ok, messages = _fit_point(a_mat, y, theta, se, reasons)
    else:
        ok, messages = _fit_tip(a_mat, y, sample_layer, theta, se, reasons)
    if all(r is not None for r in reasons.values()):
        ok = False
        messages.append("no layer could be fitted")
    if dropped:
        messages.append(f"{dropped} samples outside the simulated depth range were dropped")

    residual = a_mat @ theta - y
    layer_fits = {}
    for name, code, params in _LAYERS:
        sel = sample_layer == code
        rmse, r2 = _layer_stats(residual[sel], y[sel])
        layer_fits[name] = LayerFit(
            rmse_n=rmse,
            r2=r2,
            n=int(np.count_nonzero(sel)),
            fitted=reasons[name] is None,
            reason=reasons[name],
            parameters=tuple(PARAMETER_NAMES[p] for p in params),
        )
    return MaterialFit(
        material=Material(*(float(v) for v in theta)),
        stderr={
            n: (float(v) if np.isfinite(v) else None)
            for n, v in zip(PARAMETER_NAMES, se, strict=True)
        },
        layers=layer_fits,
        rmse_n=float(np.sqrt(np.mean(residual**2))),
        n_samples=int(y.size),
        converged=ok,
        message="; ".join(messages),
        a_fixed=float(res_list[0].a),
        layer_rule=rule,
    )


def _stack(
    results: list[SimulationResult], curves: list[Curve], rule: Literal["point", "tip"]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Design rows, measured forces and each sample's layer code, over all curves.

    A sample takes the tip layer of its nearer simulation step; under the tip rule a sample
    between two steps of different layers is marked ``_STRADDLE`` (it mixes two layers' K).
    """
    rows, ys, layers = [], [], []
    dropped = 0
    for r, (x, f) in zip(results, curves, strict=True):
        grid = np.asarray(r.depth_mm, dtype=np.float64)
        inside = (x >= grid[0]) & (x <= grid[-1])
        dropped += int(np.count_nonzero(~inside))
        g = _grid_design(r, rule)
        i, w = _locate(grid, x[inside])
        rows.append((1.0 - w)[:, None] * g[i] + w[:, None] * g[i + 1])
        ys.append(f[inside])
        tip = np.asarray(r.tip_layer).astype(np.int64)
        lay = np.where(w < 0.5, tip[i], tip[i + 1])
        if rule == "tip":
            lay = np.where((w > 0) & (tip[i] != tip[i + 1]), _STRADDLE, lay)
        layers.append(lay)
    y = np.concatenate(ys)
    if y.size < 2:
        raise InvalidParameters(
            f"only {y.size} samples lie within the simulated depth range; at least 2 are needed"
        )
    return np.concatenate(rows), y, np.concatenate(layers), dropped


def _screen_layers(
    a_mat: np.ndarray, sample_layer: np.ndarray, *, rule: str, min_samples: int
) -> dict[str, str | None]:
    """Per layer, why it cannot be fitted (None when it can)."""
    reasons: dict[str, str | None] = {}
    for name, code, params in _LAYERS:
        sel = sample_layer == code
        n_layer = int(np.count_nonzero(sel))
        reason = None
        if n_layer < min_samples:
            reason = (
                f"{n_layer} samples with the tip in {name}, fewer than min_samples={min_samples}"
            )
        else:
            # point rule: a column is informative anywhere along the curve; tip rule: in its layer
            rows = a_mat if rule == "point" else a_mat[sel]
            for p in params:
                if not np.linalg.norm(rows[:, p]) > 0:
                    reason = f"no signal for {PARAMETER_NAMES[p]} (its model column is all zero)"
                    break
        reasons[name] = reason
    return reasons


def _fit_point(
    a_mat: np.ndarray,
    y: np.ndarray,
    theta: np.ndarray,
    se: np.ndarray,
    reasons: dict[str, str | None],
) -> tuple[bool, list[str]]:
    """Point rule: one joint fit of the fittable layers' parameters, the others held at theta."""
    free = [p for name, _, params in _LAYERS if reasons[name] is None for p in params]
    if not free:
        return False, []
    fixed = [p for p in range(5) if p not in free]
    sol, sol_se, msg, success = _solve(a_mat[:, free], y - a_mat[:, fixed] @ theta[fixed])
    if sol is None or sol_se is None:
        for name in reasons:
            if reasons[name] is None:
                reasons[name] = msg
        return False, [msg]
    theta[free], se[free] = sol, sol_se
    return success, [msg]


def _fit_tip(
    a_mat: np.ndarray,
    y: np.ndarray,
    sample_layer: np.ndarray,
    theta: np.ndarray,
    se: np.ndarray,
    reasons: dict[str, str | None],
) -> tuple[bool, list[str]]:
    """Tip rule: eq. 4 layer by layer on the samples with the tip in the layer."""
    ok, messages = True, []
    for name, code, params in _LAYERS:
        if reasons[name] is not None:
            continue
        sel = sample_layer == code
        sol, sol_se, msg, success = _solve(a_mat[np.ix_(sel, params)], y[sel])
        if sol is None or sol_se is None:
            reasons[name] = msg
            ok = False
        else:
            theta[list(params)], se[list(params)] = sol, sol_se
            ok = ok and success
        messages.append(f"{name}: {msg}")
    return ok, messages


def read_force_csv(
    text_or_path: str | os.PathLike[str] | bytes,
    *,
    axis_sensor: Sequence[float] = (0.0, 0.0, 1.0),
    tare_s: float = 0.0,
) -> Curve:
    """Read a measured thrust curve from CSV.

    Two layouts, told apart by the header (names case-insensitive, blank lines and lines
    starting with ``#`` ignored):

    - ``depth_mm,force_n``: the thrust itself;
    - ``t_s,depth_mm,fx,fy,fz,tx,ty,tz``: a logged wrench in the sensor frame (N, N m); the
      thrust is ``F . n`` with ``n`` the unit drill axis in the sensor frame.

    Parameters
    ----------
    text_or_path : str, PathLike or bytes
        CSV text (bytes, or a ``str`` that contains a newline or a comma or is blank), or
        a file path.
    axis_sensor : sequence of 3 floats
        Drill axis in the sensor frame (normalised here); wrench layout only.
    tare_s : float
        When > 0 (wrench layout only), subtract the mean thrust of the samples less than
        ``tare_s`` seconds after the first one: the recognizer's tare rule
        (:func:`services.recognizer.in_tare`; spec section 8 uses 0.2 s). 0 leaves the
        thrust as logged.

    Returns
    -------
    depth_mm : ndarray, shape (n,)
        Tip depths (mm).
    force_n : ndarray, shape (n,)
        Thrust (N).

    Raises
    ------
    InvalidParameters
        Empty file, unknown header, a row with the wrong number of cells, a non-numeric or
        non-finite cell (the line is named), a zero axis.
    """
    text = _csv_text(text_or_path)
    lines = [
        (no, line)
        for no, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise InvalidParameters("the CSV file is empty: expected a header and data rows")
    header_no, header_line = lines[0]
    header = tuple(c.strip().lower() for c in next(csv.reader([header_line])))
    if header not in (_FORCE_HEADER, _WRENCH_HEADER):
        raise InvalidParameters(
            f"unknown CSV header {','.join(header)!r} (line {header_no}): expected "
            f"{','.join(_FORCE_HEADER)!r} or {','.join(_WRENCH_HEADER)!r}"
        )
    if len(lines) < 2:
        raise InvalidParameters("the CSV file has a header but no data rows")
    data = np.empty((len(lines) - 1, len(header)))
    for k, (no, row) in enumerate(
        zip((n for n, _ in lines[1:]), csv.reader(line for _, line in lines[1:]), strict=True)
    ):
        if len(row) != len(header):
            raise InvalidParameters(
                f"CSV line {no} has {len(row)} cells, expected {len(header)} ({','.join(header)})"
            )
        for c, cell in enumerate(row):
            try:
                value = float(cell)
            except ValueError:
                raise InvalidParameters(
                    f"CSV line {no}, column {header[c]}: {cell.strip()!r} is not a number"
                ) from None
            if not math.isfinite(value):
                raise InvalidParameters(
                    f"CSV line {no}, column {header[c]}: {cell.strip()!r} is not finite"
                )
            data[k, c] = value
    if header == _FORCE_HEADER:
        if tare_s:
            raise InvalidParameters("tare_s needs the t_s column of the wrench layout")
        return data[:, 0], data[:, 1]

    axis = np.asarray(axis_sensor, dtype=np.float64)
    if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
        raise InvalidParameters(
            f"axis_sensor must be three finite numbers, not zero: {axis_sensor!r}"
        )
    thrust = data[:, 2:5] @ (axis / np.linalg.norm(axis))
    if not (math.isfinite(tare_s) and tare_s >= 0):
        raise InvalidParameters(f"tare_s must be finite and >= 0, got {tare_s!r}")
    if tare_s > 0:
        thrust = thrust - tare_bias_n(data[:, 0], thrust, tare_s)
    return data[:, 1], thrust


def _csv_text(text_or_path: str | os.PathLike[str] | bytes) -> str:
    if isinstance(text_or_path, bytes):
        raw = text_or_path
    elif isinstance(text_or_path, str) and (
        "\n" in text_or_path or "," in text_or_path or not text_or_path.strip()
    ):
        return text_or_path
    else:
        path = Path(text_or_path)
        try:
            raw = path.read_bytes()
        except OSError as exc:
            raise InvalidParameters(
                f"cannot read the CSV file {path.name!r}: {exc.strerror}"
            ) from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InvalidParameters("the CSV file is not UTF-8 text") from None
