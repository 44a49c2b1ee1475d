"""Point-based rigid registration of fiducials, image frame -> bone frame (spec section 1).

``bone_T_image`` is the rigid transform (rotation and translation, no scaling) that best maps
fiducials measured in the Micro-CT image frame onto the same fiducials measured in the
navigation/robot (bone) frame, in the least-squares sense: the Kabsch/Umeyama solution by one
SVD of the 3 x 3 cross-covariance, with the determinant sign fix that keeps the rotation proper
(``det R = +1``) even when the best orthogonal fit would be a reflection (coplanar fiducials
with noise, or a mirrored point set).

FRE is the RMS distance between the transformed image fiducials and their bone counterparts;
TRE is the distance at target points that were not used for the fit. FRE says little about TRE
(Fitzpatrick, IEEE TMI 2001), so a registration is judged by :func:`check_registration`:

- FRE against a warning level and a refusal level;
- leave-one-out residuals naming the fiducial that stands out, and a search for a swapped pair;
- the best-fit similarity scale (Umeyama 1991): far from 1 means mixed units (m against mm);
- the configuration (nearly collinear, nearly coplanar, far from the target);
- the expected TRE at the plan's points from the configuration and the fiducial localisation
  error estimated from FRE (Fitzpatrick, West & Maurer, IEEE TMI 1998):
  ``FLE^2 = FRE^2 N / (N - 2)``, ``<TRE^2(r)> = FLE^2 / N (1 + 1/3 sum_k d_k^2 / f_k^2)``.

:func:`refine_with_surface` refines a paired-point result with points digitized on the exposed
bone surface, by point-to-plane ICP (open3d) against the scan's bone surface, and refuses the
refinement with a reason when it finds too little of the surface, when the surface cannot pin
the plan (a flat or cylindrical patch), when it does not converge or when it moves the plan's
points more than a set limit. :func:`validate_rigid` checks a transform that comes
from outside (an imported plan).

Fiducials are numbered from 1 in every message (as on the page); index tuples are 0-based.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import stats
from scipy.spatial import cKDTree
from scipy.special import gammaln

from services.errors import DomainError

__all__ = [
    "Finding",
    "InvalidFiducials",
    "InvalidTransform",
    "Registration",
    "RegistrationCheck",
    "SurfaceRefinement",
    "TargetError",
    "bone_surface",
    "check_imported",
    "check_registration",
    "expected_tre",
    "fle_from_fre",
    "refine_with_surface",
    "register_rigid",
    "solid_points",
    "similarity_scale",
    "tre_sentence",
    "validate_rigid",
]


class InvalidFiducials(DomainError):
    """Fiducial pairs from which no rigid transform can be found (too few, NaN, collinear...)."""


class InvalidTransform(DomainError):
    """A 4 x 4 matrix that is not a bounded proper rigid transform (or disagrees with its data)."""


def _as_points(points: object, name: str) -> np.ndarray:
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidFiducials(f"{name} must be an (N, 3) array of numbers (mm): {exc}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise InvalidFiducials(f"{name} must have shape (N, 3) (mm), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(p), axis=1))[0])
        raise InvalidFiducials(f"{name} row {bad} is not finite (NaN or inf): {p[bad].tolist()}")
    return p


def _check_spread(p: np.ndarray, name: str, *, min_spread_mm: float, collinear_tol: float) -> None:
    """Refuse coincident or collinear points: the rotation about their line would be free."""
    centred = p - p.mean(axis=0)
    # singular values / sqrt(N): RMS extent (mm) along the principal axes
    extent_mm = np.linalg.svd(centred, compute_uv=False) / math.sqrt(p.shape[0])
    if extent_mm[0] < min_spread_mm:
        raise InvalidFiducials(
            f"{name} coincide: their RMS spread is {extent_mm[0]:.3g} mm "
            f"(at least {min_spread_mm:g} mm needed)"
        )
    if extent_mm[1] < collinear_tol * extent_mm[0]:
        raise InvalidFiducials(
            f"{name} are collinear: their spread across the main line is {extent_mm[1]:.3g} mm "
            f"for {extent_mm[0]:.3g} mm along it (ratio below {collinear_tol:g}); "
            "at least three fiducials off one line are needed"
        )


def _kabsch(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Proper rotation and translation minimising ``sum |R p_i + t - q_i|^2`` (no checks)."""
    p_mean, q_mean = p.mean(axis=0), q.mean(axis=0)
    h = (p - p_mean).T @ (q - q_mean)
    u, _, vt = np.linalg.svd(h)
    # The sign fix: flip the axis of the smallest singular value when U V^T would reflect.
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot, q_mean - rot @ p_mean


def _fre(p: np.ndarray, q: np.ndarray) -> float:
    rot, t = _kabsch(p, q)
    return float(np.sqrt(np.mean(np.sum((p @ rot.T + t - q) ** 2, axis=1))))


@dataclass(frozen=True)
class Registration:
    """A rigid registration image -> bone and its fiducial errors.

    Attributes
    ----------
    bone_T_image : ndarray, shape (4, 4)
        Homogeneous rigid transform: ``p_bone = R p_image + t`` with ``R`` a proper rotation.
    fre_mm : float
        Fiducial registration error: RMS of ``residuals_mm`` (mm).
    residuals_mm : ndarray, shape (N,)
        Distance at each fiducial between ``bone_T_image p_image`` and ``p_bone`` (mm).
    """

    bone_T_image: np.ndarray
    fre_mm: float
    residuals_mm: np.ndarray

    @property
    def rotation(self) -> np.ndarray:
        """``R``, shape (3, 3)."""
        return self.bone_T_image[:3, :3]

    @property
    def translation_mm(self) -> np.ndarray:
        """``t``, shape (3,) (mm)."""
        return self.bone_T_image[:3, 3]

    def transform(self, points_image: np.ndarray) -> np.ndarray:
        """Map points from the image frame to the bone frame.

        Parameters
        ----------
        points_image : ndarray, shape (M, 3) or (3,)
            Points in the image frame (mm).

        Returns
        -------
        ndarray, shape like ``points_image``
            The same points in the bone frame (mm).
        """
        p = np.asarray(points_image, dtype=np.float64)
        if p.shape[-1:] != (3,) or p.ndim > 2:
            raise InvalidFiducials(f"points_image must have shape (M, 3) or (3,), got {p.shape}")
        return p @ self.rotation.T + self.translation_mm

    def tre_mm(self, targets_image: np.ndarray, targets_bone: np.ndarray) -> np.ndarray:
        """Target registration error at points not used for the fit.

        Parameters
        ----------
        targets_image, targets_bone : ndarray, shape (M, 3)
            The same targets in the image and in the bone frame (mm).

        Returns
        -------
        ndarray, shape (M,)
            Distance at each target between the mapped image point and the bone point (mm).
        """
        ti = _as_points(targets_image, "targets_image")
        tb = _as_points(targets_bone, "targets_bone")
        if ti.shape != tb.shape:
            raise InvalidFiducials(
                f"targets_image {ti.shape} and targets_bone {tb.shape} must have the same shape"
            )
        return np.linalg.norm(self.transform(ti) - tb, axis=1)


def register_rigid(
    image_points: np.ndarray,
    bone_points: np.ndarray,
    *,
    min_spread_mm: float = 1e-3,
    collinear_tol: float = 1e-3,
) -> Registration:
    """Least-squares rigid transform from paired fiducials (Kabsch/Umeyama without scale).

    Minimises ``sum_i |R p_image,i + t - p_bone,i|^2`` over proper rotations ``R`` and
    translations ``t``: with the centred sets ``P``, ``Q`` and ``U S V^T = svd(P^T Q)``,
    ``R = V diag(1, 1, sign det(V U^T)) U^T`` and ``t = mean(Q) - R mean(P)``.

    Parameters
    ----------
    image_points : ndarray, shape (N, 3)
        Fiducials in the image frame (mm), N >= 3.
    bone_points : ndarray, shape (N, 3)
        The same fiducials, in the same order, in the bone frame (mm).
    min_spread_mm : float
        Smallest RMS spread of either set (mm); below it the fiducials count as coincident.
    collinear_tol : float
        Smallest ratio of the RMS spread across the principal line to the spread along it;
        below it the fiducials count as collinear (the rotation about the line is free).

    Returns
    -------
    Registration
        ``bone_T_image``, FRE and the per-fiducial residuals.

    Raises
    ------
    InvalidFiducials
        Fewer than 3 pairs, shapes that differ, NaN/inf, coincident or collinear fiducials.

    Examples
    --------
    >>> img = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    >>> reg = register_rigid(img, img + [1.0, 2.0, 3.0])
    >>> np.round(reg.translation_mm, 6).tolist(), round(reg.fre_mm, 9)
    ([1.0, 2.0, 3.0], 0.0)
    """
    if not (math.isfinite(min_spread_mm) and min_spread_mm > 0):
        raise InvalidFiducials(f"min_spread_mm must be finite and > 0, got {min_spread_mm!r}")
    if not (math.isfinite(collinear_tol) and 0 < collinear_tol < 1):
        raise InvalidFiducials(f"collinear_tol must lie in (0, 1), got {collinear_tol!r}")
    p = _as_points(image_points, "image_points")
    q = _as_points(bone_points, "bone_points")
    if p.shape != q.shape:
        raise InvalidFiducials(
            f"image_points {p.shape} and bone_points {q.shape} must pair up: same shape (N, 3)"
        )
    if p.shape[0] < 3:
        raise InvalidFiducials(f"at least 3 fiducial pairs are needed, got {p.shape[0]}")
    for pts, name in ((p, "image_points"), (q, "bone_points")):
        _check_spread(pts, name, min_spread_mm=min_spread_mm, collinear_tol=collinear_tol)

    rot, t = _kabsch(p, q)
    bone_t_image = np.eye(4)
    bone_t_image[:3, :3] = rot
    bone_t_image[:3, 3] = t
    residuals = np.linalg.norm(p @ rot.T + t - q, axis=1)
    bone_t_image.flags.writeable = False  # the dataclass is frozen; so are its arrays
    residuals.flags.writeable = False
    return Registration(
        bone_T_image=bone_t_image,
        fre_mm=float(np.sqrt(np.mean(residuals**2))),
        residuals_mm=residuals,
    )


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


# --- scale ---------------------------------------------------------------------------------


def similarity_scale(image_points: np.ndarray, bone_points: np.ndarray) -> float:
    """Best-fit similarity scale ``s`` of ``p_bone = s R p_image + t`` (Umeyama 1991, eq. 42).

    Parameters
    ----------
    image_points, bone_points : ndarray, shape (N, 3)
        Paired fiducials (mm); the image set must not be coincident.

    Returns
    -------
    float
        ``s = trace(D S) / sigma_image^2``: 1 for a rigid pair, 1000 when the image points are
        in metres and the bone points in millimetres.

    Examples
    --------
    >>> img = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    >>> round(similarity_scale(img, 2.0 * img + 5.0), 9)
    2.0
    """
    p = _as_points(image_points, "image_points")
    q = _as_points(bone_points, "bone_points")
    pc, qc = p - p.mean(axis=0), q - q.mean(axis=0)
    var_p = float(np.sum(pc**2))
    if var_p <= 0:
        raise InvalidFiducials("image_points coincide: no scale can be found")
    u, sv, vt = np.linalg.svd(pc.T @ qc)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    return float((sv[0] + sv[1] + d * sv[2]) / var_p)


_UNIT_RATIOS = (
    (1000.0, "metres", "millimetres"),
    (10.0, "centimetres", "millimetres"),
    (25.4, "inches", "millimetres"),
)


def _scale_sentence(scale: float) -> str:
    for ratio, big, small in _UNIT_RATIOS:
        for s, side, other in ((ratio, "image", "bone"), (1.0 / ratio, "bone", "image")):
            if abs(math.log(scale / s)) < math.log(1.1):
                return (
                    f"the {side} points look like {big} and the {other} points like {small} "
                    f"(best-fit scale {scale:.4g}): enter both sets in millimetres"
                )
    return (
        f"the two sets differ in size by {100 * (scale - 1):+.1f} % (best-fit scale {scale:.4g}): "
        "check the scan's voxel spacing and the units of both sets"
    )


# --- TRE -----------------------------------------------------------------------------------


def fle_from_fre(fre_mm: float, n_fiducials: int) -> float:
    """RMS fiducial localisation error estimated from FRE: ``FLE^2 = FRE^2 N / (N - 2)``.

    From ``<FRE^2> = (1 - 2/N) FLE^2`` for rigid registration in 3-D (Fitzpatrick, West and
    Maurer 1998, eq. 10); ``FLE`` is the total of both sides (image and bone) per fiducial.

    Examples
    --------
    >>> round(fle_from_fre(0.5, 6), 6)
    0.612372
    """
    if n_fiducials < 3:
        raise InvalidFiducials(f"at least 3 fiducials are needed, got {n_fiducials}")
    if not (math.isfinite(fre_mm) and fre_mm >= 0):
        raise InvalidFiducials(f"fre_mm must be finite and >= 0, got {fre_mm!r}")
    return fre_mm * math.sqrt(n_fiducials / (n_fiducials - 2))


@dataclass(frozen=True)
class TargetError:
    """Expected target registration error at points (Fitzpatrick and West 2001).

    To first order the TRE vector at ``r`` is Gaussian with covariance
    ``sigma^2 (I / N + [r]_x A^-1 [r]_x^T)``, ``sigma^2 = FLE^2 / 3`` per axis,
    ``A = sum_i (|x_i|^2 I - x_i x_i^T)`` over the centred fiducials ``x_i`` and ``r`` relative
    to their centroid; its trace is the 1998 formula ``<TRE^2>``.

    Attributes
    ----------
    rms_mm : ndarray, shape (M,)
        ``sqrt(<TRE^2>)`` at each point (mm).
    mean_mm, p95_mm : ndarray, shape (M,)
        Mean and 95th percentile of ``|TRE|`` (mm), from the covariance by a scaled chi-square
        with the same first two moments (Satterthwaite).
    covariance_mm2 : ndarray, shape (M, 3, 3)
        Covariance of the TRE vector at each point (mm^2).
    fle_mm : float
        The fiducial localisation error used (mm).
    """

    rms_mm: np.ndarray
    mean_mm: np.ndarray
    p95_mm: np.ndarray
    covariance_mm2: np.ndarray
    fle_mm: float


def expected_tre(fiducials_mm: np.ndarray, points_mm: np.ndarray, *, fle_mm: float) -> TargetError:
    """Expected TRE at ``points_mm`` for fiducials ``fiducials_mm`` with RMS error ``fle_mm``.

    Parameters
    ----------
    fiducials_mm : ndarray, shape (N, 3)
        The fiducials in one frame (mm), not collinear.
    points_mm : ndarray, shape (M, 3)
        Targets in the same frame (mm).
    fle_mm : float
        RMS fiducial localisation error (mm), e.g. :func:`fle_from_fre`.

    Returns
    -------
    TargetError

    Examples
    --------
    >>> fid = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    >>> tre = expected_tre(fid, fid.mean(axis=0)[None], fle_mm=1.0)
    >>> round(float(tre.rms_mm[0]), 6)  # at the centroid: FLE / sqrt(N)
    0.5
    """
    x = _as_points(fiducials_mm, "fiducials_mm")
    r = _as_points(points_mm, "points_mm")
    if not (math.isfinite(fle_mm) and fle_mm >= 0):
        raise InvalidFiducials(f"fle_mm must be finite and >= 0, got {fle_mm!r}")
    n = x.shape[0]
    centroid = x.mean(axis=0)
    xc = x - centroid
    a = np.sum(xc**2) * np.eye(3) - xc.T @ xc
    if np.linalg.cond(a) > 1e12:
        raise InvalidFiducials("the fiducials are collinear: the TRE is unbounded")
    a_inv = np.linalg.inv(a)
    rc = r - centroid
    cross = np.zeros((r.shape[0], 3, 3))
    cross[:, 0, 1], cross[:, 0, 2] = -rc[:, 2], rc[:, 1]
    cross[:, 1, 0], cross[:, 1, 2] = rc[:, 2], -rc[:, 0]
    cross[:, 2, 0], cross[:, 2, 1] = -rc[:, 1], rc[:, 0]
    sigma2 = fle_mm**2 / 3.0
    cov = sigma2 * (np.eye(3) / n + cross @ a_inv @ np.transpose(cross, (0, 2, 1)))
    lam = np.clip(np.linalg.eigvalsh(cov), 0.0, None)
    s1 = lam.sum(axis=1)
    s2 = np.sum(lam**2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        g = np.where(s1 > 0, s2 / np.where(s1 > 0, s1, 1.0), 0.0)
        dof = np.where(s2 > 0, s1**2 / np.where(s2 > 0, s2, 1.0), 3.0)
    p95 = np.sqrt(g * stats.chi2.ppf(0.95, dof))
    mean = np.sqrt(2.0 * g) * np.exp(gammaln((dof + 1) / 2) - gammaln(dof / 2))
    return TargetError(
        rms_mm=_frozen(np.sqrt(s1)),
        mean_mm=_frozen(mean),
        p95_mm=_frozen(p95),
        covariance_mm2=_frozen(cov),
        fle_mm=float(fle_mm),
    )


# --- checks --------------------------------------------------------------------------------

Severity = Literal["warning", "refuse"]
FindingCode = Literal[
    "fre_high",
    "fre_refused",
    "outlier",
    "swapped",
    "scale",
    "near_collinear",
    "near_coplanar",
    "far_from_target",
    "tre_high",
    "few_fiducials",
]


@dataclass(frozen=True)
class Finding:
    """One judgement on a registration, in a plain sentence.

    ``severity``: ``"warning"`` is shown; ``"refuse"`` blocks storing on a plan (FRE above the
    limit may be overridden by the caller, a scale mismatch may not).
    """

    code: FindingCode
    severity: Severity
    message: str
    fiducials: tuple[int, ...] = ()


@dataclass(frozen=True)
class RegistrationCheck:
    """A paired-point registration and its judgement.

    Attributes
    ----------
    registration : Registration
    scale : float
        Best-fit similarity scale (1 for consistent units).
    leave_one_out_fre_mm : ndarray, shape (N,)
        FRE of the other fiducials when fiducial ``i`` is left out (NaN when N < 4 or
        N > 200: bounded work).
    leave_one_out_error_mm : ndarray, shape (N,)
        Distance at fiducial ``i`` under the transform fitted to the others (NaN likewise).
    outlier : int or None
        The fiducial that stands out (0-based), if any.
    swapped : tuple of (int, int) or None
        A pair whose exchange explains the error (0-based), if any.
    extent_mm : ndarray, shape (3,)
        RMS spread of the image fiducials along their principal axes, largest first (mm).
    fle_mm : float
        Fiducial localisation error estimated from FRE (mm).
    tre : TargetError or None
        Expected TRE at the given points (the plan's entry and target).
    findings : tuple of Finding
    """

    registration: Registration
    scale: float
    leave_one_out_fre_mm: np.ndarray
    leave_one_out_error_mm: np.ndarray
    outlier: int | None
    swapped: tuple[int, int] | None
    extent_mm: np.ndarray
    fle_mm: float
    tre: TargetError | None
    findings: tuple[Finding, ...] = field(default=())

    @property
    def warnings(self) -> tuple[str, ...]:
        """Every warning and refusal, as plain sentences."""
        return tuple(f.message for f in self.findings)

    def refusals(self, *, accept_high_fre: bool = False) -> tuple[str, ...]:
        """The reasons that block storing on a plan (``fre_refused`` waived on request)."""
        return tuple(
            f.message
            for f in self.findings
            if f.severity == "refuse" and not (accept_high_fre and f.code == "fre_refused")
        )

    @property
    def flagged(self) -> tuple[int, ...]:
        """Fiducials to highlight (0-based): the outlier or the swapped pair."""
        out: list[int] = []
        for f in self.findings:
            if f.code in ("outlier", "swapped"):
                out.extend(i for i in f.fiducials if i not in out)
        return tuple(out)


_MAX_LOO = 200  # leave-one-out costs N fits of N - 1 points: bounded work for big sets
_SWAP_CANDIDATES = 6  # the pair search tries the fiducials with the largest residuals


def _leave_one_out(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = p.shape[0]
    fre = np.full(n, np.nan)
    err = np.full(n, np.nan)
    if n < 4 or n > _MAX_LOO:
        return fre, err
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        keep[i] = False
        rot, t = _kabsch(p[keep], q[keep])
        fre[i] = math.sqrt(np.mean(np.sum((p[keep] @ rot.T + t - q[keep]) ** 2, axis=1)))
        err[i] = float(np.linalg.norm(rot @ p[i] + t - q[i]))
        keep[i] = True
    return fre, err


def check_registration(
    image_points: np.ndarray,
    bone_points: np.ndarray,
    *,
    targets_image: np.ndarray | None = None,
    target_names: tuple[str, ...] | None = None,
    warn_fre_mm: float = 1.0,
    max_fre_mm: float = 2.0,
    warn_tre_mm: float = 1.0,
    outlier_min_mm: float = 0.5,
    max_scale_error: float = 0.05,
    shape_ratio: float = 0.1,
    far_ratio: float = 2.0,
) -> RegistrationCheck:
    """Register paired fiducials and judge the result, with reasons.

    Parameters
    ----------
    image_points, bone_points : ndarray, shape (N, 3)
        Paired fiducials (mm), as for :func:`register_rigid`.
    targets_image : ndarray, shape (M, 3), optional
        Points where the registration matters (the plan's entry and target), image frame (mm):
        the expected TRE is computed there and their distance from the fiducials judged.
    target_names : tuple of str, optional
        Names of the targets in messages (default "target 1", ...).
    warn_fre_mm, max_fre_mm : float
        FRE above ``warn_fre_mm`` is a warning, above ``max_fre_mm`` a refusal.
    warn_tre_mm : float
        Expected RMS TRE above it at a target is a warning.
    outlier_min_mm : float
        A fiducial is named as an outlier only when its leave-one-out error exceeds this (mm)
        and six times the localisation error estimated from the others (about 1 in 400
        noise-only sets of 6 fiducials would pass that), and leaving it out halves FRE.
    max_scale_error : float
        ``|s - 1|`` above it (with a similarity fit that halves FRE) is a refusal.
    shape_ratio : float
        Spread ratios below it make a set nearly collinear (2nd/1st axis) or nearly coplanar
        (3rd/1st axis).
    far_ratio : float
        A target farther from the fiducials' centroid than ``far_ratio`` times their RMS radius
        is a warning.

    Returns
    -------
    RegistrationCheck

    Raises
    ------
    InvalidFiducials
        As :func:`register_rigid` (too few, NaN, coincident, exactly collinear).
    """
    _positive(
        warn_fre_mm=warn_fre_mm,
        max_fre_mm=max_fre_mm,
        warn_tre_mm=warn_tre_mm,
        outlier_min_mm=outlier_min_mm,
        max_scale_error=max_scale_error,
        shape_ratio=shape_ratio,
        far_ratio=far_ratio,
    )
    reg = register_rigid(image_points, bone_points)
    p = _as_points(image_points, "image_points")
    q = _as_points(bone_points, "bone_points")
    n = p.shape[0]
    fre = reg.fre_mm
    scale = similarity_scale(p, q)
    findings = _scale_findings(p, q, reg, scale, max_scale_error)
    scale_bad = bool(findings)
    loo_fre, loo_err = _leave_one_out(p, q)
    outlier: int | None = None
    swapped: tuple[int, int] | None = None
    if n >= 4 and not scale_bad and fre > 1e-9:
        found = _pair_finding(p, q, reg, loo_fre, loo_err, outlier_min_mm)
        if found is not None:
            findings.append(found)
            if found.code == "swapped":
                swapped = (found.fiducials[0], found.fiducials[1])
            else:
                outlier = found.fiducials[0]
    if fre > max_fre_mm:
        findings.append(
            Finding(
                "fre_refused",
                "refuse",
                f"FRE {fre:.2f} mm is above the limit of {max_fre_mm:g} mm: the fiducials do not "
                "match; the transform is not stored on a plan unless accepted explicitly.",
            )
        )
    elif fre > warn_fre_mm:
        findings.append(
            Finding(
                "fre_high",
                "warning",
                f"FRE {fre:.2f} mm is above {warn_fre_mm:g} mm: the fiducials match poorly.",
            )
        )
    extent = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) / math.sqrt(n)
    findings.extend(_shape_findings(extent, n, shape_ratio))
    fle = fle_from_fre(fre, n)
    tre = None
    if targets_image is not None:
        tgt = _as_points(targets_image, "targets_image")
        names = target_names or tuple(f"target {k + 1}" for k in range(tgt.shape[0]))
        if len(names) != tgt.shape[0]:
            raise InvalidFiducials(f"{len(names)} target names for {tgt.shape[0]} targets")
        tre = expected_tre(p, tgt, fle_mm=fle)
        if not scale_bad:  # in mixed units, distances in the image frame mean nothing
            findings.extend(_target_findings(p, tgt, names, tre, extent, warn_tre_mm, far_ratio))
    return RegistrationCheck(
        registration=reg,
        scale=scale,
        leave_one_out_fre_mm=_frozen(loo_fre),
        leave_one_out_error_mm=_frozen(loo_err),
        outlier=outlier,
        swapped=swapped,
        extent_mm=_frozen(extent),
        fle_mm=fle,
        tre=tre,
        findings=tuple(findings),
    )


def _positive(**values: float) -> None:
    for name, v in values.items():
        if not (math.isfinite(v) and v > 0):
            raise InvalidFiducials(f"{name} must be finite and > 0, got {v!r}")


def _scale_findings(
    p: np.ndarray, q: np.ndarray, reg: Registration, scale: float, max_scale_error: float
) -> list[Finding]:
    if abs(scale - 1.0) <= max_scale_error:
        return []
    # does a similarity explain the error? (noise-free data may already have a tiny FRE)
    pc, qc = p - p.mean(0), q - q.mean(0)
    fre_sim = float(np.sqrt(np.mean(np.sum((scale * pc @ reg.rotation.T - qc) ** 2, axis=1))))
    if fre_sim < 0.5 * reg.fre_mm or fre_sim < 1e-6 * max(1.0, float(np.abs(qc).max())):
        return [Finding("scale", "refuse", "Scale mismatch: " + _scale_sentence(scale) + ".")]
    return []


def _pair_finding(
    p: np.ndarray,
    q: np.ndarray,
    reg: Registration,
    loo_fre: np.ndarray,
    loo_err: np.ndarray,
    outlier_min_mm: float,
) -> Finding | None:
    """A swapped pair (exchanging two bone points halves FRE) or one fiducial that stands out."""
    n, fre = p.shape[0], reg.fre_mm
    order = np.argsort(reg.residuals_mm)[::-1][: min(n, _SWAP_CANDIDATES)]
    best_pair, best_swap_fre = (0, 0), math.inf
    for a_i in range(len(order)):
        for b_i in range(a_i + 1, len(order)):
            i, j = sorted((int(order[a_i]), int(order[b_i])))
            qs = q.copy()
            qs[[i, j]] = qs[[j, i]]
            f = _fre(p, qs)
            if f < best_swap_fre:
                best_pair, best_swap_fre = (i, j), f
    i_loo = int(np.nanargmin(loo_fre)) if np.isfinite(loo_fre).any() else -1
    best_loo = float(loo_fre[i_loo]) if i_loo >= 0 else math.inf
    if best_swap_fre < 0.5 * fre and best_swap_fre < best_loo:
        i, j = best_pair
        return Finding(
            "swapped",
            "warning",
            f"Fiducials {i + 1} and {j + 1} look swapped: with their bone points exchanged FRE "
            f"drops from {fre:.2f} mm to {best_swap_fre:.2f} mm. Check the order of the bone "
            "points.",
            best_pair,
        )
    if i_loo < 0 or best_loo >= 0.5 * fre:
        return None
    m = n - 1  # fiducials left without i
    fle_others = best_loo * math.sqrt(m / (m - 2))
    if loo_err[i_loo] <= max(outlier_min_mm, 6.0 * fle_others):
        return None
    return Finding(
        "outlier",
        "warning",
        f"Fiducial {i_loo + 1} stands out: it lies {loo_err[i_loo]:.2f} mm from where the other "
        f"{m} put it, and without it FRE drops from {fre:.2f} mm to {best_loo:.2f} mm. "
        "Re-digitize it or leave it out.",
        (i_loo,),
    )


def _shape_findings(extent: np.ndarray, n: int, shape_ratio: float) -> list[Finding]:
    out = []
    if extent[1] < shape_ratio * extent[0]:
        out.append(
            Finding(
                "near_collinear",
                "warning",
                f"The fiducials are nearly collinear ({extent[1]:.2f} mm across their line for "
                f"{extent[0]:.2f} mm along it): the rotation about that line is poorly fixed. "
                "Add fiducials off the line.",
            )
        )
    elif n > 3 and extent[2] < shape_ratio * extent[0]:
        out.append(
            Finding(
                "near_coplanar",
                "warning",
                f"The fiducials are nearly coplanar ({extent[2]:.2f} mm out of their plane for "
                f"{extent[0]:.2f} mm in it): the error grows away from that plane.",
            )
        )
    if n == 3:
        out.append(
            Finding(
                "few_fiducials",
                "warning",
                "Only 3 fiducials: FRE is then nearly always small and says little about the "
                "error at the target. Use 4 or more, spread around the target.",
            )
        )
    return out


def _target_findings(
    p: np.ndarray,
    tgt: np.ndarray,
    names: tuple[str, ...],
    tre: TargetError,
    extent: np.ndarray,
    warn_tre_mm: float,
    far_ratio: float,
) -> list[Finding]:
    out = []
    radius = float(np.sqrt(np.sum(extent**2)))
    for k, name in enumerate(names):
        dist = float(np.linalg.norm(tgt[k] - p.mean(axis=0)))
        if dist > far_ratio * radius:
            out.append(
                Finding(
                    "far_from_target",
                    "warning",
                    f"The {name} lies {dist:.1f} mm from the fiducials' centre, "
                    f"{dist / radius:.1f} times their spread: the error grows with that "
                    "distance. Place fiducials around it.",
                )
            )
        if tre.rms_mm[k] > warn_tre_mm:
            out.append(
                Finding(
                    "tre_high",
                    "warning",
                    f"Expected error at the {name}: {tre.rms_mm[k]:.2f} mm RMS (95 % within "
                    f"{tre.p95_mm[k]:.2f} mm), above {warn_tre_mm:g} mm.",
                )
            )
    return out


def tre_sentence(check: RegistrationCheck, target_names: tuple[str, ...]) -> str:
    """What the expected TRE means, in one plain paragraph."""
    n = check.registration.residuals_mm.shape[0]
    head = (
        f"FRE {check.registration.fre_mm:.2f} mm with {n} fiducials gives an estimated "
        f"localisation error of {check.fle_mm:.2f} mm per fiducial."
    )
    if check.tre is None:
        return head
    parts = [
        f"{name}: {check.tre.rms_mm[k]:.2f} mm RMS, 95 % of such registrations within "
        f"{check.tre.p95_mm[k]:.2f} mm"
        for k, name in enumerate(target_names)
    ]
    return (
        head
        + " Expected error of the registered position at the "
        + "; at the ".join(parts)
        + ". FRE alone does not tell how far off the target is; this estimate does, if the "
        "fiducial errors are random and independent (a swapped or moved fiducial is not)."
    )


# --- imported transforms -------------------------------------------------------------------


def validate_rigid(
    matrix: object, *, max_translation_mm: float = 10_000.0, tol: float = 1e-6
) -> np.ndarray:
    """Check that ``matrix`` is a bounded proper rigid transform and return it as (4, 4).

    Parameters
    ----------
    matrix : array_like, shape (4, 4)
        Homogeneous transform ``[[R, t], [0, 0, 0, 1]]`` (mm).
    max_translation_mm : float
        Largest accepted ``|t|`` (mm): 10 m by default.
    tol : float
        Tolerance on ``R^T R = I``, ``det R = 1`` and the last row.

    Returns
    -------
    ndarray, shape (4, 4), float64, read-only

    Raises
    ------
    InvalidTransform
        Wrong shape, NaN/inf, a last row other than ``0 0 0 1``, a rotation that is not
        orthonormal (scaling, shear, collapse), a reflection, a translation out of bounds.

    Examples
    --------
    >>> validate_rigid(np.eye(4)).shape
    (4, 4)
    """
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidTransform("the transform must be a 4 x 4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise InvalidTransform(f"the transform must be 4 x 4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InvalidTransform("the transform holds NaN or infinite entries")
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
        raise InvalidTransform(f"the last row must be 0 0 0 1, got {m[3].tolist()}")
    rot = m[:3, :3]
    ortho = float(np.max(np.abs(rot.T @ rot - np.eye(3))))
    if ortho > tol:
        sv = np.linalg.svd(rot, compute_uv=False)
        raise InvalidTransform(
            "the rotation is not orthonormal (it scales, shears or collapses points: singular "
            f"values {', '.join(f'{v:.4g}' for v in sv)}; a rigid transform has 1, 1, 1)"
        )
    det = float(np.linalg.det(rot))
    if abs(det - 1.0) > max(tol, 1e-9):
        raise InvalidTransform(f"the rotation is a reflection (det {det:.4g}, must be +1)")
    t = float(np.linalg.norm(m[:3, 3]))
    if t > max_translation_mm:
        raise InvalidTransform(
            f"the translation is {t:.4g} mm long, beyond {max_translation_mm:g} mm: wrong units?"
        )
    return _frozen(m)


def check_imported(
    bone_T_image: object,
    *,
    image_points: np.ndarray | None = None,
    bone_points: np.ndarray | None = None,
    points_image: np.ndarray | None = None,
    tol_mm: float = 0.01,
) -> np.ndarray:
    """Validate an imported transform and re-derive it from its fiducials where present.

    Parameters
    ----------
    bone_T_image : array_like, shape (4, 4)
        The transform stored in the document.
    image_points, bone_points : ndarray, shape (N, 3), optional
        The fiducials stored with it (mm).
    points_image : ndarray, shape (M, 3), optional
        Points where the stored and the re-derived transforms are compared (the plan's entry
        and target, image frame, mm); default the image fiducials.
    tol_mm : float
        Largest accepted disagreement at those points (mm).

    Returns
    -------
    ndarray, shape (4, 4)
        The re-derived transform when fiducials are present, else the validated one.

    Raises
    ------
    InvalidTransform
        As :func:`validate_rigid`, or the stored transform disagrees with its own fiducials.
    InvalidFiducials
        Fiducials present but unusable.
    """
    m = validate_rigid(bone_T_image)
    if image_points is None and bone_points is None:
        return m
    if image_points is None or bone_points is None:
        raise InvalidTransform("the registration has image fiducials or bone fiducials, not both")
    reg = register_rigid(image_points, bone_points)
    pts = _as_points(image_points if points_image is None else points_image, "points_image")
    stored = pts @ m[:3, :3].T + m[:3, 3]
    derived = reg.transform(pts)
    worst = float(np.max(np.linalg.norm(stored - derived, axis=1)))
    if worst > tol_mm:
        raise InvalidTransform(
            f"the stored transform disagrees with its own fiducials by {worst:.3g} mm "
            f"(more than {tol_mm:g} mm): the document was altered or is corrupt"
        )
    return reg.bone_T_image


# --- surface refinement --------------------------------------------------------------------


def solid_points(points_mm: np.ndarray, bone_fraction: np.ndarray | None) -> np.ndarray:
    """The points of voxels that are at least half bone.

    A cloud carries partial-volume voxels down to a small bone fraction (spec 11); the bone's
    surface lies where the fraction crosses one half (the half-maximum rule of spec section 4),
    so the surface a pointer touches is that of these points.

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
    bone_fraction : ndarray, shape (N,), or None (every point is bone)
    """
    if bone_fraction is None:
        return points_mm
    return points_mm[np.asarray(bone_fraction) >= 0.5]


def bone_surface(
    points_mm: np.ndarray,
    *,
    voxel_mm: float = 0.3,
    point_spacing_mm: float | tuple[float, float, float] = 0.0,
    close_mm: float = 1.0,
    lo_mm: np.ndarray | None = None,
    hi_mm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The outer surface of a solid bone cloud, with outward normals.

    The cloud of a reconstructed scan fills the bone (one point per bone voxel), pores and
    trabecular spaces included, and a pointer touches only the outer surface: a digitized
    point that starts a millimetre inside must not lock onto a pore. So the cloud is put on a
    ``voxel_mm`` occupancy grid, closed morphologically (a ball of radius ``close_mm`` bridges
    openings up to twice that), its enclosed cavities filled (``scipy.ndimage``), and the
    boundary voxels kept. Normals come from the cloud (open3d PCA of the boundary points),
    turned to point out of the filled bone (against the gradient of its smoothed occupancy).
    Each boundary point is then moved out along its normal to the outermost scan point within
    ``voxel_mm`` and half a scan voxel beyond (a voxel centre stands for a cube).

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Bone points, image frame (mm).
    voxel_mm : float
        Grid of the surface (mm); at least the scan's point spacing.
    point_spacing_mm : float or (float, float, float)
        The scan's voxel edge, or edges (x, y, z) (mm): the surface lies half a voxel beyond the
        outermost centres, measured along the normal.
    close_mm : float
        Radius of the closing (mm): gaps narrower than twice it count as inside the bone.
    lo_mm, hi_mm : ndarray, shape (3,), optional
        Keep only the box between them (the region the digitized points cover).

    Returns
    -------
    points : ndarray, shape (S, 3)
    normals : ndarray, shape (S, 3)
        Unit outward normals.
    """
    import open3d as o3d
    from scipy import ndimage

    _positive(voxel_mm=voxel_mm, close_mm=close_mm)
    spacing = np.broadcast_to(np.asarray(point_spacing_mm, dtype=np.float64), (3,))
    if not np.all(np.isfinite(spacing) & (spacing >= 0)):
        raise InvalidFiducials(
            f"point_spacing_mm must be finite and >= 0, got {point_spacing_mm!r}"
        )
    empty = np.empty((0, 3)), np.empty((0, 3))
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if lo_mm is not None and hi_mm is not None:
        pts = pts[np.all((pts >= lo_mm) & (pts <= hi_mm), axis=1)]
    if pts.shape[0] < 10:
        return empty
    r_cells = max(1, int(math.ceil(close_mm / voxel_mm)))
    pad = r_cells + 2
    lo = pts.min(axis=0) - pad * voxel_mm
    cells = np.floor((pts - lo) / voxel_mm).astype(np.int64)
    shape = cells.max(axis=0) + pad + 1
    if int(np.prod(shape)) > 60_000_000:
        raise InvalidFiducials(
            f"the surface grid would hold {int(np.prod(shape))} cells: the digitized points "
            f"spread too far for a {voxel_mm:g} mm grid"
        )
    occ = np.zeros(tuple(shape), dtype=bool)
    occ[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    ax = np.arange(-r_cells, r_cells + 1)
    ball = (ax[:, None, None] ** 2 + ax[None, :, None] ** 2 + ax[None, None, :] ** 2) <= r_cells**2
    solid = ndimage.binary_fill_holes(ndimage.binary_closing(occ, structure=ball))
    boundary = solid & ~ndimage.binary_erosion(solid)
    idx = np.argwhere(boundary)
    if idx.shape[0] < 10:
        return empty
    surf = lo + (idx + 0.5) * voxel_mm
    smooth = ndimage.gaussian_filter(solid.astype(np.float32), 1.0)
    grad = np.stack(np.gradient(smooth), axis=-1)[idx[:, 0], idx[:, 1], idx[:, 2]]
    spc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(surf))
    spc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel_mm, max_nn=30))
    normals = np.asarray(spc.normals).copy()
    normals[np.sum(normals * grad, axis=1) > 0] *= -1.0
    # only the scan points in or next to boundary cells can be within voxel_mm of the surface
    shell = ndimage.binary_dilation(boundary)[cells[:, 0], cells[:, 1], cells[:, 2]]
    pts = pts[shell]
    dist, near_i = cKDTree(pts).query(surf, k=64, distance_upper_bound=voxel_mm)
    ok = np.isfinite(dist)
    near = pts[np.minimum(near_i, len(pts) - 1)]
    along = np.einsum("kjc,kc->kj", near - surf[:, None, :], normals)
    out_mm = np.max(np.where(ok, along, -np.inf), axis=1)
    # a boundary voxel with no scan point near it bridges a gap: its centre stays
    half_mm = 0.5 * np.sqrt(np.sum((normals * spacing) ** 2, axis=1))
    shift = np.where(np.isfinite(out_mm), out_mm + half_mm, 0.0)
    return surf + shift[:, None] * normals, normals


@dataclass(frozen=True)
class SurfaceRefinement:
    """The result of refining a registration with digitized surface points.

    Attributes
    ----------
    bone_T_image : ndarray, shape (4, 4)
        The refined transform when ``accepted``, else the initial one.
    initial_bone_T_image : ndarray, shape (4, 4)
    accepted : bool
    reason : str or None
        Why the refinement was refused (plain sentence), None when accepted.
    converged : bool
        One more ICP iteration moves the plan's points by less than ``0.01 mm``.
    fitness : float
        Fraction of the digitized points with a surface point within the correspondence
        distance (open3d's ``fitness``).
    inlier_rmse_mm : float
        RMS point-to-point distance of those inliers (open3d's ``inlier_rmse``, mm).
    surface_rms_mm : float
        RMS point-to-plane distance of the inliers after refinement (mm).
    slack : float
        Worst displacement of a plan point per mm of RMS point-to-plane misfit (linearised):
        a few for points on differently oriented faces, large when the surface lets the plan
        slide (a flat patch, a cylinder). ``slack * surface_rms_mm / sqrt(n_points)`` is the
        noise-only uncertainty of the refined plan point.
    shift_mm : ndarray, shape (M,)
        How far the refinement moves each plan point in the bone frame (mm).
    n_points, n_surface : int
        Digitized points used; scan surface points matched against.
    warnings : tuple of str
    """

    bone_T_image: np.ndarray
    initial_bone_T_image: np.ndarray
    accepted: bool
    reason: str | None
    converged: bool
    fitness: float
    inlier_rmse_mm: float
    surface_rms_mm: float
    slack: float
    shift_mm: np.ndarray
    n_points: int
    n_surface: int
    warnings: tuple[str, ...] = ()

    @property
    def uncertainty_mm(self) -> float:
        """Noise-only uncertainty of the refined plan points (mm, one standard deviation, worst
        direction): ``slack * surface_rms_mm / sqrt(inliers)``; biases are not in it."""
        inliers = max(1.0, self.fitness * self.n_points)
        return float(self.slack * self.surface_rms_mm / math.sqrt(inliers))


def _surface_slack(moved: np.ndarray, normals: np.ndarray, at_mm: np.ndarray) -> float:
    """How far the plan's points can move per mm of RMS point-to-plane misfit (worst case).

    Linearised point-to-plane: a twist ``x = (w, v)`` changes residual ``i`` by
    ``J_i x = ((p_i - c) x n_i) . w + n_i . v``; the RMS change is ``sqrt(x^T H x)`` with
    ``H = J^T J / K``, and the displacement at ``r`` is ``G x = w x (r - c) + v``. The largest
    ``|G x|`` for ``x^T H x = 1`` is ``sqrt(lambda_max(G H^-1 G^T))``: a large value means the
    surface leaves a direction free (a flat patch lets the plan slide in its plane).
    """
    c = moved.mean(axis=0)
    jac = np.hstack([np.cross(moved - c, normals), normals])
    hess = jac.T @ jac / moved.shape[0]
    h_inv = np.linalg.inv(hess + 1e-9 * np.trace(hess) * np.eye(6))  # free: huge, not 0
    worst = 0.0
    for r in at_mm - c:
        g = np.hstack([-_skew(r), np.eye(3)])  # w x r = -[r]_x w
        worst = max(worst, float(np.linalg.eigvalsh(g @ h_inv @ g.T)[-1]))
    return math.sqrt(max(worst, 0.0))


def _skew(r: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def _invert(m: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def refine_with_surface(
    bone_T_image: np.ndarray,
    surface_points_bone: np.ndarray,
    cloud_points_image: np.ndarray,
    *,
    points_image: np.ndarray,
    point_names: tuple[str, ...] | None = None,
    voxel_mm: float = 0.3,
    point_spacing_mm: float | tuple[float, float, float] = 0.0,
    close_mm: float = 1.0,
    max_correspondence_mm: float = 3.0,
    max_shift_mm: float = 3.0,
    min_fitness: float = 0.7,
    max_iterations: int = 60,
    max_slack: float = 5.0,
) -> SurfaceRefinement:
    """Refine ``bone_T_image`` by point-to-plane ICP of surface points against the scan.

    The digitized points (a pointer's tip on the exposed bone, bone frame) are moved by
    ``image_T_bone`` onto the scan's bone surface (:func:`bone_surface`, image frame, normals
    from the cloud); open3d's point-to-plane ICP (``open3d.pipelines.registration``) runs at
    ``max_correspondence_mm`` and then at a third of it, from the paired-point transform.

    Parameters
    ----------
    bone_T_image : ndarray, shape (4, 4)
        The paired-point registration (start).
    surface_points_bone : ndarray, shape (K, 3)
        Digitized surface points, bone frame (mm), K >= 6.
    cloud_points_image : ndarray, shape (N, 3)
        The scan's bone points, image frame (mm).
    points_image : ndarray, shape (M, 3)
        The plan's points (entry, target), image frame (mm): their shift is reported and
        bounded by ``max_shift_mm``.
    point_names : tuple of str, optional
        Names of ``points_image`` in messages (default "point 1", ...).
    voxel_mm, point_spacing_mm, close_mm : float
        Grid of the scan surface, the scan's voxel edge and the closing radius (mm), see
        :func:`bone_surface`.
    max_correspondence_mm : float
        Largest distance of a digitized point from the surface to count (first pass, mm).
    max_shift_mm : float
        Refuse when the refinement moves a plan point farther than this (mm).
    min_fitness : float
        Refuse when fewer than this fraction of the digitized points find the surface.
    max_iterations : int
        ICP iterations per pass.
    max_slack : float
        Refuse when the surface leaves the plan freer than this (see
        ``SurfaceRefinement.slack``): on the phantom three faces give 3.5-4 and its top face
        alone 8; two faces of the clinical CT's tibia shaft 6-10, where ICP mostly failed to
        converge and one accepted run (slack 6.2) made the target worse.

    Returns
    -------
    SurfaceRefinement
        Refusals are results (``accepted=False`` with a reason), not exceptions.

    Raises
    ------
    InvalidFiducials
        Malformed input (shapes, NaN, fewer than 6 surface points, bad options).
    """
    import open3d as o3d

    reg_o3d = o3d.pipelines.registration
    start = validate_rigid(bone_T_image)
    src = _as_points(surface_points_bone, "surface_points")
    if src.shape[0] < 6:
        raise InvalidFiducials(f"at least 6 surface points are needed, got {src.shape[0]}")
    plan_pts = _as_points(points_image, "points_image")
    names = point_names or tuple(f"point {k + 1}" for k in range(plan_pts.shape[0]))
    _positive(
        voxel_mm=voxel_mm,
        max_correspondence_mm=max_correspondence_mm,
        max_shift_mm=max_shift_mm,
    )
    if not 0 < min_fitness <= 1:
        raise InvalidFiducials(f"min_fitness must lie in (0, 1], got {min_fitness!r}")
    if not 1 <= max_iterations <= 1000:
        raise InvalidFiducials(f"max_iterations must lie in [1, 1000], got {max_iterations!r}")

    image_t_bone = _invert(start)
    src_image = src @ image_t_bone[:3, :3].T + image_t_bone[:3, 3]
    margin = 2.0 * max_correspondence_mm + 2.0 * voxel_mm
    surf, normals = bone_surface(
        cloud_points_image,
        voxel_mm=voxel_mm,
        point_spacing_mm=point_spacing_mm,
        close_mm=close_mm,
        lo_mm=src_image.min(axis=0) - margin,
        hi_mm=src_image.max(axis=0) + margin,
    )

    def refused(reason: str, *, fitness: float = 0.0, rmse: float = math.nan) -> SurfaceRefinement:
        return SurfaceRefinement(
            bone_T_image=start,
            initial_bone_T_image=start,
            accepted=False,
            reason=reason,
            converged=False,
            fitness=fitness,
            inlier_rmse_mm=rmse,
            surface_rms_mm=math.nan,
            slack=math.inf,
            shift_mm=_frozen(np.zeros(plan_pts.shape[0])),
            n_points=int(src.shape[0]),
            n_surface=int(surf.shape[0]),
        )

    if surf.shape[0] < 10:
        return refused(
            "No bone surface of the scan lies near the digitized points (within "
            f"{margin:.1f} mm of where the registration puts them): they do not belong to this "
            "scan, or the registration is far off."
        )
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(surf))
    target.normals = o3d.utility.Vector3dVector(normals)
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    estimation = reg_o3d.TransformationEstimationPointToPlane()
    criteria = reg_o3d.ICPConvergenceCriteria(
        relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=max_iterations
    )
    transform = image_t_bone
    fine_mm = max(max_correspondence_mm / 3.0, 1.5 * voxel_mm)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for dist in (max_correspondence_mm, fine_mm):
            res = reg_o3d.registration_icp(source, target, dist, transform, estimation, criteria)
            transform = np.asarray(res.transformation)
        # one more iteration: a converged ICP no longer moves the plan's points
        again = reg_o3d.registration_icp(
            source,
            target,
            fine_mm,
            transform,
            estimation,
            reg_o3d.ICPConvergenceCriteria(max_iteration=1),
        )
    fitness, rmse = float(res.fitness), float(res.inlier_rmse)
    refined = _invert(transform)
    nxt = _invert(np.asarray(again.transformation))

    def at(m: np.ndarray) -> np.ndarray:
        return plan_pts @ m[:3, :3].T + m[:3, 3]

    shift = np.linalg.norm(at(refined) - at(start), axis=1)
    step = float(np.max(np.linalg.norm(at(nxt) - at(refined), axis=1)))
    converged = step < 0.01

    # point-to-plane residuals and how well the surface pins the six degrees of freedom
    corr = np.asarray(res.correspondence_set)
    warnings: list[str] = []
    surface_rms, slack = math.nan, math.inf
    if corr.shape[0] >= 6:
        moved = src[corr[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
        nrm = normals[corr[:, 1]]
        d = np.sum((moved - surf[corr[:, 1]]) * nrm, axis=1)
        surface_rms = float(np.sqrt(np.mean(d**2)))
        slack = _surface_slack(moved, nrm, plan_pts)
    result = SurfaceRefinement(
        bone_T_image=_frozen(refined),
        initial_bone_T_image=start,
        accepted=True,
        reason=None,
        converged=converged,
        fitness=fitness,
        inlier_rmse_mm=rmse,
        surface_rms_mm=surface_rms,
        slack=slack,
        shift_mm=_frozen(shift),
        n_points=int(src.shape[0]),
        n_surface=int(surf.shape[0]),
        warnings=tuple(warnings),
    )
    reason = None
    if fitness < min_fitness:
        reason = (
            f"Only {100 * fitness:.0f} % of the digitized points lie within {fine_mm:.2f} mm of "
            f"the scan's bone surface (at least {100 * min_fitness:.0f} % needed): they do not "
            "match this bone, or the start is too far off."
        )
    elif not slack <= max_slack:
        reason = (
            "The digitized points lie on a nearly flat, cylindrical or symmetric patch: the "
            f"surface does not pin the plan (it can slide {slack:.0f} mm per mm of fit, at most "
            f"{max_slack:g} accepted), so ICP would drift along it. Digitize points on "
            "differently oriented faces of the bone."
        )
    elif not converged:
        reason = f"ICP did not converge: one more iteration still moves the plan by {step:.3f} mm."
    elif np.max(shift) > max_shift_mm:
        k = int(np.argmax(shift))
        reason = (
            f"The refinement would move the {names[k]} by {shift[k]:.2f} mm, more than the "
            f"limit of {max_shift_mm:g} mm: the paired-point registration and the surface "
            "disagree; check the fiducials before trusting either."
        )
    if reason is None:
        return result
    return SurfaceRefinement(
        **{
            **result.__dict__,
            "bone_T_image": start,
            "accepted": False,
            "reason": reason,
        }
    )
