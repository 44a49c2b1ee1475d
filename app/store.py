"""Persistence: scan files and cloud caches on disk, rows in the database.

Writes are atomic: a scan is built in ``data_dir/tmp/<id>/``, renamed into
``data_dir/scans/<id>/`` in one step, and only then given its database row; a crash or an
error at any point leaves either nothing or a directory without a row, which the next start
removes. Plans and runs are single transactions.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from sqlalchemy import delete, select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import (
    IDENTITY_4X4,
    PlanRow,
    RunRow,
    SampleRow,
    ScanRow,
    TransitionRow,
    make_engine,
    utcnow,
)
from services import phantom, scan, slices
from services.errors import DomainError
from services.path import CloudIndex
from services.scan.dicom import read_study_info

log = logging.getLogger("bonedrill")


class NotFound(LookupError):
    """An id that names nothing stored (mapped to 404)."""


class Conflict(RuntimeError):
    """A request that clashes with what is stored (mapped to 409)."""


def new_id() -> str:
    return uuid.uuid4().hex


_Row = TypeVar("_Row", ScanRow, PlanRow, RunRow)

_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def safe_filename(name: str | None, default: str = "upload") -> str:
    """The base name of an uploaded file, stripped of directories and odd characters."""
    base = Path((name or "").replace("\\", "/")).name
    base = _SAFE_NAME.sub("_", base).strip("._") or default
    return base[:120]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cloud_meta(cloud: scan.PointCloud, volume: scan.Volume | None) -> dict[str, Any]:
    lo, hi = cloud.bounds_mm()
    return {
        "bounds_mm": [lo.astype(float).tolist(), hi.astype(float).tolist()],
        "spacing_mm": None if volume is None else list(volume.spacing_mm),
        "origin_mm": None if volume is None else list(volume.origin_mm),
        "units": None if volume is None else volume.units,
        "threshold": cloud.threshold,
        "point_volume_mm3": cloud.point_volume_mm3,
        "warnings": [] if volume is None else list(volume.warnings),
    }


def _study_meta(upload: Path) -> dict[str, Any]:
    """``{"study": {...}}`` for a DICOM upload (modality, series, date, laterality), else {}."""
    info = read_study_info(upload)
    return {} if info is None else {"study": info.as_dict()}


@dataclass(frozen=True)
class BuiltScan:
    """A scan built in a staging directory (``index.npz``, ``meta.json``, the image) and the
    fields of its database row: what a compute worker sends back (a few kB)."""

    name: str
    kind: str
    original_filename: str | None
    sha256: str
    n_points: int
    meta: dict[str, Any]
    patient_T_image: list[list[float]]
    frame_source: str


ScanBuilder = Callable[..., BuiltScan]


def _in_process(fn: Callable[..., BuiltScan], /, *args: Any, **kwargs: Any) -> BuiltScan:
    return fn(*args, **kwargs)


def build_scan_file(
    staging: Path,
    upload: Path,
    *,
    filename: str,
    spacing_mm: tuple[float, float, float] | float | None = None,
    origin_mm: tuple[float, float, float] | None = None,
    threshold: float | None = None,
    point_volume_mm3: float | None = None,
) -> BuiltScan:
    """Load an uploaded file (in ``staging``) and build its cloud, index and image there."""
    loaded = scan.load_scan(
        upload, spacing_mm=spacing_mm, origin_mm=origin_mm, point_volume_mm3=point_volume_mm3
    )
    if isinstance(loaded, scan.Volume):
        cloud = scan.volume_to_cloud(loaded, threshold=threshold)
        volume: scan.Volume | None = loaded
        kind = "volume"
    else:
        cloud, volume, kind = loaded, None, "cloud"
    return build_scan(
        staging,
        cloud,
        volume,
        name=filename,
        kind=kind,
        original_filename=filename,
        sha256=_sha256(upload),
        extra=_study_meta(upload) if kind == "volume" else {},
    )


def build_phantom(staging: Path, spec: phantom.PhantomSpec) -> BuiltScan:
    """The synthetic phantom of ``spec``, built in ``staging`` with its ground truth."""
    ph = phantom.make_phantom(spec)
    cloud = scan.volume_to_cloud(ph.volume)
    orig = staging / "original"
    orig.mkdir()
    np.savez_compressed(
        orig / "phantom.npz",
        volume=ph.volume.data,
        spacing_mm=np.array(ph.volume.spacing_mm),
        origin_mm=np.array(ph.volume.origin_mm),
    )
    truth = {
        "normal": list(ph.truth.normal),
        "centre_mm": list(ph.truth.centre_mm),
        "curvature_per_mm": ph.truth.curvature_per_mm,
        "offsets_mm": list(ph.truth.offsets_mm),
        "layers": [
            "B1 near surface",
            "B2 cortical 1 / cancellous",
            "B3 cancellous / cortical 2",
            "B4 far surface",
        ],
        "default_path": {
            "entry_mm": list(ph.default_path().entry_mm),
            "target_mm": list(ph.default_path().target_mm),
        },
    }
    return build_scan(
        staging,
        cloud,
        ph.volume,
        name=f"phantom seed {spec.seed}",
        kind="phantom",
        original_filename=None,
        sha256=hashlib.sha256(ph.volume.data.tobytes()).hexdigest(),
        extra={"phantom_spec": asdict(spec), "ground_truth": truth},
    )


def build_scan(
    staging: Path,
    cloud: scan.PointCloud,
    volume: scan.Volume | None,
    *,
    name: str,
    kind: str,
    original_filename: str | None,
    sha256: str,
    extra: dict[str, Any],
) -> BuiltScan:
    """Index ``cloud`` and write its files (and the image of ``volume``) into ``staging``."""
    index = CloudIndex(cloud)
    np.savez(staging / "index.npz", **index.to_arrays())  # type: ignore[arg-type]
    meta = cloud_meta(cloud, volume) | extra
    (staging / "meta.json").write_text(json.dumps(meta))
    if volume is not None:
        _save_image(staging, volume, cloud.threshold)
    # A phantom and a ready cloud have no patient: identity, marked assumed.
    frame = volume if volume is not None and kind == "volume" else None
    return BuiltScan(
        name=name,
        kind=kind,
        original_filename=original_filename,
        sha256=sha256,
        n_points=cloud.n_points,
        meta=meta,
        patient_T_image=(
            IDENTITY_4X4 if frame is None else np.asarray(frame.patient_T_image).tolist()
        ),
        frame_source="assumed" if frame is None else frame.frame_source,
    )


def _save_image(staging: Path, volume: scan.Volume, threshold: float | None) -> None:
    """Keep the image beside the cloud, so slices can be drawn (issue 16)."""
    # an assumed frame gets no R/L/A/P letters: they would claim what the file never said
    known = volume.patient_T_image if volume.frame_source != "assumed" else None
    grid = slices.ImageGrid(volume.shape, volume.spacing_mm, volume.origin_mm, known)
    slices.save_image(
        staging / "image",
        volume.data,
        grid,
        units=volume.units,
        threshold=threshold,
        frame_source=volume.frame_source,
    )


class Store:
    """Scans, plans and runs of one data directory and database."""

    def __init__(self, settings: Settings, *, index_cache_size: int = 4) -> None:
        self.settings = settings
        self.data_dir = Path(settings.data_dir)
        self.scans_dir = self.data_dir / "scans"
        self.tmp_dir = self.data_dir / "tmp"
        self.quarantine_dir = self.data_dir / "quarantine"
        for d in (self.scans_dir, self.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)
        self.engine = make_engine(settings.sqlalchemy_url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)
        self._indexes: OrderedDict[str, CloudIndex] = OrderedDict()
        self._index_cache_size = index_cache_size
        self._lock = threading.Lock()
        self.build: ScanBuilder = _in_process
        """Where a scan's files are built (:func:`build_scan_file`, :func:`build_phantom`):
        here by default; the app hands it to a compute worker (``ComputePool.run``), so that
        parsing an upload and indexing its points neither holds this process's GIL beside the
        live path nor leaves its memory peak in the server."""
        self.plans_removed = 0
        """Plans this store has deleted (with their scans or alone): a reader that keeps what
        never changes of a plan (:meth:`app.plans.Plans.params_of`) drops it when this moves."""
        self._sweep()

    def close(self) -> None:
        self.engine.dispose()

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self.sessions() as s, s.begin():
            yield s

    def _sweep(self) -> None:
        """Clear the staging folders; move scan folders without a database row aside.

        A scan folder with no row is either a half-made upload or the scans of another
        database (a changed ``BONEDRILL_DATABASE_URL``): it is never deleted, but moved to
        ``<data_dir>/quarantine/<name>-<time>`` and logged, for a person to judge.
        """
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        self.tmp_dir.mkdir(parents=True, exist_ok=True)
        with self.sessions() as s:
            known = set(s.scalars(select(ScanRow.id)))
        orphans = [d for d in self.scans_dir.iterdir() if d.is_dir() and d.name not in known]
        if not orphans:
            return
        self.quarantine_dir.mkdir(parents=True, exist_ok=True)
        stamp = utcnow().strftime("%Y%m%dT%H%M%SZ")
        for d in orphans:
            dest = self.quarantine_dir / f"{d.name}-{stamp}"
            n = 1
            while dest.exists():
                dest, n = self.quarantine_dir / f"{d.name}-{stamp}-{n}", n + 1
            try:
                d.rename(dest)
            except OSError:
                log.exception("scan folder %s has no database row and could not be moved", d)
                continue
            log.warning(
                "scan folder %s has no database row (another database, or a half-made "
                "upload): moved to %s, not deleted",
                d,
                dest,
            )

    def staging_dir(self) -> Path:
        d = self.tmp_dir / new_id()
        d.mkdir(parents=True)
        return d

    # --- scans ---------------------------------------------------------------------------

    def add_scan_file(
        self,
        staging: Path,
        upload: Path,
        *,
        filename: str,
        spacing_mm: tuple[float, float, float] | float | None = None,
        origin_mm: tuple[float, float, float] | None = None,
        threshold: float | None = None,
        point_volume_mm3: float | None = None,
    ) -> ScanRow:
        """Load an uploaded file (already in ``staging``), build its cloud and index, store it."""
        try:
            built = self.build(
                build_scan_file,
                staging,
                upload,
                filename=filename,
                spacing_mm=spacing_mm,
                origin_mm=origin_mm,
                threshold=threshold,
                point_volume_mm3=point_volume_mm3,
            )
            return self._commit_scan(staging, built)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def add_phantom(self, spec: phantom.PhantomSpec) -> ScanRow:
        staging = self.staging_dir()
        try:
            return self._commit_scan(staging, self.build(build_phantom, staging, spec))
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def _commit_scan(self, staging: Path, built: BuiltScan) -> ScanRow:
        """Rename what was built in ``staging`` into place, then give it its row."""
        scan_id = new_id()
        final = self.scans_dir / scan_id
        staging.rename(final)
        row = ScanRow(
            id=scan_id,
            name=built.name,
            kind=built.kind,
            original_filename=built.original_filename,
            sha256=built.sha256,
            n_points=built.n_points,
            meta=built.meta,
            patient_T_image=built.patient_T_image,
            frame_source=built.frame_source,
            created_at=utcnow(),
        )
        try:
            with self.session() as s:
                s.add(row)
        except Exception:
            shutil.rmtree(final, ignore_errors=True)
            raise
        return row

    def image(self, scan_id: str) -> slices.StoredImage:
        """The scan's stored image (memory-mapped); Conflict when it has none."""
        self.scan(scan_id)
        folder = self.scans_dir / scan_id / "image"
        if not (folder / "image.json").exists():
            raise Conflict(
                f"scan {scan_id!r} has no image (a point-cloud upload, or stored before "
                "images were kept): slices cannot be drawn"
            )
        return slices.load_image(folder)

    def _get(self, model: type[_Row], key: str, what: str) -> _Row:
        """The row of ``model`` with primary key ``key``; NotFound naming ``what`` otherwise."""
        with self.sessions() as s:
            row = s.get(model, key)
        if row is None:
            raise NotFound(f"no {what} with id {key!r}")
        return row

    def scan(self, scan_id: str) -> ScanRow:
        return self._get(ScanRow, scan_id, "scan")

    def patient_T_image(self, scan_id: str) -> np.ndarray:
        """The scan's 4x4 image -> patient LPS transform (identity for old or assumed rows)."""
        row = self.scan(scan_id)
        return np.asarray(row.patient_T_image or IDENTITY_4X4, dtype=np.float64)

    def scans(self) -> list[ScanRow]:
        with self.sessions() as s:
            return list(s.scalars(select(ScanRow).order_by(ScanRow.created_at, ScanRow.id)))

    def scans_with_sha256(self, sha256: str) -> list[ScanRow]:
        """The scans whose file (or phantom volume) has this checksum, oldest first."""
        q = select(ScanRow).where(ScanRow.sha256 == sha256)
        with self.sessions() as s:
            return list(s.scalars(q.order_by(ScanRow.created_at, ScanRow.id)))

    def scan_for_import(self, doc_scan: dict[str, Any], doc_scan_id: str) -> ScanRow:
        """The scan here that a plan document refers to, found by its checksum.

        Ids differ between installations; the checksum of the scan's file does not. The scan
        with the document's id is preferred when it has that checksum, else the oldest one
        that has it. Conflict, naming the document's scan, when none does.
        """
        sha = doc_scan.get("sha256")
        if not isinstance(sha, str) or not re.fullmatch(r"[0-9a-f]{64}", sha):
            raise Conflict(
                "the document's scan has no sha256 checksum (64 hex digits): the scan it was "
                "planned on cannot be found"
            )
        matches = self.scans_with_sha256(sha)
        if not matches:
            name = str(doc_scan.get("name") or doc_scan_id)[:120]
            raise Conflict(
                f"the plan's scan {name!r} (sha256 {sha[:12]}...) is not stored here: upload "
                "that scan first, then import the plan again"
            )
        return next((m for m in matches if m.id == doc_scan_id), matches[0])

    def rename_scan(self, scan_id: str, name: str) -> ScanRow:
        with self.session() as s:
            row = s.get(ScanRow, scan_id)
            if row is None:
                raise NotFound(f"no scan with id {scan_id!r}")
            row.name = name
        return row

    def delete_scan(self, scan_id: str, *, cascade: bool = False) -> list[str]:
        """Remove a scan: its row (with its plans and their runs when ``cascade``), then its folder.

        Returns the ids of the plans removed with it. A scan that has plans is refused
        (Conflict naming how many) unless ``cascade``. The rows go in one transaction; the
        folder is moved into the staging area only after that commit and then removed, so a
        failure at any step leaves either everything or a folder without a row, which the
        next start moves out of ``scans/`` (as for a half-made upload), never a row without
        its files.
        """
        plan_ids = self.delete_scan_rows(scan_id, cascade=cascade)
        self.remove_scan_files(scan_id)
        return plan_ids

    def delete_scan_rows(self, scan_id: str, *, cascade: bool = False) -> list[str]:
        """The database half of :meth:`delete_scan` (one transaction); the removed plans' ids."""
        with self.session() as s:
            if s.get(ScanRow, scan_id) is None:
                raise NotFound(f"no scan with id {scan_id!r}")
            plan_ids = list(s.scalars(select(PlanRow.id).where(PlanRow.scan_id == scan_id)))
            if plan_ids and not cascade:
                raise Conflict(
                    f"scan {scan_id!r} has {len(plan_ids)} plan(s): delete them first, or "
                    "send ?cascade=true to delete the scan with its plans and their runs"
                )
            _delete_plans(s, plan_ids)
            s.execute(delete(ScanRow).where(ScanRow.id == scan_id))
        self.plans_removed += len(plan_ids)
        with self._lock:
            self._indexes.pop(scan_id, None)
        return plan_ids

    def remove_scan_files(self, scan_id: str) -> None:
        """The files half of :meth:`delete_scan`: only for a scan whose row is gone."""
        folder = self.scans_dir / scan_id
        if not folder.exists():
            return
        with self.sessions() as s:
            if s.get(ScanRow, scan_id) is not None:
                raise Conflict(f"scan {scan_id!r} is still stored: its files stay")
        trash = self.tmp_dir / f"deleted-{scan_id}"
        try:
            folder.rename(trash)  # one step out of scans/; the removal may take a while
        except OSError:  # left for the next start's sweep: it has no row any more
            return
        shutil.rmtree(trash, ignore_errors=True)

    def _remember(self, scan_id: str, index: CloudIndex) -> None:
        with self._lock:
            self._indexes[scan_id] = index
            self._indexes.move_to_end(scan_id)
            while len(self._indexes) > self._index_cache_size:
                self._indexes.popitem(last=False)

    def index(self, scan_id: str) -> CloudIndex:
        """The scan's cloud index: from memory, else from its on-disk cache (no rebuild)."""
        with self._lock:
            hit = self._indexes.get(scan_id)
            if hit is not None:
                self._indexes.move_to_end(scan_id)
                return hit
        self.scan(scan_id)
        path = self.scans_dir / scan_id / "index.npz"
        if not path.exists():
            raise Conflict(f"scan {scan_id!r} has lost its point cloud cache")
        with np.load(path, allow_pickle=False) as z:
            index = CloudIndex.from_arrays({k: z[k] for k in z.files})
        self._remember(scan_id, index)
        return index

    # --- plans ---------------------------------------------------------------------------

    def add_plan(self, row: PlanRow) -> PlanRow:
        self.scan(row.scan_id)
        with self.session() as s:
            if s.get(PlanRow, row.id) is not None:
                raise Conflict(f"a plan with id {row.id!r} exists already")
            s.add(row)
        return row

    def plan(self, plan_id: str) -> PlanRow:
        return self._get(PlanRow, plan_id, "plan")

    def find_plan(self, plan_id: str) -> PlanRow | None:
        """The plan with this id, or None."""
        with self.sessions() as s:
            return s.get(PlanRow, plan_id)

    def plans(self, scan_id: str | None = None) -> list[PlanRow]:
        q = select(PlanRow).order_by(PlanRow.created_at, PlanRow.id)
        if scan_id is not None:
            q = q.where(PlanRow.scan_id == scan_id)
        with self.sessions() as s:
            return list(s.scalars(q))

    def delete_plan(self, plan_id: str) -> None:
        """Remove a plan with its runs, their samples and transitions, in one transaction."""
        with self.session() as s:
            if s.get(PlanRow, plan_id) is None:
                raise NotFound(f"no plan with id {plan_id!r}")
            _delete_plans(s, [plan_id])
        self.plans_removed += 1

    def update_plan(self, plan_id: str, **fields: Any) -> PlanRow:
        with self.session() as s:
            row = s.get(PlanRow, plan_id)
            if row is None:
                raise NotFound(f"no plan with id {plan_id!r}")
            for k, v in fields.items():
                setattr(row, k, v)
        return row

    # --- runs ----------------------------------------------------------------------------

    def add_run(self, row: RunRow) -> RunRow:
        with self.session() as s:
            if s.get(PlanRow, row.plan_id) is None:  # deleted while the run was being opened
                raise NotFound(f"no plan with id {row.plan_id!r}")
            s.add(row)
        return row

    def run(self, run_id: str) -> RunRow:
        return self._get(RunRow, run_id, "run")

    def runs(self, plan_id: str) -> list[RunRow]:
        with self.sessions() as s:
            q = select(RunRow).where(RunRow.plan_id == plan_id)
            return list(s.scalars(q.order_by(RunRow.created_at, RunRow.id)))

    def transitions(self, run_id: str) -> list[TransitionRow]:
        with self.sessions() as s:
            q = select(TransitionRow).where(TransitionRow.run_id == run_id)
            return list(s.scalars(q.order_by(TransitionRow.seq, TransitionRow.id)))

    def samples(self, run_id: str) -> list[SampleRow]:
        with self.sessions() as s:
            q = select(SampleRow).where(SampleRow.run_id == run_id).order_by(SampleRow.seq)
            return list(s.scalars(q))


def _delete_plans(s: Session, plan_ids: list[str]) -> None:
    """Delete plans and everything that refers to them, children first (foreign keys)."""
    if not plan_ids:
        return
    run_ids = select(RunRow.id).where(RunRow.plan_id.in_(plan_ids))
    s.execute(delete(SampleRow).where(SampleRow.run_id.in_(run_ids)))
    s.execute(delete(TransitionRow).where(TransitionRow.run_id.in_(run_ids)))
    s.execute(delete(RunRow).where(RunRow.plan_id.in_(plan_ids)))
    s.execute(delete(PlanRow).where(PlanRow.id.in_(plan_ids)))


__all__ = [
    "BuiltScan",
    "Conflict",
    "DomainError",
    "NotFound",
    "Store",
    "build_phantom",
    "build_scan",
    "build_scan_file",
    "new_id",
    "safe_filename",
]
