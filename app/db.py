"""SQLAlchemy engine and tables: scans, plans, runs, their samples and transitions."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    create_engine,
    event,
    inspect,
    text,
    update,
)
from sqlalchemy.engine import Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class ScanRow(Base):
    __tablename__ = "scans"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(255))
    kind: Mapped[str] = mapped_column(String(16))  # volume | cloud | phantom
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    original_filename: Mapped[str | None] = mapped_column(String(255), nullable=True)
    sha256: Mapped[str] = mapped_column(String(64))
    n_points: Mapped[int] = mapped_column(Integer)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON)
    """bounds_mm, spacing_mm, origin_mm, threshold, units, point_volume_mm3, phantom spec/truth."""
    patient_T_image: Mapped[list[Any]] = mapped_column("patient_t_image", JSON)
    """4x4 image frame -> patient LPS (mm), rows; identity when the file says nothing."""
    frame_source: Mapped[str] = mapped_column(String(16), default="assumed")
    """Where patient_T_image came from: dicom | nifti | assumed."""


class PlanRow(Base):
    __tablename__ = "plans"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    scan_id: Mapped[str] = mapped_column(ForeignKey("scans.id"))
    name: Mapped[str] = mapped_column(String(255), default="")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    params: Mapped[dict[str, Any]] = mapped_column(JSON)
    """entry_mm, target_mm, drill, simulation, material, recognition."""
    bone_T_image: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    registration: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    simulation: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    """The last simulation of the plan's own parameters (the live recognizer uses it)."""


class RunRow(Base):
    __tablename__ = "runs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    plan_id: Mapped[str] = mapped_column(ForeignKey("plans.id"))
    source: Mapped[str] = mapped_column(String(16), default="live")  # live | demo
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    n_samples: Mapped[int] = mapped_column(Integer, default=0)
    state: Mapped[int] = mapped_column(Integer, default=1)
    stop: Mapped[bool] = mapped_column(default=False)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    recognizer: Mapped[dict[str, Any]] = mapped_column(JSON)
    """The recognizer's whole serialised state after the last stored sample."""


class SampleRow(Base):
    """One accepted sample and the recognizer's answer to it."""

    __tablename__ = "run_samples"

    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id"), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    t_s: Mapped[float] = mapped_column(Float)
    depth_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    fx: Mapped[float] = mapped_column(Float)
    fy: Mapped[float] = mapped_column(Float)
    fz: Mapped[float] = mapped_column(Float)
    tx: Mapped[float] = mapped_column(Float)
    ty: Mapped[float] = mapped_column(Float)
    tz: Mapped[float] = mapped_column(Float)
    est_depth_mm: Mapped[float] = mapped_column(Float)
    thrust_n: Mapped[float] = mapped_column(Float)
    state: Mapped[int] = mapped_column(Integer)
    stop: Mapped[bool] = mapped_column()


class TransitionRow(Base):
    """A state change or a STOP of a run."""

    __tablename__ = "run_transitions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id"))
    seq: Mapped[int] = mapped_column(Integer)
    t_s: Mapped[float] = mapped_column(Float)
    depth_mm: Mapped[float] = mapped_column(Float)
    kind: Mapped[str] = mapped_column(String(8))  # state | stop
    state: Mapped[int] = mapped_column(Integer)
    reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    watchdog: Mapped[bool] = mapped_column(default=False)
    """A stall STOP from the watchdog: it came with no sample (replayed by ``check_stall``)."""


Index("ix_transitions_run", TransitionRow.run_id, TransitionRow.seq)
Index("ix_runs_plan", RunRow.plan_id)
Index("ix_plans_scan", PlanRow.scan_id)


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets WAL mode so readers never block the live writer."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            # NORMAL in WAL mode: a commit survives a killed process (it is in the WAL file);
            # only a power loss can drop the last transactions.
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

    else:
        engine = create_engine(url, pool_pre_ping=True)
    Base.metadata.create_all(engine)
    _migrate_scan_frames(engine)
    return engine


IDENTITY_4X4: list[list[float]] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
]


def _migrate_scan_frames(engine: Engine) -> None:
    """Give a database made before scans had frames its two columns; old rows: identity, assumed.

    Those rows were stored with the image frame taken as patient LPS, which is what identity
    and ``assumed`` say; nothing stored changes meaning.
    """
    columns = {c["name"] for c in inspect(engine).get_columns("scans")}
    with engine.begin() as conn:
        if "patient_t_image" not in columns:
            conn.execute(text("ALTER TABLE scans ADD COLUMN patient_t_image JSON"))
        if "frame_source" not in columns:
            conn.execute(text("ALTER TABLE scans ADD COLUMN frame_source VARCHAR(16)"))
        conn.execute(
            update(ScanRow.__table__)  # type: ignore[arg-type]
            .where(ScanRow.__table__.c.patient_t_image.is_(None))
            .values(patient_t_image=IDENTITY_4X4)
        )
        conn.execute(
            update(ScanRow.__table__)  # type: ignore[arg-type]
            .where(ScanRow.__table__.c.frame_source.is_(None))
            .values(frame_source="assumed")
        )
