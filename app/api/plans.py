"""Plans: a screw path on a scan, its simulation, plot, material fit, export and import."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.concurrency import run_in_threadpool
from pydantic import ValidationError

from app import plots, schemas
from app.api.scans import forget_runs, live_runs, runs_paused
from app.deps import ManagerDep, PlansDep
from app.errors import validation_detail
from app.http import content_disposition
from app.plans import Plans, fit_fields, safety_of

router = APIRouter(prefix="/api/plans", tags=["plans"], responses=schemas.ERROR_RESPONSES)

_BUSY: dict[int | str, dict[str, Any]] = {
    429: {"model": schemas.ErrorOut, "description": "the compute pool is full: try again"},
    503: {"model": schemas.ErrorOut, "description": "a compute worker died: try again"},
}


@router.post("", status_code=status.HTTP_201_CREATED, responses=_BUSY)
async def create_plan(
    body: schemas.PlanIn,
    plans: PlansDep,
    require_bone: Annotated[
        bool,
        Query(description="refuse (422, nothing stored) a path along which no bone is found"),
    ] = False,
) -> schemas.PlanOut:
    """Store a screw path with its drill, material and recognition settings, and simulate it."""
    return (await plans.create_async(body, require_bone=require_bone)).out()


@router.get("")
def list_plans(plans: PlansDep, scan_id: str | None = None) -> list[schemas.PlanOut]:
    """All plans (of one scan when ``scan_id`` is given), oldest first."""
    return [p.out() for p in plans.find(scan_id)]


@router.get("/{plan_id}")
def get_plan(plan_id: str, plans: PlansDep) -> schemas.PlanOut:
    """One plan."""
    return plans.get(plan_id).out()


@router.post("/{plan_id}/simulate", response_model=schemas.SimulationOut, responses=_BUSY)
async def simulate(
    plan_id: str, plans: PlansDep, body: schemas.SimulateIn | None = None
) -> Response:
    """Simulate the thrust force along the plan's path (overrides merged field by field)."""
    # the event loop only awaits: the simulation and its JSON answer are made in a compute
    # worker (a known plan's parameters are read from memory, an unknown one in a thread)
    answer = await plans.simulation_answer_async(plan_id, body)
    return Response(answer, media_type="application/json")


async def _plot(plan_id: str, plans: Plans, fmt: Literal["png", "svg"]) -> Response:
    plan = await run_in_threadpool(plans.get, plan_id)
    result = await plans.simulate_params_async(plan.scan_id, plan.params)
    data = await plans.compute_async(
        plots.force_plot,
        result,
        fmt=fmt,
        title=plan.name or f"plan {plan_id[:8]}",
        safety=safety_of(result, plan.params.recognition),
    )
    return Response(data, media_type="image/png" if fmt == "png" else "image/svg+xml")


_IMAGE: dict[str, Any] = {"content": {"image/png": {}}, "description": "the force-depth plot"}
_SVG: dict[str, Any] = {"content": {"image/svg+xml": {}}, "description": "the force-depth plot"}


@router.get("/{plan_id}/force.png", response_class=Response, responses={200: _IMAGE, **_BUSY})
async def force_png(plan_id: str, plans: PlansDep) -> Response:
    """The force-depth plot with layers, boundaries, thresholds and key parameters (PNG)."""
    return await _plot(plan_id, plans, "png")


@router.get(
    "/{plan_id}/force.svg",
    response_class=Response,
    responses={200: _SVG, **_BUSY},
)
async def force_svg(plan_id: str, plans: PlansDep) -> Response:
    """The force-depth plot (SVG)."""
    return await _plot(plan_id, plans, "svg")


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


@router.post("/{plan_id}/identify", openapi_extra=_IDENTIFY_BODY, responses=_BUSY)
async def identify_material(plan_id: str, request: Request, plans: PlansDep) -> schemas.IdentifyOut:
    """Fit the material parameters (eq. 4) to a measured force curve on this plan's path."""
    curve, rule, from_csv = await _identify_input(request)
    plan = await run_in_threadpool(plans.get, plan_id)
    result = await plans.simulate_params_async(plan.scan_id, plan.params)
    fields = await plans.compute_async(
        fit_fields,
        result,
        curve,
        layer_rule=rule,
        csv_axis=plan.params.recognition.axis_sensor if from_csv else None,
    )
    return schemas.IdentifyOut(**fields)


@router.get("/{plan_id}/export")
def export_plan(plan_id: str, plans: PlansDep) -> Response:
    """The whole plan as a versioned JSON document, as a download."""
    doc = plans.export(plans.get(plan_id))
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
def import_plan(doc: schemas.ImportDoc, plans: PlansDep, response: Response) -> schemas.PlanOut:
    """Store a plan from its exported document, on any installation holding its scan.

    The scan is found by its checksum, whatever its id here. A plan whose id is taken gets a
    copy under a new id (201), unless it is the same plan (200, nothing stored).
    """
    plan, created = plans.import_doc(doc)
    if not created:
        response.status_code = status.HTTP_200_OK
    return plan.out()


@router.patch("/{plan_id}")
def rename_plan(plan_id: str, body: schemas.RenameIn, plans: PlansDep) -> schemas.PlanOut:
    """Rename a plan (its display name; the path, parameters and runs stay)."""
    return plans.rename(plans.get(plan_id), body.name).out()


@router.delete("/{plan_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_plan(plan_id: str, plans: PlansDep, manager: ManagerDep) -> Response:
    """Delete a plan with its stored runs; refused while one of its runs is live."""
    plan = plans.get(plan_id)
    with runs_paused(manager):
        plans.delete(plan, live_run_ids=live_runs(manager, [plan_id]))
    forget_runs(manager, [plan_id])
    return Response(status_code=status.HTTP_204_NO_CONTENT)
