"""Plans: a screw path on a scan, its simulation, plot, material fit, export and import."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from app import planning, plots, schemas
from app.api.scans import forget_runs, live_runs
from app.db import PlanRow, utcnow
from app.deps import ManagerDep, SimsDep, StoreDep
from app.errors import validation_detail
from app.http import content_disposition
from app.store import Conflict, Store, new_id
from services import force, identify, registration

router = APIRouter(prefix="/api/plans", tags=["plans"], responses=schemas.ERROR_RESPONSES)


def _aware(dt: datetime) -> datetime:
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


def _bone(row: PlanRow, p: list[float]) -> list[float] | None:
    if row.bone_T_image is None:
        return None
    m = np.asarray(row.bone_T_image, dtype=float)
    return (m[:3, :3] @ np.asarray(p) + m[:3, 3]).tolist()


def plan_out(row: PlanRow) -> schemas.PlanOut:
    params = schemas.PlanParams.model_validate(row.params)
    return schemas.PlanOut(
        id=row.id,
        scan_id=row.scan_id,
        name=row.name,
        created_at=_aware(row.created_at),
        **params.model_dump(),
        bone_T_image=row.bone_T_image,
        entry_bone_mm=_bone(row, params.entry_mm),
        target_bone_mm=_bone(row, params.target_mm),
        registration=row.registration,
        simulation_summary=row.simulation,
    )


def plan_result(
    store: Store, sims: planning.SimulationCache, row: PlanRow
) -> force.SimulationResult:
    params = schemas.PlanParams.model_validate(row.params)
    return sims.get(store.index(row.scan_id), row.scan_id, params)


@router.post("", status_code=status.HTTP_201_CREATED)
def create_plan(body: schemas.PlanIn, store: StoreDep, sims: SimsDep) -> schemas.PlanOut:
    """Store a screw path with its drill, material and recognition settings, and simulate it."""
    params = schemas.PlanParams.model_validate(body.model_dump(exclude={"scan_id", "name"}))
    planning.path_of(params)  # refuses a zero-length or non-finite path before storing
    result = sims.get(store.index(body.scan_id), body.scan_id, params)
    row = PlanRow(
        id=new_id(),
        scan_id=body.scan_id,
        name=body.name,
        created_at=utcnow(),
        params=params.model_dump(),
        simulation=planning.summary_of(result),
    )
    return plan_out(store.add_plan(row))


@router.get("")
def list_plans(store: StoreDep, scan_id: str | None = None) -> list[schemas.PlanOut]:
    """All plans (of one scan when ``scan_id`` is given), oldest first."""
    return [plan_out(r) for r in store.plans(scan_id)]


@router.get("/{plan_id}")
def get_plan(plan_id: str, store: StoreDep) -> schemas.PlanOut:
    """One plan."""
    return plan_out(store.plan(plan_id))


@router.post("/{plan_id}/simulate")
def simulate(
    plan_id: str, store: StoreDep, sims: SimsDep, body: schemas.SimulateIn | None = None
) -> schemas.SimulationOut:
    """Simulate the thrust force along the plan's path (overrides apply to this call only)."""
    row = store.plan(plan_id)
    params = planning.with_overrides(schemas.PlanParams.model_validate(row.params), body)
    return planning.simulation_out(sims.get(store.index(row.scan_id), row.scan_id, params))


def _plot(
    plan_id: str, store: Store, sims: planning.SimulationCache, fmt: Literal["png", "svg"]
) -> Response:
    row = store.plan(plan_id)
    data = plots.force_plot(
        plan_result(store, sims, row), fmt=fmt, title=row.name or f"plan {plan_id[:8]}"
    )
    return Response(data, media_type="image/png" if fmt == "png" else "image/svg+xml")


_IMAGE = {"content": {"image/png": {}}, "description": "the force-depth plot"}


@router.get("/{plan_id}/force.png", response_class=Response, responses={200: _IMAGE})
def force_png(plan_id: str, store: StoreDep, sims: SimsDep) -> Response:
    """The force-depth plot with layers, boundaries, thresholds and key parameters (PNG)."""
    return _plot(plan_id, store, sims, "png")


@router.get(
    "/{plan_id}/force.svg",
    response_class=Response,
    responses={200: {"content": {"image/svg+xml": {}}, "description": "the force-depth plot"}},
)
def force_svg(plan_id: str, store: StoreDep, sims: SimsDep) -> Response:
    """The force-depth plot (SVG)."""
    return _plot(plan_id, store, sims, "svg")


_IDENTIFY_BODY = {
    "requestBody": {
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/IdentifyIn"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "file": {"type": "string", "format": "binary"},
                        "layer_rule": {"type": "string", "enum": ["point", "tip"]},
                    },
                    "required": ["file"],
                }
            },
            "text/csv": {"schema": {"type": "string"}},
        },
        "required": True,
    }
}


async def _identify_input(request: Request) -> tuple[Any, Literal["point", "tip"] | None, bool]:
    """(curve, layer_rule, from_csv) from a JSON body, a CSV body or a multipart CSV upload."""
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/form-data"):
        async with request.form(max_files=1, max_fields=4) as form:
            upload = form.get("file")
            rule = form.get("layer_rule")
            if upload is None or isinstance(upload, str):
                raise HTTPException(
                    status.HTTP_422_UNPROCESSABLE_CONTENT, "multipart body needs a 'file' CSV"
                )
            if rule not in (None, "point", "tip"):
                raise HTTPException(
                    status.HTTP_422_UNPROCESSABLE_CONTENT, "layer_rule must be 'point' or 'tip'"
                )
            return await upload.read(), rule, True  # type: ignore[return-value]
    raw = await request.body()
    if ctype.startswith("text/csv") or ctype.startswith("text/plain"):
        return raw, None, True
    try:
        body = schemas.IdentifyIn.model_validate_json(raw)
    except ValidationError as exc:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, validation_detail(exc.errors())
        ) from None
    if len(body.depth_mm) != len(body.force_N):
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"depth_mm has {len(body.depth_mm)} values but force_N has {len(body.force_N)}",
        )
    return (np.asarray(body.depth_mm), np.asarray(body.force_N)), body.layer_rule, False


@router.post("/{plan_id}/identify", openapi_extra=_IDENTIFY_BODY)
async def identify_material(
    plan_id: str, request: Request, store: StoreDep, sims: SimsDep
) -> schemas.IdentifyOut:
    """Fit the material parameters (eq. 4) to a measured force curve on this plan's path."""
    curve, rule, from_csv = await _identify_input(request)
    row = store.plan(plan_id)

    def work() -> identify.MaterialFit:
        params = schemas.PlanParams.model_validate(row.params)
        c = (
            identify.read_force_csv(bytes(curve), axis_sensor=params.recognition.axis_sensor)
            if from_csv
            else curve
        )
        return identify.fit_material(plan_result(store, sims, row), c, layer_rule=rule)

    fit = await run_in_threadpool(work)
    return schemas.IdentifyOut(**schemas.IdentifyOut.fields_of(fit))


def export_doc(store: Store, row: PlanRow) -> schemas.ExportDoc:
    scan = store.scan(row.scan_id)
    out = plan_out(row)
    return schemas.ExportDoc(
        plan=out,
        scan={
            "id": scan.id,
            "name": scan.name,
            "kind": scan.kind,
            "sha256": scan.sha256,
            "n_points": scan.n_points,
            "spacing_mm": scan.meta.get("spacing_mm"),
            "phantom_spec": scan.meta.get("phantom_spec"),
            # the plan's points are in the image frame; this maps them to patient LPS (mm)
            "patient_T_image": store.patient_T_image(scan.id).tolist(),
            "frame_source": scan.frame_source or "assumed",
        },
        path_bone=None
        if row.bone_T_image is None
        else {"entry_mm": out.entry_bone_mm, "target_mm": out.target_bone_mm, "frame": "bone"},
    )


@router.get("/{plan_id}/export")
def export_plan(plan_id: str, store: StoreDep) -> Response:
    """The whole plan as a versioned JSON document, as a download."""
    doc = export_doc(store, store.plan(plan_id))
    return Response(
        doc.model_dump_json(indent=2),
        media_type="application/json",
        headers={"Content-Disposition": content_disposition(f"plan-{doc.plan.id}.json")},
    )


@router.post(
    "/import",
    status_code=status.HTTP_201_CREATED,
    responses={200: {"description": "the same plan is stored already: the stored plan"}},
)
def import_plan(
    doc: schemas.ImportDoc, store: StoreDep, sims: SimsDep, response: Response
) -> schemas.PlanOut:
    """Store a plan from its exported document, on any installation holding its scan.

    The scan is found by its checksum, whatever its id here. A plan whose id is taken gets a
    copy under a new id (201), unless it is the same plan (200, nothing stored).
    """
    p = doc.plan
    scan = store.scan_for_import(doc.scan, p.scan_id)
    params = schemas.PlanParams.model_validate(
        p.model_dump(include=set(schemas.PlanParams.model_fields))
    )
    existing = store.find_plan(p.id)
    if existing is not None and same_plan(existing, scan.id, p, params):
        response.status_code = status.HTTP_200_OK
        return plan_out(existing)
    result = sims.get(store.index(scan.id), scan.id, params)
    if p.bone_T_image is not None:  # issue 17: rigid, bounded, and agreeing with its fiducials
        reg = p.registration or {}
        paired = reg.get("method", "paired-point") == "paired-point"
        registration.check_imported(
            p.bone_T_image,
            image_points=reg.get("image_points") if paired else None,
            bone_points=reg.get("bone_points") if paired else None,
            points_image=np.array([params.entry_mm, params.target_mm]),
        )
    row = PlanRow(
        id=p.id if existing is None else new_id(),
        scan_id=scan.id,
        name=p.name,
        created_at=p.created_at if existing is None else utcnow(),
        params=params.model_dump(),
        bone_T_image=p.bone_T_image,
        registration=p.registration,
        simulation=planning.summary_of(result),
    )
    return plan_out(store.add_plan(row))


def same_plan(
    row: PlanRow, scan_id: str, doc_plan: schemas.PlanOut, params: schemas.PlanParams
) -> bool:
    """Whether a stored plan is the document's plan: same scan, name, parameters and frame."""
    return (
        row.scan_id == scan_id
        and row.name == doc_plan.name
        and schemas.PlanParams.model_validate(row.params) == params
        and row.bone_T_image == doc_plan.bone_T_image
        and (row.registration or None) == (doc_plan.registration or None)
    )


@router.patch("/{plan_id}")
def rename_plan(plan_id: str, body: schemas.RenameIn, store: StoreDep) -> schemas.PlanOut:
    """Rename a plan (its display name; the path, parameters and runs stay)."""
    return plan_out(store.update_plan(plan_id, name=body.name))


@router.delete("/{plan_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_plan(plan_id: str, store: StoreDep, manager: ManagerDep) -> Response:
    """Delete a plan with its stored runs; refused while one of its runs is live."""
    store.plan(plan_id)
    busy = live_runs(manager, [plan_id])
    if busy:
        raise Conflict(f"plan {plan_id!r} has a live run ({', '.join(busy)}): stop it first")
    store.delete_plan(plan_id)
    forget_runs(manager, [plan_id])
    return Response(status_code=status.HTTP_204_NO_CONTENT)
