"""Point-based rigid registration of image to bone (robot/navigation) frame, judged with reasons."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, Request, status

from app import schemas
from app.compute import ComputePool, index_files_of, open_index
from app.db import PlanRow
from app.deps import ManagerDep, StoreDep
from app.store import Conflict, Store
from services import registration
from services.path import CloudIndex
from services.sweep import IndexFiles

router = APIRouter(
    prefix="/api/registration", tags=["registration"], responses=schemas.ERROR_RESPONSES
)

WARN_FRE_MM = 1.0  # issue 17: FRE above 1 mm is a warning; the refusal level is a setting
NAMES = ("entry", "target")


def _plan_points(row: PlanRow) -> np.ndarray:
    params = schemas.PlanParams.model_validate(row.params)
    return np.array([params.entry_mm, params.target_mm], dtype=np.float64)


def _pair(values: np.ndarray) -> schemas.AtEntryTarget:
    return schemas.AtEntryTarget(entry=float(values[0]), target=float(values[1]))


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def refine_job(
    index: CloudIndex | IndexFiles,
    paired: np.ndarray,
    surface_points: list[list[float]],
    *,
    spacing_mm: list[float] | None,
    points_image: np.ndarray,
    max_shift_mm: float,
) -> registration.SurfaceRefinement:
    """The surface ICP refinement against the scan's bone (a compute job: open3d's ICP and the
    solid-point selection hold the GIL for their whole run)."""
    idx = open_index(index)
    vol = idx.cloud.point_volume_mm3
    if spacing_mm:  # a reconstructed scan: its voxel edges
        sp = (float(spacing_mm[0]), float(spacing_mm[1]), float(spacing_mm[2]))
    else:  # a ready cloud: a cube of its point volume, or nothing known
        edge = float(vol) ** (1 / 3) if vol else 0.0
        sp = (edge, edge, edge)
    return registration.refine_with_surface(
        paired,
        np.asarray(surface_points, dtype=np.float64),
        registration.solid_points(idx.points_mm, idx.weights),
        points_image=points_image,
        point_names=NAMES,
        voxel_mm=max(0.3, min(sp)),
        close_mm=max(1.0, 0.75 * max(sp)),
        point_spacing_mm=sp,
        max_shift_mm=max_shift_mm,
    )


def _refine(
    store: Store,
    pool: ComputePool | None,
    row: PlanRow,
    paired: np.ndarray,
    surface_points: list[list[float]],
    max_shift_mm: float,
) -> registration.SurfaceRefinement:
    spacing = store.scan(row.scan_id).meta.get("spacing_mm")
    kw: dict[str, Any] = {
        "spacing_mm": spacing,
        "points_image": _plan_points(row),
        "max_shift_mm": max_shift_mm,
    }
    if pool is None:
        return refine_job(store.index(row.scan_id), paired, surface_points, **kw)
    files = index_files_of(store.scans_dir / row.scan_id)
    return pool.run(refine_job, files, paired, surface_points, **kw)


def _refinement_out(ref: registration.SurfaceRefinement) -> schemas.RefinementOut:
    return schemas.RefinementOut(
        accepted=ref.accepted,
        reason=ref.reason,
        converged=ref.converged,
        fitness=ref.fitness,
        inlier_rmse_mm=_finite_or_none(ref.inlier_rmse_mm),
        surface_rms_mm=_finite_or_none(ref.surface_rms_mm),
        shift_mm=_pair(ref.shift_mm),
        uncertainty_mm=_finite_or_none(ref.uncertainty_mm),
        n_points=ref.n_points,
        n_surface=ref.n_surface,
        paired_bone_T_image=np.asarray(ref.initial_bone_T_image).tolist(),
        warnings=list(ref.warnings),
    )


@router.post("")
def register(
    body: schemas.RegistrationIn, store: StoreDep, manager: ManagerDep, request: Request
) -> schemas.RegistrationOut:
    """Register paired fiducials: bone_T_image, FRE, residuals, warnings and TRE at the plan."""
    if (body.target_image_points is None) != (body.target_bone_points is None):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            "target_image_points and target_bone_points go together",
        )
    if body.surface_points is not None and body.plan_id is None:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            "surface_points need plan_id: they are matched against the plan's scan",
        )
    row = store.plan(body.plan_id) if body.plan_id is not None else None
    max_fre_mm = float(request.app.state.settings.max_fre_mm)
    check = registration.check_registration(
        np.asarray(body.image_points),
        np.asarray(body.bone_points),
        targets_image=None if row is None else _plan_points(row),
        target_names=NAMES if row is not None else None,
        warn_fre_mm=min(WARN_FRE_MM, max_fre_mm),  # a stricter limit also lowers the warning
        max_fre_mm=max_fre_mm,
    )
    reg = check.registration
    bone_t_image = np.asarray(reg.bone_T_image)
    warnings = list(check.warnings)
    refinement = None
    note = ""  # on the TRE sentence, when the surface refinement is accepted
    if row is not None and body.surface_points is not None:
        pool = request.app.state.compute
        ref = _refine(store, pool, row, bone_t_image, body.surface_points, body.max_shift_mm)
        refinement = _refinement_out(ref)
        if ref.accepted:
            bone_t_image = np.asarray(ref.bone_T_image)
            note = (
                " The transform is then refined on the bone surface: this estimate is that of the "
                "fiducials alone; the surface fit has a noise-only uncertainty of "
                f"{ref.uncertainty_mm:.2f} mm (biases of the scan surface not counted)."
            )
        else:
            warnings.append(
                f"Surface refinement refused: {ref.reason} The paired-point result stands."
            )
        warnings.extend(ref.warnings)

    observed, target_errors = None, None
    if body.target_image_points is not None and body.target_bone_points is not None:
        # measured with the transform this answer carries (refined, when it was)
        final = registration.Registration(bone_t_image, reg.fre_mm, reg.residuals_mm)
        errs = final.tre_mm(
            np.asarray(body.target_image_points), np.asarray(body.target_bone_points)
        )
        target_errors = np.asarray(errs).tolist()
        observed = float(np.sqrt(np.mean(np.square(errs))))
    tre = check.tre
    out = schemas.RegistrationOut(
        bone_T_image=bone_t_image.tolist(),
        fre_mm=float(reg.fre_mm),
        residuals_mm=np.asarray(reg.residuals_mm).tolist(),
        leave_one_out_error_mm=[_finite_or_none(v) for v in check.leave_one_out_error_mm],
        flagged_fiducials=list(check.flagged),
        scale=check.scale,
        fle_mm=check.fle_mm,
        tre_mm=None if tre is None else _pair(tre.rms_mm),
        tre_p95_mm=None if tre is None else _pair(tre.p95_mm),
        tre_sentence=None if tre is None else registration.tre_sentence(check, NAMES) + note,
        observed_tre_mm=observed,
        target_errors_mm=target_errors,
        warnings=warnings,
        findings=[
            schemas.FindingOut(
                code=f.code, severity=f.severity, message=f.message, fiducials=list(f.fiducials)
            )
            for f in check.findings
        ],
        refinement=refinement,
        plan_id=body.plan_id,
    )
    if row is None or not body.store:
        return out
    refusals = check.refusals(accept_high_fre=body.accept_high_fre)
    if refusals:
        hint = (
            ' Send "accept_high_fre": true to store it anyway (the plan is then marked).'
            if all(f.code == "fre_refused" for f in check.findings if f.severity == "refuse")
            else ""
        )
        raise Conflict("Not stored on the plan: " + " ".join(refusals) + hint)
    high = any(f.code == "fre_refused" for f in check.findings)
    record: dict[str, Any] = {
        "fre_mm": out.fre_mm,
        "residuals_mm": out.residuals_mm,
        "n_fiducials": len(body.image_points),
        "tre_mm": None if out.tre_mm is None else out.tre_mm.model_dump(),
        "tre_p95_mm": None if out.tre_p95_mm is None else out.tre_p95_mm.model_dump(),
        "fle_mm": out.fle_mm,
        "warnings": warnings,
        "accepted_high_fre": high,
        "max_fre_mm": max_fre_mm,
        "method": "paired-point + surface ICP"
        if refinement is not None and refinement.accepted
        else "paired-point",
        "image_points": [list(map(float, p)) for p in body.image_points],
        "bone_points": [list(map(float, p)) for p in body.bone_points],
        "refinement": None if refinement is None else refinement.model_dump(),
    }
    store.update_plan(row.id, bone_T_image=out.bone_T_image, registration=record)
    manager.registration_changed(row.id, out.bone_T_image)  # the IGTL tip re-frames now
    return out.model_copy(update={"stored": True, "accepted_high_fre": high})
