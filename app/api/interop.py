"""Interoperability: 3D Slicer markups, and ROS recordings for the material fit and for replay."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, File, Form, HTTPException, Query, Response, UploadFile, status
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from app import schemas
from app.api import runs as runs_api
from app.bridges import ros
from app.deps import ManagerDep, PlansDep, StoreDep
from app.http import content_disposition
from app.store import Store, safe_filename
from services import slicer

router = APIRouter(tags=["interop"], responses=schemas.ERROR_RESPONSES)

MEASURED_POINTS = 4000
"""Points of the recorded curve returned with a material fit (for the page's plot)."""

REPLAY_BATCH = 500  # ~8 ms of recognizer work: the event loop stays free for live robots
"""Samples per recognizer batch when a recording is replayed."""


class SlicerImportIn(BaseModel):
    """A Slicer markups document whose first Line markup gives entry and target."""

    model_config = ConfigDict(extra="forbid")

    scan_id: str
    document: dict[str, Any] = Field(description="the .mrk.json content (schema v1.0.x)")
    name: str | None = Field(default=None, max_length=255, description="default: the Line's")
    drill: schemas.DrillIn = Field(default_factory=schemas.DrillIn)
    simulation: schemas.SimulationIn = Field(default_factory=schemas.SimulationIn)
    material: schemas.MaterialIn = Field(default_factory=schemas.MaterialIn)
    recognition: schemas.RecognitionIn = Field(default_factory=schemas.RecognitionIn)


class RecordingOut(BaseModel):
    n_samples: int
    duration_s: float
    topic: str
    frame_id: str | None
    has_depth: bool = Field(description="depth came from a depth topic or column")


class IdentifyRecordingOut(schemas.IdentifyOut):
    recording: RecordingOut
    measured: dict[str, list[float]] | None = Field(
        default=None,
        description="the recorded thrust that was fitted: depth_mm and force_N (N), at most "
        f"{MEASURED_POINTS} points (evenly thinned), for drawing over the model",
    )


class ReplayOut(BaseModel):
    run: schemas.RunOut
    recording: RecordingOut


def _recording_out(rec: ros.WrenchRecording) -> RecordingOut:
    return RecordingOut(
        n_samples=rec.n,
        duration_s=rec.duration_s,
        topic=rec.topic,
        frame_id=rec.frame_id,
        has_depth=rec.depth_mm is not None,
    )


# --- 3D Slicer -----------------------------------------------------------------------------


_MRK = {"content": {"application/json": {}}, "description": "a Slicer markups document"}


@router.get("/api/plans/{plan_id}/slicer.mrk.json", response_class=Response, responses={200: _MRK})
def export_slicer(
    plan_id: str,
    plans: PlansDep,
    coordinate_system: Annotated[Literal["LPS", "RAS"], Query()] = "LPS",
) -> Response:
    """The plan's path as a Slicer Line markup, with the found boundaries (patient frame)."""
    plan = plans.get(plan_id)
    boundaries = (plan.simulation_summary or {}).get("boundaries_mm") or {}
    doc = slicer.path_to_markups(
        plan.path,
        name=plan.name or f"plan {plan_id[:8]}",
        boundaries_mm=boundaries,
        coordinate_system=coordinate_system,
        patient_T_image=plans.store.patient_T_image(plan.scan_id),
    )
    return Response(
        json.dumps(doc, indent=2, allow_nan=False),
        media_type="application/json",
        headers={"Content-Disposition": content_disposition(f"plan-{plan.id}.mrk.json")},
    )


@router.post("/api/plans/import-slicer", status_code=status.HTTP_201_CREATED)
def import_slicer(body: SlicerImportIn, plans: PlansDep) -> schemas.PlanOut:
    """A new plan on a scan from a Slicer Line markup (entry = first point, target = second)."""
    line = slicer.path_from_markups(
        body.document, patient_T_image=plans.store.patient_T_image(body.scan_id)
    )
    plan_in = schemas.PlanIn(
        scan_id=body.scan_id,
        name=(body.name if body.name is not None else line.name)[:255],
        entry_mm=list(line.path.entry_mm),
        target_mm=list(line.path.target_mm),
        drill=body.drill,
        simulation=body.simulation,
        material=body.material,
        recognition=body.recognition,
    )
    return plans.create(plan_in).out()


# --- ROS recordings ------------------------------------------------------------------------


_SUFFIXES = ros.BAG_SUFFIXES + ros.CSV_SUFFIXES
FileField = Annotated[
    UploadFile,
    File(description="ROS 1 .bag, ROS 2 .db3/.mcap or a .zip of the bag folder, or a CSV"),
]
TopicField = Annotated[
    str | None, Form(description="WrenchStamped topic; default the bag's only one")
]
DepthTopicField = Annotated[
    str | None, Form(description="std_msgs/Float64 or Float32 topic with the tip depth")
]
DepthScaleField = Annotated[
    float, Form(gt=0, le=1e6, description="multiplies the depth topic to give mm")
]


async def _save_upload(store: Store, file: UploadFile) -> tuple[Path, Path]:
    name = safe_filename(file.filename, default="recording")
    if not name.lower().endswith(_SUFFIXES):
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"file {name!r} has no supported extension (one of {', '.join(_SUFFIXES)})",
        )
    staging = store.staging_dir()
    target = staging / name
    with target.open("wb") as out:
        while block := await file.read(1 << 20):
            out.write(block)
    if target.stat().st_size == 0:
        shutil.rmtree(staging, ignore_errors=True)
        raise HTTPException(status.HTTP_400_BAD_REQUEST, f"file {name!r} is empty")
    return staging, target


async def _read(
    store: Store,
    file: UploadFile,
    *,
    topic: str | None,
    depth_topic: str | None,
    depth_scale: float,
) -> ros.WrenchRecording:
    staging, target = await _save_upload(store, file)
    try:
        return await run_in_threadpool(
            ros.read_recording,
            target,
            topic=topic or None,
            depth_topic=depth_topic or None,
            depth_scale=depth_scale,
            workdir=staging / "bag",
        )
    finally:
        shutil.rmtree(staging, ignore_errors=True)


@router.post("/api/plans/{plan_id}/identify-recording")
async def identify_recording(
    plan_id: str,
    store: StoreDep,
    plans: PlansDep,
    file: FileField,
    topic: TopicField = None,
    depth_topic: DepthTopicField = None,
    depth_scale: DepthScaleField = 1.0,
    start_time_s: Annotated[
        float,
        Form(
            ge=-1e6,
            le=1e6,
            description="s from the first sample when the tip is at "
            "the plan's start depth (simulation.x_start_mm); depth = feed from there",
        ),
    ] = 0.0,
    tare_s: Annotated[float, Form(ge=0, le=60, description="bias = mean of the first s")] = 0.2,
    layer_rule: Annotated[Literal["point", "tip"] | None, Form()] = None,
) -> IdentifyRecordingOut:
    """Fit the material (eq. 4) to a recorded wrench topic (ROS bag or CSV) on this plan."""
    plan = plans.get(plan_id)
    rec = await _read(store, file, topic=topic, depth_topic=depth_topic, depth_scale=depth_scale)
    params = plan.params

    measured: dict[str, list[float]] = {}

    def work() -> dict[str, Any]:
        curve = ros.thrust_curve(
            rec,
            axis_sensor=params.recognition.axis_sensor,
            feed_mm_s=params.drill.feed_mm_s,
            start_depth_mm=params.simulation.x_start_mm,
            start_time_s=start_time_s,
            tare_s=tare_s,
        )
        every = max(1, -(-curve[0].size // MEASURED_POINTS))
        measured["depth_mm"] = curve[0][::every].tolist()
        measured["force_N"] = curve[1][::every].tolist()
        return plans.identify(plan, curve, layer_rule=layer_rule)

    fields = await run_in_threadpool(work)
    return IdentifyRecordingOut(**fields, recording=_recording_out(rec), measured=measured)


@router.post("/api/plans/{plan_id}/replay", status_code=status.HTTP_201_CREATED)
async def replay_recording(
    plan_id: str,
    store: StoreDep,
    plans: PlansDep,
    manager: ManagerDep,
    file: FileField,
    topic: TopicField = None,
    depth_topic: DepthTopicField = None,
    depth_scale: DepthScaleField = 1.0,
    use_depth: Annotated[bool, Form(description="use the recorded depth when there is")] = True,
    start_time_s: Annotated[
        float | None,
        Form(
            ge=-1e6,
            le=1e6,
            description="when given, depth = start + feed (t - start_time_s)"
            "; by default the recognizer integrates the feed from the first sample",
        ),
    ] = None,
) -> ReplayOut:
    """Replay a recorded wrench topic into the recognizer as a new, stored run of the plan."""
    params = plans.get(plan_id).params
    rec = await _read(store, file, topic=topic, depth_topic=depth_topic, depth_scale=depth_scale)
    samples = ros.samples_of(
        rec,
        use_depth=use_depth,
        feed_mm_s=params.drill.feed_mm_s,
        start_depth_mm=params.simulation.x_start_mm,
        start_time_s=start_time_s,
    )
    lr = await run_in_threadpool(manager.open_run, plan_id, source="replay")
    # A recording is not a live stream: no stall watchdog (it runs for connected runs only).
    manager.release(lr)
    for i in range(0, len(samples), REPLAY_BATCH):
        await manager.ingest(lr, samples[i : i + REPLAY_BATCH])
    run_row = await run_in_threadpool(store.run, lr.id)
    out = await run_in_threadpool(
        runs_api.run_out, store, manager, run_row, samples=False, wrench=False
    )
    return ReplayOut(run=out, recording=_recording_out(rec))
