"""Point-based rigid registration of fiducials, image frame -> bone frame (spec section 1).

``bone_T_image`` is the rigid transform (rotation and translation, no scaling) that best maps
fiducials measured in the Micro-CT image frame onto the same fiducials measured in the
navigation/robot (bone) frame, in the least-squares sense: the Kabsch/Umeyama solution by one
SVD of the 3 x 3 cross-covariance, with the determinant sign fix that keeps the rotation proper
(``det R = +1``) even when the best orthogonal fit would be a reflection (coplanar fiducials
with noise, or a mirrored point set).

FRE is the RMS distance between the transformed image fiducials and their bone counterparts;
TRE is the distance at target points that were not used for the fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.errors import DomainError

__all__ = ["InvalidFiducials", "Registration", "register_rigid"]


class InvalidFiducials(DomainError):
    """Fiducial pairs from which no rigid transform can be found (too few, NaN, collinear...)."""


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

    p_mean, q_mean = p.mean(axis=0), q.mean(axis=0)
    h = (p - p_mean).T @ (q - q_mean)
    u, _, vt = np.linalg.svd(h)
    # The sign fix: flip the axis of the smallest singular value when U V^T would reflect.
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = q_mean - rot @ p_mean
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
