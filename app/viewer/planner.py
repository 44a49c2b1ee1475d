"""The 3D planner: pick a screw path on a scan's cloud, simulate it, save it as a plan.

Every browser has its own planner: the ``Planner`` of the viser server opens a ``Session``
per connected client, with that client's own GUI and scene (viser's ``client.gui`` and
``client.scene``), scan, plan and picks, so two surgeons never overwrite each other. They work
on the application's own store, simulation cache and run manager, so a plan saved here is a
plan of the HTTP API, and a live or demo run of a plan moves the drill's tip in every session
watching that plan (or a plan of the scan it shows).

A client's websocket path names its plan: the app's proxy (``app.viewer.proxy``) connects
``/<gate>/plan/<id>`` for the browser's ``/viewer/?plan=<id>``, and ``/<gate>`` otherwise. A
client whose path does not start with the gate came to viser's port directly, around the
token: it gets a notice and no data.

Threads: viser runs GUI and click callbacks on its thread pool; a poller thread follows live
runs at ``poll_hz`` for every session. Each session changes its state under its own lock.
"""

from __future__ import annotations

import asyncio
import hmac
import io
import logging
import math
import threading
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import viser
from matplotlib import image as mpimg
from pydantic import ValidationError

from app import plots, schemas
from app.compute import ComputeBusy, ComputeFailed
from app.config import Settings
from app.db import ScanRow
from app.errors import validation_detail
from app.live import Busy, RunManager, SamplesRecognized
from app.plans import Plans, SimulationCache, path_of, summary_of
from app.store import Conflict, NotFound, Store
from app.viewer.scene import (
    DisplayCloud,
    PlannerScene,
    camera_view,
    display_subsample,
    layer_pieces,
    path_markers,
    patient_camera,
    section_axis,
    side_direction,
    side_view,
)
from app.viewer.slices import SlicePlanes
from services import force
from services.errors import DomainError
from services.geometry import ScrewPath, as_xyz
from services.picking import Pick, pick_in_index
from services.recognizer import DrillState

log = logging.getLogger("bonedrill.viewer")

PRESET_PAPER = "preset: K_area of drilling-model.md 11"
PRESET_CUSTOM = "custom"
NO_SCAN = "(no scans yet)"
CUT_AXES = ("nothing", "x >", "y >", "z >")
NEW_PLAN = "(new plan)"
STOP_OPTIONS = {"3 (cancellous)": 3, "4 (cortical 2)": 4, "5 (penetrated)": 5, "none": None}
_MATERIAL_FIELDS = ("K_p1", "K_s", "K_p2", "E_p1", "E_p2")
_KEYS = ("f_peak1", "f_peak2", "f_s", "h_p1", "h_s", "h_p2")


def _fmt(v: float | None, unit: str = "") -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v:.3g}{unit}" if abs(v) < 1e-3 and v != 0 else f"{v:.2f}{unit}"


def verdict_lines(safety: dict[str, Any]) -> list[str]:
    """The safety verdict as markdown lines: a red warning when the stop cannot work."""
    stop = f"predicted stop {_fmt(safety['stop_depth_mm'])} mm"
    margin = f"margin to the far surface {_fmt(safety['margin_to_far_surface_mm'])} mm"
    if safety["stop_feasible"]:
        return [f"**Automatic stop feasible**: {stop}, {margin}.", ""]
    reasons = " ".join(safety["reasons"])
    return [
        f'<span style="color:#b91c1c">**AUTOMATIC STOP NOT FEASIBLE.** {reasons}</span>',
        "",
        f"{stop}, {margin}.",
        "",
    ]


def png_to_array(png: bytes) -> np.ndarray:
    """RGB uint8 array, shape (H, W, 3), of PNG bytes (for ``gui.add_image``)."""
    img = mpimg.imread(io.BytesIO(png), format="png")
    if img.dtype != np.uint8:
        img = np.round(np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
    return np.ascontiguousarray(img[..., :3])


def _assign(handle: Any, value: Any) -> None:
    """``handle.value = value`` (viser's value property takes more types than it returns,
    which mypy cannot express)."""
    handle.value = value


class Planner:
    """The viser server's planners: one ``Session`` per connected browser.

    Parameters
    ----------
    server : viser.ViserServer
    store, sims, manager
        The application's (``app.state``).
    settings : Settings
        For the links to the web frontend.
    loop : asyncio.AbstractEventLoop, optional
        The application's event loop; demo runs need it (they are tasks of the run manager).
    max_points : int
        Display budget of the cloud (each session can lower or raise its own).
    poll_hz : float
        Rate of following live runs; 0 starts no poller thread (tests call ``poll_live``).
    gate : str, optional
        The secret first segment of a client's websocket path (set by the app's proxy);
        None lets every client in (a viser server used on its own, in tests).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        store: Store,
        sims: SimulationCache,
        manager: RunManager,
        settings: Settings,
        loop: asyncio.AbstractEventLoop | None = None,
        max_points: int = 1_000_000,
        poll_hz: float = 15.0,
        gate: str | None = None,
    ) -> None:
        self.server = server
        self.store = store
        self.sims = sims
        self.plans = Plans(store, sims)
        self.manager = manager
        self.settings = settings
        self.loop = loop
        self.max_points = max_points
        self.gate = gate
        self.sessions: dict[int, Session] = {}
        """Client id -> its session (connected browsers; negative ids: ``open_session``)."""
        self.refused: set[int] = set()
        """Clients that came around the proxy (no gate in their path): shown nothing."""
        self._lock = threading.Lock()
        self._gone: set[int] = set()
        self._displays: dict[tuple[str, int], DisplayCloud] = {}
        self._stop = threading.Event()
        self.live: dict[str, tuple[str, bool, dict[str, Any]]] = {}
        """Run id -> (plan id, current, newest state message), from the manager's events: what
        every session shows of the runs of its plan."""
        self._unsubscribe = manager.events.subscribe(self._on_run_event)
        server.gui.configure_theme(control_width="large", show_share_button=False, dark_mode=True)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self._poller: threading.Thread | None = None
        if poll_hz > 0:
            self._poller = threading.Thread(
                target=self._poll_loop, args=(poll_hz,), name="bonedrill-viewer-poll", daemon=True
            )
            self._poller.start()

    # --- clients ---------------------------------------------------------------------------

    def client_path(self, client: viser.ClientHandle) -> str | None:
        """The path of the client's websocket request (``/<gate>/plan/<id>``), None if unknown.

        viser does not expose it; this reads its websocket server's connection (tested in
        tests/app/test_viewer_proxy.py, so a viser upgrade that moves it fails a test)."""
        try:
            ws_server: Any = self.server._websock_server
            conn = ws_server._live_connections[client.client_id]
            return str(conn.request.path)
        except (AttributeError, KeyError):
            return None

    def route(self, path: str | None) -> tuple[bool, str | None]:
        """(admitted, plan id) of a client's websocket path."""
        parts = [p for p in (path or "").partition("?")[0].split("/") if p]
        if self.gate is not None:
            if not parts or not hmac.compare_digest(parts[0].encode(), self.gate.encode()):
                return False, None
            parts = parts[1:]
        plan_id = parts[1] if len(parts) == 2 and parts[0] == "plan" else None
        return True, plan_id

    def _on_connect(self, client: viser.ClientHandle) -> None:
        admitted, plan_id = self.route(self.client_path(client))
        if not admitted:
            with self._lock:
                self.refused.add(client.client_id)
            client.gui.add_markdown(
                "**This port of the 3D viewer is not for browsers.** Open the viewer through "
                "the application (its page's *Open in 3D viewer* link, or `/viewer/` on the "
                "application's address): it checks the access token."
            )
            return
        try:
            session = Session(client, hub=self, plan_id=plan_id)
        except Exception as exc:
            log.exception("the viewer could not open a session for client %d", client.client_id)
            client.gui.add_markdown(
                f"**The planner could not open** ({type(exc).__name__}); the server log has the "
                "details. Reload the page to try again."
            )
            return
        with self._lock:
            if client.client_id in self._gone:  # it left while its session was being built
                self._gone.discard(client.client_id)
                return
            self.sessions[client.client_id] = session

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self.refused.discard(client.client_id)
            if self.sessions.pop(client.client_id, None) is None:
                self._gone.add(client.client_id)

    def session(self, client_id: int) -> Session:
        """The session of a connected client."""
        with self._lock:
            return self.sessions[client_id]

    def open_session(
        self, ui: viser.ClientHandle | viser.ViserServer, plan_id: str | None = None
    ) -> Session:
        """A session drawn on ``ui`` (a client, or the server: every browser), followed by the
        poller like a client's. For tests and scripts; browsers get theirs on connect."""
        session = Session(ui, hub=self, plan_id=plan_id)
        with self._lock:
            self.sessions[-1 - len(self.sessions)] = session
        return session

    def display(self, scan_id: str, index: Any, max_points: int) -> DisplayCloud:
        """The display subsample of a scan (shared by the sessions showing it)."""
        key = (scan_id, max_points)
        with self._lock:
            hit = self._displays.get(key)
        if hit is not None:
            return hit
        cloud = display_subsample(index, max_points)
        with self._lock:
            self._displays[key] = cloud
            while len(self._displays) > 4:  # the newest few: each is up to ~30 MB
                self._displays.pop(next(iter(self._displays)))
        return cloud

    def _on_run_event(self, ev: Any) -> None:
        """The run manager's events (on the app's loop): keep each run's newest state."""
        if isinstance(ev, SamplesRecognized):
            self.live[ev.run_id] = (ev.plan_id, ev.current, ev.message)
            if len(self.live) > 256:  # ended runs: keep the newest few
                for r in list(self.live)[: len(self.live) - 256]:
                    self.live.pop(r, None)

    # --- every session ---------------------------------------------------------------------

    def _sessions(self) -> list[Session]:
        with self._lock:
            return list(self.sessions.values())

    def poll_live(self) -> None:
        """Move the drill's tip in every session watching a live run."""
        for s in self._sessions():
            s.poll_live()

    def refresh_lists(self) -> None:
        """New scans and plans (from the API) into every session's dropdowns."""
        for s in self._sessions():
            s.refresh_lists()

    def _poll_loop(self, hz: float) -> None:
        period = 1.0 / hz
        n = 0
        while not self._stop.wait(period):
            n += 1
            try:
                self.poll_live()
                if n % max(1, int(2 * hz)) == 0:  # new scans and plans from the API, every 2 s
                    self.refresh_lists()
            except Exception:
                log.exception("viewer poller failed")

    def stop(self) -> None:
        self._unsubscribe()
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5)


class Session:
    """One browser's planner: its GUI, scene, scan, plan and picks (see the module docstring).

    Parameters
    ----------
    ui : viser.ClientHandle or viser.ViserServer
        Where the GUI and the scene go: one client, or the server (every browser).
    hub : Planner
        The server's planner: the store, the run manager and the shared display clouds.
    plan_id : str, optional
        A plan to open (its scan shown); else the newest scan.
    """

    def __init__(
        self,
        ui: viser.ClientHandle | viser.ViserServer,
        *,
        hub: Planner,
        plan_id: str | None = None,
    ) -> None:
        self.ui = ui
        self.hub = hub
        self.server = hub.server
        self.store = hub.store
        self.sims = hub.sims
        self.plans = hub.plans
        self.manager = hub.manager
        self.settings = hub.settings
        self.loop = hub.loop
        self.max_points = hub.max_points
        self.scene = PlannerScene(ui.scene)
        self.scene.show_background()  # issue 16: dark, so the cloud's colours stand out
        self._lock = threading.RLock()

        self.scan_id: str | None = None
        self.cloud: DisplayCloud | None = None
        self.lo_mm = np.zeros(3)
        self.hi_mm = np.ones(3)
        self.pick_radius_mm = 0.1
        self.entry: np.ndarray | None = None
        self.target: np.ndarray | None = None
        self.base = schemas.PlanParams(entry_mm=[0, 0, 0], target_mm=[0, 0, 1])
        """Parameters the GUI does not show (simulation, recognition details): a loaded plan's."""
        self.plan_id: str | None = None
        self.plan_params: schemas.PlanParams | None = None
        self.result: force.SimulationResult | None = None
        self.result_params: schemas.PlanParams | None = None
        self.message = ""
        self._scan_labels: dict[str, str] = {}
        self._plan_labels: dict[str, str] = {}
        self._gizmos: dict[str, viser.TransformControlsHandle] = {}
        self._live_key: tuple[Any, ...] | None = None
        self._plan_paths: dict[str, ScrewPath] = {}
        self._view_dir: np.ndarray | None = None
        self._patient_T_image = np.eye(4)
        self._frame_known = False  # the scan's file gave its patient orientation

        self._build_gui(self.max_points)
        self.slice_planes = SlicePlanes(ui, self.store)  # issue 16: the image in the scene
        ui.scene.on_click()(self._on_click)
        self.refresh_lists()
        opened = False
        if plan_id is not None:
            try:
                self.load_plan(plan_id)
                opened = True
            except NotFound:
                self.message = f"There is no plan {plan_id}: showing the newest scan instead."
        if not opened:
            scans = self.store.scans()
            if scans:
                message = self.message
                self.select_scan(scans[-1].id)
                self.message = message
        self._update_status()

    # --- GUI -------------------------------------------------------------------------------

    def _build_gui(self, max_points: int) -> None:
        gui = self.ui.gui
        gui.configure_theme(control_width="large", show_share_button=False, dark_mode=True)
        gui.main_panel.dock_right()  # the canvas keeps the rest: the scene is not behind the panel
        d, rec, mat = schemas.DrillIn(), schemas.RecognitionIn(), schemas.MaterialIn()
        self.g_status = gui.add_markdown("")
        with gui.add_folder("Scan"):
            self.g_scan = gui.add_dropdown("Scan", (NO_SCAN,))
            self.g_scan_info = gui.add_markdown("")
            self.g_refresh = gui.add_button("Refresh scans and plans", icon=viser.Icon.REFRESH)
            self.g_budget = gui.add_number(
                "Points shown (max)",
                max_points,
                min=10_000,
                max=5_000_000,
                step=10_000,
                hint="Fewer points draw faster on a slow graphics card",
            )
            self.g_cut_axis = gui.add_dropdown(
                "Cut away", CUT_AXES, hint="Hide the points beyond a plane to see inside"
            )
            self.g_cut = gui.add_slider(
                "beyond (mm)", min=0.0, max=1.0, step=0.01, initial_value=1.0
            )
        with gui.add_folder("Path"):
            self.g_plan = gui.add_dropdown("Load plan", (NEW_PLAN,))
            self.g_entry = gui.add_vector3("Entry (mm)", (0.0, 0.0, 0.0), step=0.01)
            self.g_target = gui.add_vector3("Target (mm)", (0.0, 0.0, 0.0), step=0.01)
            self.g_length = gui.add_markdown("")
            self.g_reset = gui.add_button("Reset picks", icon=viser.Icon.ERASER)
            self.g_flip = gui.add_button("Flip view (look from the other side)")
            self.g_side = gui.add_button("Side view of the path (section)")
        with gui.add_folder("Drill"):
            self.g_diameter = gui.add_number(
                "Diameter (mm)", d.diameter_mm, min=0.1, max=20.0, step=0.1
            )
            self.g_vertex = gui.add_number(
                "Vertex angle (deg)", d.vertex_angle_deg, min=1.0, max=179.0, step=1.0
            )
            self.g_feed = gui.add_number("Feed (mm/s)", d.feed_mm_s, min=0.01, max=50.0, step=0.05)
        with gui.add_folder("Material", expand_by_default=False):
            self.g_preset = gui.add_dropdown("Preset", (PRESET_PAPER, PRESET_CUSTOM))
            self.g_material = {
                n: gui.add_number(
                    n + " (N/mm^2)",
                    float(getattr(mat, n)),
                    min=0.0,
                    step=1e-3,
                    disabled=True,
                )
                for n in _MATERIAL_FIELDS
            }
        with gui.add_folder("Recognition"):
            self.g_k1 = gui.add_number("k1", rec.k1, min=0.01, max=0.99, step=0.01)
            self.g_k2 = gui.add_number("k2", rec.k2, min=0.01, max=0.99, step=0.01)
            self.g_stop = gui.add_dropdown(
                "Stop at", tuple(STOP_OPTIONS), initial_value="4 (cortical 2)"
            )
        self.g_name = gui.add_text("Plan name", "viewer plan")
        self.g_simulate = gui.add_button("Simulate", color="blue", icon=viser.Icon.PLAYER_PLAY)
        self.g_save = gui.add_button("Save plan", icon=viser.Icon.DEVICE_FLOPPY)
        with gui.add_folder("Result"):
            self.g_result = gui.add_markdown("Not simulated yet.")
            self.g_plot = gui.add_image(
                np.full((8, 8, 3), 255, dtype=np.uint8), format="png", visible=False
            )
            self.g_links = gui.add_markdown("")
        with gui.add_folder("Live"):
            self.g_demo_speed = gui.add_number("Demo speed (x)", 4.0, min=0.1, max=200.0, step=0.5)
            self.g_demo = gui.add_button("Demo run of this plan", icon=viser.Icon.ROBOT)
            self.g_live = gui.add_markdown("No live run.")

        self.g_scan.on_update(self._guarded(self._on_scan_chosen))
        self.g_budget.on_update(self._guarded(self._on_budget))
        self.g_cut_axis.on_update(self._guarded(self._on_cut_axis))
        self.g_cut.on_update(self._guarded(self._on_cut))
        self.g_plan.on_update(self._guarded(self._on_plan_chosen))
        self.g_refresh.on_click(self._guarded(lambda _: self.refresh_lists()))
        self.g_entry.on_update(self._guarded(self._on_field("entry")))
        self.g_target.on_update(self._guarded(self._on_field("target")))
        self.g_reset.on_click(self._guarded(lambda _: self.reset()))
        self.g_flip.on_click(self._guarded(lambda _: self.flip_view()))
        self.g_side.on_click(self._guarded(lambda _: self.show_side_view()))
        self.g_diameter.on_update(self._guarded(self._on_param))
        self.g_preset.on_update(self._guarded(self._on_preset))
        self.g_simulate.on_click(self._guarded(lambda _: self.simulate()))
        self.g_save.on_click(self._guarded(lambda _: self.save()))
        self.g_demo.on_click(self._guarded(lambda _: self.start_demo()))

    def _guarded(self, fn: Callable[[Any], Any]) -> Callable[[Any], None]:
        """A GUI callback that reports bad input in the panel instead of raising."""

        def run(event: Any) -> None:
            try:
                fn(event)
            except ValidationError as exc:
                self._say(f"Invalid parameters: {validation_detail(exc.errors())}")
            except (DomainError, NotFound, Conflict, Busy, ComputeBusy, ComputeFailed) as exc:
                self._say(str(exc))  # a full or broken compute pool says what to do, too
            except Exception as exc:  # a callback error must not kill the viewer
                log.exception("viewer callback failed")
                self._say(f"Error: {exc}")

        return run

    def _say(self, message: str) -> None:
        with self._lock:
            self.message = message
            self._update_status()

    def _update_status(self) -> None:
        if self.scan_id is None:
            steps = "Upload a scan (web page or POST /api/scans), then press **Refresh**."
        elif self.entry is None:
            steps = "**Click the bone** to set the entry point."
        elif self.target is None:
            steps = "**Click the bone** to set the target (*Flip view* shows the far side)."
        else:
            steps = "Drag the gizmos or type coordinates to adjust; **Simulate** stores the plan."
        extra = f"\n\n{self.message}" if self.message else ""
        self.g_status.content = f"**Screw path planner.** {steps}{extra}"

    # --- scans and plans -------------------------------------------------------------------

    def refresh_lists(self) -> None:
        """Reload the scan and plan dropdowns from the store (new uploads, plans from the API)."""
        with self._lock:
            rows = self.store.scans()
            labels = {f"{r.name} [{r.id[:8]}]": r.id for r in rows}
            if labels != self._scan_labels:
                self._scan_labels = labels
                self.g_scan.options = tuple(labels) or (NO_SCAN,)
                if self.scan_id is not None:
                    _assign(self.g_scan, self._label_of(self._scan_labels, self.scan_id))
            self._refresh_plans()

    def _refresh_plans(self) -> None:
        rows = self.store.plans(self.scan_id) if self.scan_id else []
        labels = {f"{r.name or 'unnamed'} [{r.id[:8]}]": r.id for r in rows}
        if labels != self._plan_labels:
            self._plan_labels = labels
            self.g_plan.options = (NEW_PLAN, *labels)
            known = self.plan_id in labels.values()
            _assign(self.g_plan, self._label_of(labels, self.plan_id) if known else NEW_PLAN)

    @staticmethod
    def _label_of(labels: dict[str, str], id_: str | None) -> str:
        return next((k for k, v in labels.items() if v == id_), next(iter(labels), NO_SCAN))

    def _on_scan_chosen(self, event: Any) -> None:
        if event.client is None:  # set by the server itself
            return
        scan_id = self._scan_labels.get(self.g_scan.value)
        if scan_id is not None and scan_id != self.scan_id:
            self.select_scan(scan_id)

    def select_scan(self, scan_id: str) -> None:
        """Show the scan's cloud (subsampled, coloured by density) and clear the path."""
        with self._lock:
            row: ScanRow = self.store.scan(scan_id)
            index = self.store.index(scan_id)
            self.scan_id = scan_id
            self.index = index
            lo, hi = (np.asarray(b, dtype=np.float64) for b in row.meta["bounds_mm"])
            self.lo_mm, self.hi_mm = lo, hi
            self._subsample()
            self.scene.show_frame(lo, hi)
            self._patient_T_image = self.store.patient_T_image(scan_id)
            self._frame_known = (row.frame_source or "assumed") != "assumed"
            self.scene.show_orientation(
                self._patient_T_image, lo, hi, assumed=not self._frame_known
            )
            # nothing of the previous scan stays: its cut-away, path, result and live tip
            _assign(self.g_cut_axis, CUT_AXES[0])
            self._set_cut_range()
            self._show_cloud()
            self.slice_planes.set_scan(scan_id)
            self._clear_path()
            self._clear_live()
            self.refresh_lists()
            _assign(self.g_scan, self._label_of(self._scan_labels, scan_id))
            self._scan_info()
            self._view_dir = None
            self._aim_cameras()
            self.message = ""
            self._update_status()

    def _subsample(self) -> None:
        assert self.scan_id is not None
        self.cloud = self.hub.display(self.scan_id, self.index, self.max_points)
        # the ray may pass between displayed points: pick within about a point's size
        self.pick_radius_mm = max(1.6 * self.cloud.spacing_mm, 1e-3)

    def _scan_info(self) -> None:
        if self.cloud is None:
            return
        lo, hi = np.round(self.lo_mm, 2).tolist(), np.round(self.hi_mm, 2).tolist()
        self.g_scan_info.content = (
            f"{self.cloud.n_total:,} points, {self.cloud.n_points:,} shown "
            f"(colour: local density, red porous to ivory dense). "
            f"Bounds {lo} to {hi} mm."
        )

    # --- the cut-away ----------------------------------------------------------------------

    def keep_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The box of the cloud shown (and pickable), None when nothing is cut away."""
        axis = CUT_AXES.index(self.g_cut_axis.value) - 1
        if axis < 0:
            return None
        lo, hi = np.full(3, -np.inf), np.full(3, np.inf)
        hi[axis] = float(self.g_cut.value)
        return lo, hi

    def set_cut(self, axis: Literal["x", "y", "z"] | None, at_mm: float | None = None) -> None:
        """Hide the points with ``axis`` coordinate beyond ``at_mm`` (None: show them all)."""
        with self._lock:
            _assign(self.g_cut_axis, CUT_AXES[0] if axis is None else f"{axis} >")
            self._set_cut_range()
            if at_mm is not None:
                _assign(self.g_cut, float(at_mm))
            self._show_cloud()

    def _set_cut_range(self) -> None:
        axis = CUT_AXES.index(self.g_cut_axis.value) - 1
        self.g_cut.disabled = axis < 0
        if axis < 0:
            return
        lo, hi = float(self.lo_mm[axis]), float(self.hi_mm[axis])
        self.g_cut.min, self.g_cut.max = lo, hi
        self.g_cut.step = max((hi - lo) / 200, 1e-3)
        _assign(self.g_cut, (lo + hi) / 2)

    def _show_cloud(self) -> None:
        if self.cloud is not None:
            self.scene.show_cloud(self.cloud, keep=self.keep_box())

    def _on_budget(self, event: Any) -> None:
        if event.client is None:
            return
        with self._lock:
            self.max_points = int(self.g_budget.value)
            if self.scan_id is not None:
                self._subsample()
                self._show_cloud()
                self._scan_info()

    def _on_cut_axis(self, event: Any) -> None:
        if event.client is None:
            return
        with self._lock:
            self._set_cut_range()
            self._show_cloud()

    def _on_cut(self, event: Any) -> None:
        if event.client is None:
            return
        with self._lock:
            self._show_cloud()

    def _on_plan_chosen(self, event: Any) -> None:
        if event.client is None:
            return
        plan_id = self._plan_labels.get(self.g_plan.value)
        if plan_id is None:
            self.reset()
        elif plan_id != self.plan_id:
            self.load_plan(plan_id)

    def load_plan(self, plan_id: str) -> None:
        """Put a stored plan's path and parameters into the planner (and its scan on screen)."""
        with self._lock:
            plan = self.plans.get(plan_id)
            if plan.scan_id != self.scan_id:
                self.select_scan(plan.scan_id)
            params = plan.params
            self.base = params
            self._set_gui_params(params)
            _assign(self.g_name, plan.name)
            self.entry = np.asarray(params.entry_mm, dtype=np.float64)
            self.target = np.asarray(params.target_mm, dtype=np.float64)
            self.plan_id, self.plan_params = plan_id, params
            self._refresh_plans()
            _assign(self.g_plan, self._label_of(self._plan_labels, plan_id))
            self._path_changed()
            self._show_result(self.plans.simulate(plan), params)
            self.show_side_view()

    # --- picking ---------------------------------------------------------------------------

    def _on_click(self, event: viser.SceneClickEvent) -> None:
        self._guarded(lambda e: self.pick(e.ray_origin, e.ray_direction))(event)

    def pick(
        self, ray_origin_mm: tuple[float, float, float], ray_direction: tuple[float, float, float]
    ) -> Pick | None:
        """A click's ray: the first click sets the entry, the second the target."""
        with self._lock:
            if self.scan_id is None or (self.entry is not None and self.target is not None):
                return None
            hit = pick_in_index(
                self.index,
                ray_origin_mm,
                ray_direction,
                max_distance_mm=self.pick_radius_mm,
                within_mm=self.keep_box(),
            )
            if hit is None:
                self._say("No bone under the cursor: click on the cloud.")
                return None
            p = np.asarray(hit.point_mm, dtype=np.float64)
            which: Literal["entry", "target"] = "entry" if self.entry is None else "target"
            self.message = f"{which.capitalize()} picked at {np.round(p, 3).tolist()} mm."
            self._set_point(which, p)
            return hit

    def _on_field(self, which: Literal["entry", "target"]) -> Callable[[Any], None]:
        def update(event: Any) -> None:
            if event.client is None:
                return
            handle = self.g_entry if which == "entry" else self.g_target
            self._set_point(which, np.asarray(handle.value, dtype=np.float64))

        return update

    def set_entry(self, p_mm: np.ndarray | tuple[float, float, float]) -> None:
        self._set_point("entry", np.asarray(p_mm, dtype=np.float64))

    def set_target(self, p_mm: np.ndarray | tuple[float, float, float]) -> None:
        self._set_point("target", np.asarray(p_mm, dtype=np.float64))

    def _set_point(self, which: Literal["entry", "target"], p: np.ndarray) -> None:
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise DomainError(f"{which} must be three finite numbers (mm)")
        with self._lock:
            if which == "entry":
                self.entry = p
            else:
                self.target = p
            self._path_changed()

    def reset(self) -> None:
        """Forget the path (the stored plans stay) and start picking again."""
        with self._lock:
            self._clear_path()
            self.message = ""
            self._update_status()

    def _clear_path(self) -> None:
        self.entry = self.target = None
        self.plan_id = self.plan_params = None
        self.result = self.result_params = None
        self.base = schemas.PlanParams(entry_mm=[0, 0, 0], target_mm=[0, 0, 1])
        for g in list(self._gizmos.values()):
            g.remove()
        self._gizmos.clear()
        self.scene.show_point("entry", None, radius_mm=0)
        self.scene.show_point("target", None, radius_mm=0)
        self.scene.show_path(None, diameter_mm=1, pieces=None)
        self.scene.show_markers(None, diameter_mm=1, boundaries=[], switches=[])
        self.g_length.content = ""
        self.g_result.content = "Not simulated yet."
        self.g_plot.visible = False
        self.g_links.content = ""
        if self._plan_labels:
            _assign(self.g_plan, NEW_PLAN)

    def _gizmo(self, which: Literal["entry", "target"], p: np.ndarray) -> None:
        g = self._gizmos.get(which)
        if g is not None:
            if not np.allclose(g.position, p):
                g.position = p
            return
        ext = float(np.max(self.hi_mm - self.lo_mm))
        limits = tuple((float(self.lo_mm[i]) - ext, float(self.hi_mm[i]) + ext) for i in range(3))
        g = self.ui.scene.add_transform_controls(
            f"{PlannerScene.ROOT}/gizmo_{which}",
            scale=90.0,
            fixed=True,  # scale in pixels
            disable_rotations=True,
            translation_limits=limits,  # type: ignore[arg-type]
            position=p,
        )

        def moved(event: viser.TransformControlsEvent) -> None:
            try:
                self._set_point(which, np.asarray(event.target.position, dtype=np.float64))
            except DomainError as exc:
                self._say(str(exc))

        g.on_update(moved)
        self._gizmos[which] = g

    def _path_changed(self) -> None:
        """Redraw entry, target and the path; an edited path is shown unsimulated."""
        r = self.g_diameter.value / 2
        points: tuple[tuple[Literal["entry", "target"], np.ndarray | None], ...] = (
            ("entry", self.entry),
            ("target", self.target),
        )
        for which, p in points:
            self.scene.show_point(which, p, radius_mm=self.scene.scale(r).marker_radius_mm)
            field = self.g_entry if which == "entry" else self.g_target
            if p is not None:
                _assign(field, tuple(float(v) for v in np.round(p, 4)))
            if self.entry is not None and self.target is not None and p is not None:
                self._gizmo(which, p)  # once both are set: gizmos would catch the picking clicks
        path = self.path()
        self.g_length.content = "" if path is None else f"Path length {path.length_mm:.2f} mm."
        current = self.result_params is not None and self._same_path(self.result_params)
        if not current:
            self.scene.show_markers(None, diameter_mm=1, boundaries=[], switches=[])
        self.scene.show_path(
            path,
            diameter_mm=self.g_diameter.value,
            pieces=self._pieces() if current else None,
        )
        self._update_status()

    def _same_path(self, p: schemas.PlanParams) -> bool:
        return (
            self.entry is not None
            and self.target is not None
            and np.allclose(p.entry_mm, self.entry, atol=1e-9)
            and np.allclose(p.target_mm, self.target, atol=1e-9)
            and math.isclose(p.drill.diameter_mm, self.g_diameter.value)
        )

    def path(self) -> ScrewPath | None:
        if self.entry is None or self.target is None:
            return None
        if float(np.linalg.norm(self.target - self.entry)) < 1e-6:
            return None
        return ScrewPath(as_xyz(self.entry), as_xyz(self.target))

    # --- parameters ------------------------------------------------------------------------

    def _on_param(self, event: Any) -> None:
        with self._lock:
            if self.entry is not None or self.target is not None:
                self._path_changed()

    def _on_preset(self, event: Any) -> None:
        paper = self.g_preset.value == PRESET_PAPER
        defaults = schemas.MaterialIn()
        for n, h in self.g_material.items():
            if paper:
                _assign(h, float(getattr(defaults, n)))
            h.disabled = paper

    def _set_gui_params(self, p: schemas.PlanParams) -> None:
        _assign(self.g_diameter, p.drill.diameter_mm)
        _assign(self.g_vertex, p.drill.vertex_angle_deg)
        _assign(self.g_feed, p.drill.feed_mm_s)
        paper = p.material == schemas.MaterialIn()
        _assign(self.g_preset, PRESET_PAPER if paper else PRESET_CUSTOM)
        for n, h in self.g_material.items():
            _assign(h, float(getattr(p.material, n)))
            h.disabled = paper
        _assign(self.g_k1, p.recognition.k1)
        _assign(self.g_k2, p.recognition.k2)
        _assign(self.g_stop, next(k for k, v in STOP_OPTIONS.items() if v == p.recognition.stop_at))

    def params(self) -> schemas.PlanParams:
        """The plan parameters on screen (validated as the API validates them)."""
        if self.entry is None or self.target is None:
            raise DomainError("pick the entry and the target first (two clicks on the bone)")
        b = self.base.model_dump()
        b["entry_mm"] = [float(v) for v in self.entry]
        b["target_mm"] = [float(v) for v in self.target]
        b["drill"] |= {
            "diameter_mm": float(self.g_diameter.value),
            "vertex_angle_deg": float(self.g_vertex.value),
            "feed_mm_s": float(self.g_feed.value),
        }
        b["material"] = {n: float(h.value) for n, h in self.g_material.items()}
        b["recognition"] |= {
            "k1": float(self.g_k1.value),
            "k2": float(self.g_k2.value),
            "stop_at": STOP_OPTIONS[self.g_stop.value],
        }
        params = schemas.PlanParams.model_validate(b)
        path_of(params)  # refuses a zero-length path
        return params

    # --- simulate and save -----------------------------------------------------------------

    def _ensure_plan(self, params: schemas.PlanParams) -> str:
        """The stored plan with these parameters: the current one, or a new one."""
        name = self.g_name.value.strip()[:255]
        if self.plan_id is not None and self.plan_params == params:
            row = self.store.plan(self.plan_id)
            if row.name != name:
                self.store.update_plan(self.plan_id, name=name)
            return self.plan_id
        assert self.scan_id is not None  # params() needs a picked path, so a scan
        body = schemas.PlanIn(scan_id=self.scan_id, name=name, **params.model_dump())
        out = self.plans.create(body)
        self.plan_id, self.plan_params = out.id, params
        self._refresh_plans()
        return out.id

    def simulate(self) -> str:
        """Simulate the path on screen, store it as a plan (once per distinct parameters),
        colour the path by layer and show the key parameters and the force plot."""
        with self._lock:
            params = self.params()
            plan_id = self._ensure_plan(params)
            assert self.scan_id is not None
            result = self.plans.simulate_params(self.scan_id, params)
            self._show_result(result, params)
            self.show_side_view()
            self.message = f"Simulated and stored as plan {plan_id[:8]}."
            self._update_status()
            return plan_id

    def save(self) -> str:
        """Store the path on screen as a plan (with the name typed), simulated."""
        with self._lock:
            plan_id = self._ensure_plan(self.params())
            self._show_links(plan_id)
            self._refresh_plans()
            self.message = f"Saved as plan {plan_id[:8]}."
            self._update_status()
            return plan_id

    def _pieces(self) -> list[Any] | None:
        if self.result is None:
            return None
        return layer_pieces(self.result.path.length_mm, self.result.boundaries.as_dict())

    def _show_result(self, result: force.SimulationResult, params: schemas.PlanParams) -> None:
        self.result, self.result_params = result, params
        path = result.path
        d = params.drill.diameter_mm
        self.scene.show_path(path, diameter_mm=d, pieces=self._pieces())
        self.scene.show_markers(
            path,
            diameter_mm=d,
            boundaries=path_markers(path, result.boundaries.as_dict()),
            switches=path_markers(path, result.predicted_switch_mm or {}),
            side=self._label_side(path),
        )
        summ = summary_of(result, recognition=params.recognition)
        k, b, th, ps = (
            summ["key_parameters"],
            summ["boundaries_mm"],
            summ["thresholds"],
            summ["predicted_switch_mm"],
        )
        lines = [
            "| | |",
            "|---|---|",
            f"| F_peak1 / F_peak2 | {_fmt(k['f_peak1'], ' N')} / {_fmt(k['f_peak2'], ' N')} |",
            f"| F_s (cancellous) | {_fmt(k['f_s'], ' N')} |",
            f"| h_p1 / h_s / h_p2 | {_fmt(k['h_p1'])} / {_fmt(k['h_s'])} / {_fmt(k['h_p2'])} mm |",
            "| B1 .. B4 | " + " / ".join(_fmt(b[n]) for n in ("B1", "B2", "B3", "B4")) + " mm |",
            "| f_th1 .. f_th3 | "
            + " / ".join(_fmt(th[n]) for n in ("f_th1", "f_th2", "f_th3"))
            + " N |",
            "| P_s2 .. P_s5 | "
            + " / ".join(_fmt(ps[n]) for n in ("P_s2", "P_s3", "P_s4", "P_s5"))
            + " mm |",
            "| Layers | "
            + (
                " · ".join(
                    f"{la['kind']} {_fmt(la['start_mm'])}-{_fmt(la['end_mm'])}"
                    for la in summ["layers"]
                )
                or "none found"
            )
            + " |",
        ]
        self.g_result.content = "\n".join([*verdict_lines(summ["safety"]), *lines]) + "".join(
            f"\n\n*{w}*" for w in summ["warnings"]
        )
        png = plots.force_plot(
            result,
            fmt="png",
            title=self.g_name.value or "viewer plan",
            safety=summ["safety"],
        )
        self.g_plot.image = png_to_array(png)
        self.g_plot.visible = True
        if self.plan_id is not None and self.plan_params == params:
            self._show_links(self.plan_id)

    @staticmethod
    def _label_side(path: ScrewPath) -> np.ndarray:
        view = np.zeros(3)
        view[section_axis(path.axis)] = 1.0
        return side_direction(path.axis, view=view)

    def _show_links(self, plan_id: str) -> None:
        base = ""  # the viewer is served by the app itself (under /viewer/): same origin
        self.g_links.content = (
            f"Plan **{plan_id[:8]}**: [page in the web app]({base}/#/plans/{plan_id}) · "
            f"[JSON export]({base}/api/plans/{plan_id}/export) "
            "(the API asks for the bearer token)"
        )

    # --- cameras ---------------------------------------------------------------------------

    def _camera(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._view_dir is None and self._frame_known:
            return patient_camera(self._patient_T_image, self.lo_mm, self.hi_mm)
        return camera_view(self.lo_mm, self.hi_mm, view_dir=self._view_dir)

    def _aim(self, client: viser.ClientHandle) -> None:
        pos, look, up = self._camera()
        with client.atomic():
            client.camera.up_direction = up
            client.camera.position = pos
            client.camera.look_at = look

    def _clients(self) -> list[viser.ClientHandle]:
        """The browsers this session draws on: its client, or all of them."""
        if isinstance(self.ui, viser.ClientHandle):
            return [self.ui]
        return list(self.server.get_clients().values())

    def _initial_camera(self) -> Any:
        """The server's camera for new browsers, when this session draws on all of them."""
        return None if isinstance(self.ui, viser.ClientHandle) else self.server.initial_camera

    def _aim_cameras(self) -> None:
        pos, look, up = self._camera()
        ic = self._initial_camera()
        if ic is not None:
            ic.up, ic.position, ic.look_at = up, pos, look
            ic.far = float(np.linalg.norm(pos - look)) * 20 + 100.0
        for client in self._clients():
            self._aim(client)

    def flip_view(self) -> None:
        """Look at the cloud from the opposite side (to pick a target on the far surface):
        each browser's camera is mirrored through the point it looks at."""
        with self._lock:
            pos, look, _ = self._camera()
            self._view_dir = (pos - look) / np.linalg.norm(pos - look)
            ic = self._initial_camera()
            if ic is not None:
                ic.position = 2 * look - pos
                ic.look_at = look
            for client in self._clients():
                cam = client.camera
                c_pos, c_look = np.asarray(cam.position), np.asarray(cam.look_at)
                with client.atomic():
                    cam.position = 2 * c_look - c_pos
                    cam.look_at = c_look

    def show_side_view(self) -> None:
        """Cut the cloud away along the path's centre plane and look at the section from the
        side: the layers the path crosses, its colours and labels side by side."""
        with self._lock:
            path = self.path()
            if path is None:
                raise DomainError("pick the entry and the target first (two clicks on the bone)")
            pos, look, up, k = side_view(path, self.lo_mm, self.hi_mm)
            self.set_cut("xyz"[k], float(look[k]))  # type: ignore[arg-type]
            self._view_dir = (look - pos) / np.linalg.norm(look - pos)
            ic = self._initial_camera()
            if ic is not None:
                ic.up, ic.position, ic.look_at = up, pos, look
            for client in self._clients():
                with client.atomic():
                    client.camera.up_direction = up
                    client.camera.position = pos
                    client.camera.look_at = look

    # --- live runs -------------------------------------------------------------------------

    def start_demo(self) -> str:
        """A demo run of the current plan (the wrench simulator streams into it)."""
        if self.loop is None:
            raise Conflict("demo runs need the application's event loop (not available here)")
        with self._lock:
            plan_id = self.plan_id if self.plan_id is not None else self.simulate()
            if self.plan_params is not None and self.entry is not None:
                if self.plan_params != self.params():
                    plan_id = self.simulate()
        opts = schemas.DemoRunIn(speed=float(self.g_demo_speed.value))
        self.plans.require_stop_feasible(self.plans.get(plan_id))
        lr, stream = self.manager.prepare_demo(plan_id, opts)

        async def launch() -> None:
            self.manager.launch_demo(lr, stream, opts)

        asyncio.run_coroutine_threadsafe(launch(), self.loop).result(timeout=10)
        self._say(f"Demo run {lr.id[:8]} started.")
        return lr.id

    def _watched_run(self) -> tuple[str, dict[str, Any]] | None:
        """(plan id, state message) to show: the current plan's run, else one on this scan's."""
        live = list(self.hub.live.values())
        if self.plan_id is not None:
            for plan_id, current, msg in reversed(live):
                if plan_id == self.plan_id and current:
                    return plan_id, msg
        ours = set(self._plan_labels.values())
        streaming = [(p, m) for p, _c, m in live if p in ours and m.get("connected")]
        if streaming:
            return streaming[-1]
        return None

    def _clear_live(self) -> None:
        self._live_key = None
        self.scene.show_tip(None, None, diameter_mm=1, state=1, stopped=False, text="")
        self.g_live.content = "No live run."

    def poll_live(self) -> None:
        """Move the drill's tip to the watched run's depth, coloured by its state."""
        if not self._lock.acquire(timeout=0.05):
            return
        try:
            watched = self._watched_run()
            if watched is None:
                if self._live_key is not None:
                    self._clear_live()
                return
            plan_id, msg = watched
            stopped = bool(msg["stop"])
            key = (msg["run_id"], msg["n_samples"], stopped, msg["connected"])
            if key == self._live_key:
                return
            self._live_key = key
            path = self._plan_paths.get(plan_id)
            if path is None:
                path = self.plans.get(plan_id).path
                self._plan_paths[plan_id] = path
            state = DrillState(int(msg["state"]))
            depth, thrust = msg["depth_mm"], msg["thrust_N"]
            text = f"{state.label} {_fmt(depth)} mm" + (" STOP" if stopped else "")
            d = self.plan_params.drill.diameter_mm if self.plan_params else self.g_diameter.value
            self.scene.show_tip(
                path,
                depth,
                diameter_mm=d,
                state=int(state),
                stopped=stopped,
                text=text,
                side=self._label_side(path),
            )
            switches = ", ".join(
                f"{n} {_fmt(v)}" for n, v in msg["switch_positions"].items() if v is not None
            )
            streaming = ", streaming" if msg["connected"] else ""
            self.g_live.content = (
                f"Run **{msg['run_id'][:8]}** ({msg['source']}{streaming}): "
                f"**{state.label}** at {_fmt(depth)} mm, thrust {_fmt(thrust, ' N')}, "
                f"{msg['n_samples']} samples."
                + (f"\n\nSwitches: {switches} mm." if switches else "")
                + (f"\n\n**Stopped:** {msg['reason']}" if stopped else "")
            )
        finally:
            self._lock.release()
