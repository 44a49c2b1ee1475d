"""Trajectory sweep of a plan (issue 18.4): candidate paths around it, judged and ranked."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status

from app import schemas
from app.deps import PlansDep
from app.plans import Plans
from app.sweeps import SweepBusy, SweepRunner, SweepUnavailable
from services.sweep import SweepCandidate, SweepResult

router = APIRouter(prefix="/api/plans", tags=["plans"], responses=schemas.ERROR_RESPONSES)

_BUSY: dict[int | str, dict[str, Any]] = {
    429: {"model": schemas.ErrorOut, "description": "another sweep is running"},
    503: {"model": schemas.ErrorOut, "description": "the configured Dask cluster is unusable"},
}


@router.post("/{plan_id}/sweep", responses=_BUSY)
async def sweep_plan(
    plan_id: str, plans: PlansDep, request: Request, body: schemas.SweepIn | None = None
) -> schemas.SweepOut:
    """Simulate candidate paths around the plan and rank those whose automatic stop can work."""
    runner: SweepRunner = request.app.state.sweeps
    try:
        return await runner.submit(
            lambda: _sweep(plans, runner, plan_id, body or schemas.SweepIn())
        )
    except SweepBusy as exc:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS, str(exc), headers={"Retry-After": "5"}
        ) from exc
    except SweepUnavailable as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from exc


def _sweep(
    plans: Plans, runner: SweepRunner, plan_id: str, body: schemas.SweepIn
) -> schemas.SweepOut:
    t0 = time.perf_counter()
    plan = plans.get(plan_id)
    result = plans.sweep(plan, body, runner)
    return sweep_out(
        result, plan_id=plan.id, executor=runner.kind, elapsed_ms=1e3 * (time.perf_counter() - t0)
    )


def _candidate_out(c: SweepCandidate, rank: int | None) -> schemas.SweepCandidateOut:
    d: dict[str, Any] = c.as_dict()
    d["predicted_switch_mm"] = schemas.SwitchPositions(**d["predicted_switch_mm"])
    return schemas.SweepCandidateOut(rank=rank, **d)


def sweep_out(
    r: SweepResult, *, plan_id: str, executor: str, elapsed_ms: float
) -> schemas.SweepOut:
    rank = {n: i + 1 for i, n in enumerate(r.ranking)}
    candidates = [_candidate_out(c, rank.get(c.number)) for c in r.candidates]
    e1, e2, u = r.frame
    return schemas.SweepOut(
        plan_id=plan_id,
        radius_mm=r.radius_mm,
        cone_deg=r.cone_deg,
        n_feasible=r.n_feasible,
        ranking=list(r.ranking),
        best=candidates[r.ranking[0]] if r.ranking else None,
        surface_point_mm=list(r.surface_point_mm),
        frame=schemas.SweepFrame(e1=list(e1), e2=list(e2), axis=list(u)),
        candidates=candidates,
        warnings=list(r.warnings),
        executor=executor,  # type: ignore[arg-type]
        elapsed_ms=elapsed_ms,
    )
