"""Settings in one class, from the environment with the BONEDRILL_ prefix."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Application settings (environment variables ``BONEDRILL_<NAME>``)."""

    model_config = SettingsConfigDict(env_prefix="BONEDRILL_", extra="ignore")

    token: str | None = Field(
        default=None, description="Bearer token; generated at start and printed once when unset."
    )
    data_dir: Path = Field(default=Path("data"), description="Scans, caches and the SQLite file.")
    database_url: str | None = Field(
        default=None, description="Any SQLAlchemy URL; default SQLite in the data directory."
    )
    max_upload_mb: float = Field(default=1024.0, gt=0, description="Largest accepted upload.")
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = Field(
        default=8080,
        ge=0,
        le=65535,
        description="Port of the 3D viewer's viser server, bound to 127.0.0.1 only: browsers "
        "reach it through the app at /viewer/ (behind the token); 0 turns the viewer off.",
    )
    viewer_max_points: int = Field(
        default=1_000_000, ge=1000, le=50_000_000, description="Points the 3D viewer shows at most."
    )
    igtl_host: str = "127.0.0.1"
    igtl_port: int = Field(
        default=0, ge=0, le=65535, description="OpenIGTLink publisher of state and tip; 0 = off."
    )
    demo: bool = Field(default=True, description="Store the demo phantom and a demo plan at start.")
    watch_hz: float = Field(default=30.0, gt=0, le=200, description="Watcher message rate.")
    live_timing: bool = Field(
        default=False, description="Add server_ms (arrival to committed answer) to live answers."
    )
    max_fre_mm: float = Field(
        default=2.0,
        gt=0,
        le=50,
        description="FRE above which a registration is not stored on a plan unless accepted.",
    )
    stall_check_s: float = Field(
        default=0.01,
        gt=0,
        description="How long the stall watchdog lets the loop read the sockets past a run's "
        "deadline before it judges the silence (s): a robot gone quiet is stopped this much "
        "after its stall timeout.",
    )
    live_rate_hz: float = Field(
        default=14_000.0,
        gt=0,
        le=1_000_000,
        description="Samples per second one live session or demo run may send (2x 7 kHz Net F/T).",
    )
    max_live_sessions: int = Field(
        default=16, ge=1, le=10_000, description="Live websocket sessions connected at once."
    )
    live_max_lag_s: float = Field(
        default=0.5,
        gt=0,
        le=60,
        description="How much later than when drilling began a live connection's samples may "
        "reach the recognizer (s; the plan's stall timeout if longer) before its run is stopped "
        "with 'the samples arrive late'.",
    )
    max_demo_runs: int = Field(default=2, ge=0, le=100, description="Demo runs streaming at once.")
    max_watchers: int = Field(
        default=128, ge=0, le=100_000, description="Watch websockets connected at once."
    )
    worker_threads: int = Field(
        default=2,
        ge=1,
        le=256,
        description="Worker threads of sync routes (database reads, uploads; simulations wait "
        "there for the compute pool): each competes with the live event loop for the GIL.",
    )
    dask_scheduler: str | None = Field(
        default=None,
        description="Dask scheduler of trajectory sweeps (tcp://host:8786); unset: a local pool.",
    )
    compute_workers: int = Field(
        default_factory=lambda: min(2, os.cpu_count() or 1),
        ge=0,
        le=256,
        description="Processes of the compute pool (simulations, fits, plots, local sweeps; "
        "default min(2, CPU cores)); 0 computes in the server process (no pool).",
    )
    compute_nice: int = Field(
        default=10,
        ge=0,
        le=19,
        description="Niceness the compute workers add to their own: the live path wins the CPU.",
    )
    compute_max_pending: int = Field(
        default=64,
        ge=1,
        le=100_000,
        description="Compute jobs waiting or running at most; one more is refused (429).",
    )
    compute_timeout_s: float = Field(
        default=300.0,
        gt=0,
        le=86_400,
        description="A compute job running longer is stopped with its worker (503 naming it).",
    )
    gil_switch_interval_s: float = Field(
        default=0.0005,
        gt=0,
        le=0.1,
        description="Python's GIL switch interval: the live loop's longest wait behind a "
        "CPU-bound thread.",
    )
    show_patient_name: bool = Field(
        default=False, description="Show a DICOM scan's patient name in answers and on the page."
    )

    @property
    def sqlalchemy_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'bonedrill.sqlite3').resolve()}"

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)
