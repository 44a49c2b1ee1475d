"""Recorded live runs and demo drilling."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from app import schemas
from app.db import RunRow
from app.deps import ManagerDep, StoreDep
from app.live import Busy, RunManager
from app.store import Store
from services import prediction, recognizer
from services.force import KeyParameters
from services.recognizer import DrillState

router = APIRouter(tags=["runs"], responses=schemas.ERROR_RESPONSES)


def run_out(
    store: Store, manager: RunManager, row: RunRow, *, samples: bool, wrench: bool
) -> schemas.RunOut:
    live = manager.runs.get(row.id)
    transitions = store.transitions(row.id)
    switch: dict[str, float | None] = dict.fromkeys(recognizer.SWITCH_NAMES)
    if live is not None:
        switch = live.rec.switch_positions
    else:
        for t in transitions:
            if t.kind == "state" and 2 <= t.state <= 5:
                switch[f"P_s{t.state}"] = t.depth_mm
    plan = store.plan(row.plan_id)
    summ = plan.simulation or {}
    kp = summ.get("key_parameters")
    accuracy = None
    if kp is not None:
        accuracy = prediction.accuracy_report(
            switch, summ.get("predicted_switch_mm") or {}, KeyParameters(**kp)
        )
    gaps = list(live.gaps) if live is not None else manager.unstored.get(row.id, [])
    n = live.n_samples if live is not None else max([row.n_samples] + [g[1] + 1 for g in gaps])
    state = int(live.rec.state) if live is not None else row.state
    out = schemas.RunOut(
        id=row.id,
        plan_id=row.plan_id,
        source=row.source,
        created_at=row.created_at,
        updated_at=row.updated_at,
        active=live is not None and live.connected,
        n_samples=n,
        stored_through=live.stored_through if live is not None else row.n_samples - 1,
        gaps=gaps,
        state=state,
        state_name=DrillState(state).label,
        stop=live.stopped if live is not None else row.stop,
        reason=live.reason if live is not None else row.reason,
        switch_positions=schemas.SwitchPositions(**switch),
        transitions=[
            schemas.TransitionOut(
                seq=t.seq,
                t_s=t.t_s,
                depth_mm=t.depth_mm,
                kind=t.kind,  # type: ignore[arg-type]
                state=t.state,
                state_name=DrillState(t.state).label,
                reason=t.reason,
            )
            for t in transitions
        ],
        accuracy=accuracy,
    )
    if samples:
        rows = store.samples(row.id)
        out.samples = schemas.RunSamplesOut(
            t_s=[r.t_s for r in rows],
            depth_mm=[r.est_depth_mm for r in rows],
            thrust_N=[r.thrust_n for r in rows],
            state=[r.state for r in rows],
            wrench=[[r.fx, r.fy, r.fz, r.tx, r.ty, r.tz] for r in rows] if wrench else None,
        )
    return out


class StopIn(BaseModel):
    """Why the run is stopped by hand (stored with the stop)."""

    model_config = ConfigDict(extra="forbid")
    reason: str = Field(default="from the live monitor", min_length=1, max_length=200)


class StopOut(BaseModel):
    run_id: str
    stop: bool
    reason: str | None
    stored: bool


@router.post("/api/plans/{plan_id}/demo-run", status_code=status.HTTP_202_ACCEPTED)
async def demo_run(
    plan_id: str,
    manager: ManagerDep,
    body: schemas.DemoRunIn | None = None,
    takeover: Annotated[
        bool, Query(description="stop the plan's connected run and take its place")
    ] = False,
) -> schemas.DemoRunOut:
    """Start the wrench simulator streaming into a new run of the plan, in the background."""
    from app.live import demo

    opts = body or schemas.DemoRunIn()
    try:
        prepared = await run_in_threadpool(demo.prepare, manager, plan_id, opts, takeover=takeover)
    except Busy as exc:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc)) from None
    lr = manager.launch_demo(*prepared, opts)
    return schemas.DemoRunOut(run_id=lr.id)


@router.post("/api/runs/{run_id}/stop")
async def stop_run(run_id: str, manager: ManagerDep, body: StopIn | None = None) -> StopOut:
    """STOP a streaming run now: told to the robot in its next answer, stored with the reason."""
    out = await manager.manual_stop(run_id, (body or StopIn()).reason.strip() or "manual")
    return StopOut(**out)


@router.get("/api/plans/{plan_id}/runs")
def plan_runs(plan_id: str, store: StoreDep, manager: ManagerDep) -> list[schemas.RunOut]:
    """The plan's recorded runs (without their samples), oldest first."""
    store.plan(plan_id)
    return [run_out(store, manager, r, samples=False, wrench=False) for r in store.runs(plan_id)]


@router.get("/api/runs/{run_id}")
async def get_run(
    run_id: str,
    store: StoreDep,
    manager: ManagerDep,
    samples: Annotated[bool, Query(description="include every stored sample")] = True,
    wrench: Annotated[bool, Query(description="include the raw wrenches")] = False,
) -> schemas.RunOut:
    """One run: samples, states, switch positions, stop events and the accuracy report."""
    await manager.flushed(run_id)  # what was recognized before this request is in the store
    row = await run_in_threadpool(store.run, run_id)
    return await run_in_threadpool(run_out, store, manager, row, samples=samples, wrench=wrench)
