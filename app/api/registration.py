"""Point-based rigid registration of image to bone (robot/navigation) frame."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, HTTPException, status

from app import schemas
from app.deps import ManagerDep, StoreDep
from services import registration

router = APIRouter(
    prefix="/api/registration", tags=["registration"], responses=schemas.ERROR_RESPONSES
)


@router.post("")
def register(
    body: schemas.RegistrationIn, store: StoreDep, manager: ManagerDep
) -> schemas.RegistrationOut:
    """Kabsch/Umeyama without scale: bone_T_image, FRE and per-fiducial residuals."""
    reg = registration.register_rigid(np.asarray(body.image_points), np.asarray(body.bone_points))
    tre, target_errors = None, None
    if (body.target_image_points is None) != (body.target_bone_points is None):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            "target_image_points and target_bone_points go together",
        )
    if body.target_image_points is not None and body.target_bone_points is not None:
        errs = reg.tre_mm(np.asarray(body.target_image_points), np.asarray(body.target_bone_points))
        target_errors = np.asarray(errs).tolist()
        tre = float(np.sqrt(np.mean(np.square(errs))))
    out = schemas.RegistrationOut(
        bone_T_image=reg.bone_T_image.tolist(),
        fre_mm=float(reg.fre_mm),
        residuals_mm=np.asarray(reg.residuals_mm).tolist(),
        tre_mm=tre,
        target_errors_mm=target_errors,
        plan_id=body.plan_id,
    )
    if body.plan_id is not None:
        store.update_plan(
            body.plan_id,
            bone_T_image=out.bone_T_image,
            registration={
                "fre_mm": out.fre_mm,
                "residuals_mm": out.residuals_mm,
                "tre_mm": tre,
                "n_fiducials": len(body.image_points),
            },
        )
        manager.registration_changed(body.plan_id, out.bone_T_image)  # IGTL re-frames now
    return out
