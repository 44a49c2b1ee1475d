"""Scans: upload a Micro-CT (or a ready cloud), make a phantom, read the cloud."""

from __future__ import annotations

import math
import shutil
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, Query, Response, UploadFile, status

from app import schemas
from app.db import IDENTITY_4X4, ScanRow
from app.deps import ManagerDep, PlansDep, StoreDep
from app.live import RunManager
from app.store import Conflict, Store, safe_filename
from services.phantom import PhantomSpec

router = APIRouter(prefix="/api/scans", tags=["scans"], responses=schemas.ERROR_RESPONSES)

SUFFIXES = (".npy", ".npz", ".tif", ".tiff", ".zip", ".ply", ".pcd", ".nii", ".nii.gz", ".dcm")


def scan_out(row: ScanRow, *, show_patient_name: bool = False) -> schemas.ScanOut:
    """A scan row as the HTTP answer; the patient's name only when the settings allow."""
    m = row.meta
    study = dict(m["study"]) if m.get("study") else None
    if study is not None and not show_patient_name:
        study["patient_name"] = None
    return schemas.ScanOut(
        id=row.id,
        name=row.name,
        kind=row.kind,  # type: ignore[arg-type]
        created_at=row.created_at,
        original_filename=row.original_filename,
        sha256=row.sha256,
        n_points=row.n_points,
        bounds_mm=m["bounds_mm"],
        spacing_mm=m.get("spacing_mm"),
        origin_mm=m.get("origin_mm"),
        threshold=m.get("threshold"),
        units=m.get("units"),
        point_volume_mm3=m.get("point_volume_mm3"),
        ground_truth=m.get("ground_truth"),
        patient_T_image=row.patient_T_image or IDENTITY_4X4,
        frame_source=row.frame_source or "assumed",  # type: ignore[arg-type]
        warnings=m.get("warnings") or [],
        study=None if study is None else schemas.StudyOut(**study),
    )


def _out(row: ScanRow, store: Store) -> schemas.ScanOut:
    return scan_out(row, show_patient_name=store.settings.show_patient_name)


def live_runs(manager: RunManager, plan_ids: Collection[str]) -> list[str]:
    """Ids of the runs of these plans that are streaming now (a connection or a demo feeder)."""
    runs = (manager.connected_run(pid) for pid in plan_ids)
    return [lr.id for lr in runs if lr is not None]


@contextmanager
def runs_paused(manager: RunManager) -> Iterator[None]:
    """No run opens meanwhile: between a live-run check and the delete it guards.

    Holds the run manager's opening lock (``RunManager.open_run`` stores a new run under it);
    a run opened just before is seen as live, one opened just after finds no plan (404).
    """
    lock = getattr(manager, "_open_lock", None)
    if lock is None:
        yield
        return
    with lock:
        yield


def forget_runs(manager: RunManager, plan_ids: Collection[str]) -> None:
    """Drop the idle in-memory runs of deleted plans (their rows are gone: nothing to resume)."""
    gone = set(plan_ids)
    for run_id, lr in list(manager.runs.items()):
        if lr.plan_id in gone:
            manager.runs.pop(run_id, None)
    for plan_id in gone:
        manager.plan_current.pop(plan_id, None)


def _floats(text: str | None, name: str, n: tuple[int, ...]) -> tuple[float, ...] | None:
    if text is None or not text.strip():
        return None
    try:
        values = tuple(float(v) for v in text.replace(";", ",").split(","))
    except ValueError:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"{name} must be numbers separated by commas (x,y,z in mm), got {text!r}",
        ) from None
    if len(values) not in n or not all(math.isfinite(v) for v in values):
        want = " or ".join(str(k) for k in n)
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            f"{name} needs {want} finite numbers, got {text!r}",
        )
    return values


@router.post("", status_code=status.HTTP_201_CREATED)
def upload_scan(
    store: StoreDep,
    file: Annotated[UploadFile, File(description="DICOM zip, TIFF, NumPy, NIfTI, PLY or PCD")],
    spacing_mm: Annotated[
        str | None, Form(description="'0.05' or '0.05,0.05,0.05' (x,y,z)")
    ] = None,
    origin_mm: Annotated[str | None, Form(description="'x,y,z' of voxel (0,0,0) in mm")] = None,
    threshold: Annotated[float | None, Form(description="bone threshold; default Otsu")] = None,
    point_volume_mm3: Annotated[float | None, Form(description="for ready clouds")] = None,
) -> schemas.ScanOut:
    """Upload a scan; it is reconstructed into a point cloud and indexed."""
    name = safe_filename(file.filename)
    if not name.lower().endswith(SUFFIXES):
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"file {name!r} has no supported extension (one of {', '.join(SUFFIXES)})",
        )
    spacing = _floats(spacing_mm, "spacing_mm", (1, 3))
    origin = _floats(origin_mm, "origin_mm", (3,))
    for label, v in (("threshold", threshold), ("point_volume_mm3", point_volume_mm3)):
        if v is not None and not math.isfinite(v):
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"{label} must be finite")
    staging = store.staging_dir()
    target = staging / name
    try:
        with target.open("wb") as out:
            shutil.copyfileobj(file.file, out, 1 << 20)
        if target.stat().st_size == 0:
            raise HTTPException(status.HTTP_400_BAD_REQUEST, f"file {name!r} is empty")
    except BaseException:  # nothing half-written stays behind (add_scan_file cleans up after)
        shutil.rmtree(staging, ignore_errors=True)
        raise
    row = store.add_scan_file(
        staging,
        target,
        filename=name,
        spacing_mm=None if spacing is None else (spacing[0] if len(spacing) == 1 else spacing),  # type: ignore[arg-type]
        origin_mm=origin,  # type: ignore[arg-type]
        threshold=threshold,
        point_volume_mm3=point_volume_mm3,
    )
    return _out(row, store)


@router.post("/phantom", status_code=status.HTTP_201_CREATED)
def make_phantom_scan(store: StoreDep, body: schemas.PhantomIn | None = None) -> schemas.ScanOut:
    """Generate a synthetic lamellar bone phantom with known layers."""
    spec = PhantomSpec(**(body or schemas.PhantomIn()).model_dump())
    return _out(store.add_phantom(spec), store)


@router.get("")
def list_scans(store: StoreDep) -> list[schemas.ScanOut]:
    """All stored scans, oldest first."""
    return [_out(r, store) for r in store.scans()]


@router.get("/{scan_id}")
def get_scan(scan_id: str, store: StoreDep) -> schemas.ScanOut:
    """One scan's metadata."""
    return _out(store.scan(scan_id), store)


@router.patch("/{scan_id}")
def rename_scan(scan_id: str, body: schemas.RenameIn, store: StoreDep) -> schemas.ScanOut:
    """Rename a scan (its display name; the id and the data stay)."""
    return _out(store.rename_scan(scan_id, body.name), store)


@router.delete("/{scan_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_scan(
    scan_id: str,
    store: StoreDep,
    manager: ManagerDep,
    cascade: Annotated[
        bool, Query(description="also delete the scan's plans and their runs")
    ] = False,
) -> Response:
    """Delete a scan and its files; refused while one of its plans has a live run."""
    store.scan(scan_id)
    with runs_paused(manager):
        busy = live_runs(manager, [p.id for p in store.plans(scan_id)])
        if busy:
            raise Conflict(
                f"scan {scan_id!r} has a live run ({', '.join(busy)}): stop the drilling first"
            )
        plan_ids = store.delete_scan_rows(scan_id, cascade=cascade)
    forget_runs(manager, plan_ids)
    store.remove_scan_files(scan_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/{scan_id}/points", response_model=schemas.PointsOut)
async def get_points(
    scan_id: str,
    plans: PlansDep,
    max_points: Annotated[int, Query(ge=1, le=5_000_000)] = 200_000,
) -> Response:
    """A reproducible subsample of the cloud for display, with a local density for colour."""
    # made in a compute worker on the index's files: a subsample of millions of points and its
    # JSON would hold this process's GIL (and memory) beside the live path for seconds
    return Response(await plans.points_async(scan_id, max_points), media_type="application/json")
