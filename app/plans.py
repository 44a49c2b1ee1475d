"""The application layer of plans: a typed ``Plan`` read once from its row, and what is done
with it (create, simulate with overrides, export, import, the recognizer of a live run).

Routes, the 3D viewer, the bridges and the demo seeding call :class:`Plans`; no caller
re-validates a stored row itself, and no route calls another route. Stored plan parameters
carry ``params_version``: 2 holds the material in K_area (N/mm^2); rows without it are of the
first format (per-point K) and are migrated on read with their own cloud's voxel volume and
step (drilling-model.md section 11), so an old plan simulates the same forces as before.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
from anyio import to_thread

from app import scan_jobs, schemas
from app.compute import ComputeFailed, ComputePool, index_files_of, open_index
from app.db import PlanRow, ScanRow, utcnow
from app.store import Conflict, Store, new_id
from app.sweeps import SweepRunner
from services import force, identify, labels, recognizer, registration, safety
from services import sweep as services_sweep
from services.errors import DomainError
from services.geometry import Drill, ScrewPath
from services.path import CloudIndex

T = TypeVar("T")

PARAMS_VERSION = schemas.STORED_PARAMS_VERSION
"""Format of ``PlanRow.params``: 2 = material in K_area; absent = 1, per-point K."""

EXPORT_VERSION: Literal[2] = 2

_K_NAMES = ("K_p1", "K_s", "K_p2")


# --- the typed plan ------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """A stored plan, parsed once: its parameters and the core's value types built from them."""

    id: str
    scan_id: str
    name: str
    created_at: datetime
    params: schemas.PlanParams
    bone_T_image: list[list[float]] | None
    registration: dict[str, Any] | None
    simulation_summary: dict[str, Any] | None
    migrated: bool = False
    """True when the row was of the first format (per-point K) and converted on read."""

    @property
    def path(self) -> ScrewPath:
        return path_of(self.params)

    @property
    def drill(self) -> Drill:
        return drill_of(self.params)

    @property
    def recognizer_settings(self) -> recognizer.RecognizerSettings:
        return recognizer_settings_of(self.params)

    @property
    def stop_at(self) -> int | None:
        return self.params.recognition.stop_at

    def bone_point(self, p_image: list[float]) -> list[float] | None:
        """A point of the image frame in the bone frame (None when not registered)."""
        if self.bone_T_image is None:
            return None
        m = np.asarray(self.bone_T_image, dtype=float)
        return (m[:3, :3] @ np.asarray(p_image, dtype=float) + m[:3, 3]).tolist()

    def out(self) -> schemas.PlanOut:
        return schemas.PlanOut(
            id=self.id,
            scan_id=self.scan_id,
            name=self.name,
            created_at=self.created_at,
            **self.params.model_dump(),
            bone_T_image=self.bone_T_image,
            entry_bone_mm=self.bone_point(self.params.entry_mm),
            target_bone_mm=self.bone_point(self.params.target_mm),
            registration=self.registration,
            simulation_summary=self.simulation_summary,
        )


def drill_of(p: schemas.PlanParams) -> Drill:
    d = p.drill
    return Drill(
        diameter_mm=d.diameter_mm,
        vertex_angle_deg=d.vertex_angle_deg,
        feed_mm_s=d.feed_mm_s,
        spindle_rpm=d.spindle_rpm,
    )


def path_of(p: schemas.PlanParams) -> ScrewPath:
    """The plan's path; refuses (InvalidParameters) a zero-length or non-finite one."""
    e, t = p.entry_mm, p.target_mm
    return ScrewPath((e[0], e[1], e[2]), (t[0], t[1], t[2]))


def recognizer_settings_of(p: schemas.PlanParams) -> recognizer.RecognizerSettings:
    r = p.recognition
    ax = r.axis_sensor
    return recognizer.RecognizerSettings(
        debounce_s=r.debounce_s,
        tare_s=r.tare_s,
        filter_window_s=r.filter_window_s,
        axis_sensor=(ax[0], ax[1], ax[2]),
        stop_at=r.stop_at,
        depth_margin_mm=r.depth_margin_mm,
        ceiling_factor=r.ceiling_factor,
        stall_timeout_s=r.stall_timeout_s,
        feed_mm_s=p.drill.feed_mm_s,
        start_depth_mm=p.simulation.x_start_mm,
    )


def _aware(dt: datetime) -> datetime:
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


def stored_params(p: schemas.PlanParams) -> dict[str, Any]:
    """The JSON stored in ``PlanRow.params`` (current format)."""
    return p.model_dump() | {"params_version": PARAMS_VERSION}


def migrate_material(
    material: Mapping[str, Any], *, step_mm: float, point_volume_mm3: float | None
) -> dict[str, Any]:
    """First-format material (K in N per point per step) to K_area (N/mm^2).

    ``K_area = K dx / v_point`` (``force.Material.from_per_point``). A cloud without a voxel
    volume (a ready point cloud) gives no conversion: the K_area preset stands in for its K.
    """
    preset = schemas.MaterialIn()
    old = {n: float(material.get(n, getattr(preset, n))) for n in schemas.MaterialIn.model_fields}
    if point_volume_mm3 is None or not point_volume_mm3 > 0:
        return old | {n: getattr(preset, n) for n in _K_NAMES}
    m = force.Material.from_per_point(
        old["K_p1"],
        old["K_s"],
        old["K_p2"],
        old["E_p1"],
        old["E_p2"],
        point_volume_mm3=float(point_volume_mm3),
        step_mm=step_mm,
    )
    return material_in(m).model_dump()


def params_from_stored(raw: Mapping[str, Any], scan: ScanRow) -> tuple[schemas.PlanParams, bool]:
    """Parse ``PlanRow.params`` (either format); (params, migrated)."""
    data = dict(raw)
    version = data.pop("params_version", 1)
    if version == PARAMS_VERSION:
        return schemas.PlanParams.model_validate(data), False
    sim = dict(data.get("simulation") or {})
    step = float(sim.get("step_mm") or 0.05)  # the first format's default step
    sim.setdefault("step_mm", step)
    sim.setdefault("w_seg_mm", 0.3)  # and window: an old plan keeps simulating as it did
    data["simulation"] = sim
    data["material"] = migrate_material(
        data.get("material") or {},
        step_mm=step,
        point_volume_mm3=scan.meta.get("point_volume_mm3"),
    )
    return schemas.PlanParams.model_validate(data), True


def merge(p: schemas.PlanParams, overrides: schemas.SimulateIn | None) -> schemas.PlanParams:
    """``p`` with the fields the caller named in ``overrides``, field by field.

    ``{"simulation": {"a": 0.4}}`` changes ``a`` only; the plan's step, window and layer rule
    stay. A field sent as null (``"step_mm": null``) is set to null ("from the scan").
    """
    if overrides is None:
        return p
    merged = p.model_dump()
    for section, values in overrides.model_dump(exclude_unset=True).items():
        if values is None:
            continue
        merged[section] = merged[section] | values
    return schemas.PlanParams.model_validate(merged)


# --- the core ------------------------------------------------------------------------------


def run_simulation(
    index: CloudIndex | services_sweep.IndexFiles,
    p: schemas.PlanParams,
    *,
    spacing_mm: tuple[float, float, float] | None = None,
) -> force.SimulationResult:
    """The plan's thrust simulation with its predicted switch positions (spec 5, 6 and 11).

    ``index`` is the scan's index, or its memory-mappable files (what a compute worker is
    given: :mod:`app.compute`). Step and window left null are chosen by the core from the
    voxel ``spacing_mm`` (x, y, z) along the path; without it, from the cloud's point volume
    (an isotropic voxel).
    """
    options = simulation_options(p, spacing_mm=spacing_mm)
    result, predicted = services_sweep.evaluate_path(open_index(index), path_of(p), options)
    return dataclasses.replace(result, predicted_switch_mm=predicted)


@dataclass(frozen=True)
class Simulated:
    """A cached simulation: the core's result, and the JSON of its ``SimulationOut`` answer
    once built (in the compute worker that simulated it, or on the first request for it)."""

    result: force.SimulationResult
    answer_json: str | None = None


def answer_json(r: force.SimulationResult, p: schemas.PlanParams) -> str:
    """The ``POST .../simulate`` answer of a simulation of ``p`` (its safety verdict uses the
    recognition settings, which are part of the cache's key)."""
    return simulation_out(r, recognition=p.recognition).model_dump_json()


def simulate_job(
    files: services_sweep.IndexFiles,
    params_json: str,
    spacing_mm: tuple[float, float, float] | None,
) -> Simulated:
    """:func:`run_simulation` as a compute job, with its HTTP answer built beside it (the
    server then only sends the text: no model construction and no JSON encoding in its
    process). The parameters travel as their JSON (a str pickles in microseconds, a pydantic
    model in a third of a millisecond of the server's CPU)."""
    p = schemas.PlanParams.model_validate_json(params_json)
    result = run_simulation(files, p, spacing_mm=spacing_mm)
    return Simulated(result, answer_json(result, p))


def fit_fields(
    result: force.SimulationResult,
    curve: Any,
    *,
    layer_rule: Any = None,
    csv_axis: Sequence[float] | None = None,
) -> dict[str, Any]:
    """The material fit (eq. 4) of a measured curve as the answer's fields (a compute job).

    ``curve``: (depth_mm, force_n) arrays; with ``csv_axis`` the bytes of a force CSV, read
    with that sensor axis.
    """
    if csv_axis is not None:
        curve = identify.read_force_csv(bytes(curve), axis_sensor=tuple(csv_axis))
    fit = identify.fit_material(result, curve, layer_rule=layer_rule)
    return schemas.IdentifyOut.fields_of(fit)


def simulation_options(
    p: schemas.PlanParams, *, spacing_mm: tuple[float, float, float] | None = None
) -> services_sweep.SimulationOptions:
    """The plan's simulation and recognizer options in the core's terms (one path or a sweep)."""
    s, m = p.simulation, p.material
    return services_sweep.SimulationOptions(
        drill=drill_of(p),
        material=force.Material(K_p1=m.K_p1, K_s=m.K_s, K_p2=m.K_p2, E_p1=m.E_p1, E_p2=m.E_p2),
        step_mm=s.step_mm,
        w_seg_mm=s.w_seg_mm,
        a=s.a,
        layer_rule=s.layer_rule,
        k1=p.recognition.k1,
        k2=p.recognition.k2,
        x_start_mm=s.x_start_mm,
        overrun_mm=s.overrun_mm,
        spacing_mm=spacing_mm,
        recognizer=recognizer_settings_of(p),
    )


def material_in(material: force.Material) -> schemas.MaterialIn:
    """A core material (K_area and E, N/mm^2) as the HTTP model."""
    return schemas.MaterialIn(
        **dict(zip(("K_p1", "K_s", "K_p2", "E_p1", "E_p2"), material.as_tuple(), strict=True))
    )


SpacingLookup = Callable[[str], "Sequence[float] | None"]
"""A scan id to its voxel spacing (x, y, z) in mm, None for a cloud without voxels."""
ScanDirLookup = Callable[[str], Path]
"""A scan id to the folder it is stored in (``scans/<id>/``, with its ``index.npz``)."""
IndexArg = CloudIndex | Callable[[], CloudIndex]
"""The scan's index, or how to get it (only called when the simulation runs in-process)."""


class SimulationCache:
    """Recent simulations by (scan, parameters): a plan's page, plot and export share one.

    ``spacing_of`` gives a scan's voxel spacing, from which the core picks the default step
    and window (drilling-model.md 11); every caller of ``get`` thus simulates the same way.

    With a ``pool`` (and ``scan_dir_of``), a miss runs :func:`simulate_job` in a compute
    worker on the scan's index files (the HTTP answer is built there too) and the caller
    waits on its future (holding no GIL); without one (tests of the core, the CLI), in the
    calling thread on the index it is given. Either way a miss that is already being computed
    is not computed again: concurrent callers of the same key wait on the same future.
    ``counts`` tells hits, misses, shared waits and runs.
    """

    def __init__(
        self,
        size: int = 32,
        *,
        spacing_of: SpacingLookup | None = None,
        pool: ComputePool | None = None,
        scan_dir_of: ScanDirLookup | None = None,
    ) -> None:
        if pool is not None and scan_dir_of is None:
            raise ValueError("a SimulationCache with a pool needs scan_dir_of")
        self._items: OrderedDict[str, Simulated] = OrderedDict()
        self._running: dict[str, Future[Simulated]] = {}
        self._size = size
        self._lock = threading.Lock()
        self._spacing_of = spacing_of
        self.pool = pool
        self._scan_dir_of = scan_dir_of
        self.counts = {"hits": 0, "misses": 0, "shared": 0, "runs": 0}
        self._spacings: dict[str, tuple[float, float, float] | None] = {}

    def spacing_mm(self, scan_id: str) -> tuple[float, float, float] | None:
        """The scan's voxel spacing (x, y, z) in mm, None for a cloud without voxels.

        Remembered per scan (a scan's voxels never change and its id is never reused): a
        miss does not read the database for it again."""
        with self._lock:
            if scan_id in self._spacings:
                return self._spacings[scan_id]
        spacing = None if self._spacing_of is None else self._spacing_of(scan_id)
        out = None if spacing is None else (float(spacing[0]), float(spacing[1]), float(spacing[2]))
        with self._lock:
            self._spacings[scan_id] = out
        return out

    def get(
        self, index: IndexArg, scan_id: str, p: schemas.PlanParams, *, bounded: bool = True
    ) -> force.SimulationResult:
        """The simulation of ``p`` on the scan (blocking).

        ``bounded=False`` admits the job to the pool past its bound (the live path's
        simulations): it waits its turn instead of being refused with ComputeBusy.
        """
        key, fut, compute = self._future(scan_id, p, bounded)
        if compute:  # in-process: this thread computes for every waiter
            self._compute(fut, key, index, scan_id, p)
        return fut.result().result

    async def get_async(
        self, index: IndexArg, scan_id: str, p: schemas.PlanParams, *, bounded: bool = True
    ) -> force.SimulationResult:
        """:meth:`get` for the event loop: awaits the pool, or a thread without one."""
        return (await self._simulated_async(index, scan_id, p, bounded))[1].result

    async def answer_async(self, index: IndexArg, scan_id: str, p: schemas.PlanParams) -> str:
        """The ``SimulationOut`` JSON of the simulation of ``p``: on a hit or a pooled miss
        as it was built with the simulation (no work on the event loop); an entry computed
        in-process gets it built once, in a thread."""
        key, sim = await self._simulated_async(index, scan_id, p, True)
        if sim.answer_json is not None:
            return sim.answer_json
        text: str = await to_thread.run_sync(answer_json, sim.result, p)
        with self._lock:
            if self._items.get(key) is sim:
                self._items[key] = dataclasses.replace(sim, answer_json=text)
        return text

    async def _simulated_async(
        self, index: IndexArg, scan_id: str, p: schemas.PlanParams, bounded: bool
    ) -> tuple[str, Simulated]:
        """The cache's key of ``p`` and its entry (computed, or awaited, on a miss)."""
        if scan_id not in self._spacings:  # the database is read in a thread, once a scan
            await to_thread.run_sync(self.spacing_mm, scan_id)
        key, fut, compute = self._future(scan_id, p, bounded)
        if compute:
            await to_thread.run_sync(self._compute, fut, key, index, scan_id, p)
        if fut.done():  # a hit: no hop through the loop's callbacks
            return key, fut.result()
        return key, await asyncio.wrap_future(fut)

    def _future(
        self, scan_id: str, p: schemas.PlanParams, bounded: bool
    ) -> tuple[str, Future[Simulated], bool]:
        """The key and its future: done (a hit), shared (running), or new; and whether the
        caller must compute it in-process."""
        key = scan_id + p.model_dump_json()
        spacing = self.spacing_mm(scan_id) if self.pool is not None else None
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                self.counts["hits"] += 1
                done: Future[Simulated] = Future()
                done.set_result(hit)
                return key, done, False
            running = self._running.get(key)
            if running is not None:
                self.counts["shared"] += 1
                return key, running, False
            self.counts["misses"] += 1
            if self.pool is None or self._scan_dir_of is None:
                fut: Future[Simulated] = Future()
                self._running[key] = fut
                return key, fut, True
            files = index_files_of(self._scan_dir_of(scan_id))
            fut = self.pool.submit(
                simulate_job, files, key[len(scan_id) :], spacing, bounded=bounded
            )  # ComputeBusy propagates: nothing is registered
            self.counts["runs"] += 1
            self._running[key] = fut
        fut.add_done_callback(lambda f: self._settle(key, f))
        return key, fut, False

    def _compute(
        self,
        fut: Future[Simulated],
        key: str,
        index: IndexArg,
        scan_id: str,
        p: schemas.PlanParams,
    ) -> None:
        with self._lock:
            self.counts["runs"] += 1
        try:
            idx = index if isinstance(index, CloudIndex) else index()
            fut.set_result(Simulated(run_simulation(idx, p, spacing_mm=self.spacing_mm(scan_id))))
        except BaseException as exc:  # every waiter gets it; the caller re-raises it
            fut.set_exception(exc)
        self._settle(key, fut)

    def _settle(self, key: str, fut: Future[Simulated]) -> None:
        with self._lock:
            self._running.pop(key, None)
            if fut.cancelled() or fut.exception() is not None:
                return  # a failure is not cached: the next request tries again
            self._items[key] = fut.result()
            while len(self._items) > self._size:
                self._items.popitem(last=False)


# --- answers -------------------------------------------------------------------------------


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def layers_of(r: force.SimulationResult) -> list[dict[str, Any]]:
    """The layers the path crosses (kind, start_mm, end_mm, mean BV/TV)."""
    return [
        {
            "kind": la.kind,
            "start_mm": float(la.start_mm),
            "end_mm": float(la.end_mm),
            "bvtv": float(la.bvtv),
        }
        for la in r.layers
    ]


def safety_of(r: force.SimulationResult, recognition: schemas.RecognitionIn) -> dict[str, Any]:
    """The safety verdict of a simulation for the plan's recognizer (services.safety): its
    ``stop_at``, and its debounce, which sets how far past the switch the STOP comes."""
    v = safety.safety_verdict(
        r,
        r.predicted_switch_mm or {},
        stop_at=recognition.stop_at,
        debounce_s=recognition.debounce_s,
    )
    return {
        "stop_feasible": bool(v.stop_feasible),
        "reasons": list(v.reasons),
        "stop_depth_mm": _num(v.stop_depth_mm),
        "margin_to_far_surface_mm": _num(v.margin_to_far_surface_mm),
    }


def summary_of(r: force.SimulationResult, *, recognition: schemas.RecognitionIn) -> dict[str, Any]:
    """The simulation's key numbers (stored on the plan and exported with it)."""
    k, th = r.key, r.thresholds
    return {
        "boundaries_mm": {n: _num(v) for n, v in r.boundaries.as_dict().items()},
        "key_parameters": {
            n: _num(getattr(k, n)) for n in ("f_peak1", "f_peak2", "f_s", "h_p1", "h_s", "h_p2")
        },
        "thresholds": {
            n: None if th is None else _num(getattr(th, n))
            for n in ("f_th1", "f_th2", "f_th3", "f_th4")
        },
        "predicted_switch_mm": {
            n: _num((r.predicted_switch_mm or {}).get(n)) for n in recognizer.SWITCH_NAMES
        },
        "path_length_mm": r.path.length_mm,
        "step_mm": r.step_mm,
        "w_seg_mm": r.w_seg_mm,
        "layers": layers_of(r),
        "safety": safety_of(r, recognition),
        "warnings": list(r.warnings),
    }


def simulation_out(
    r: force.SimulationResult, *, recognition: schemas.RecognitionIn
) -> schemas.SimulationOut:
    summ = summary_of(r, recognition=recognition)
    return schemas.SimulationOut(
        depth_mm=r.depth_mm.tolist(),
        force_N=r.force_n.tolist(),
        cutting_N=r.cutting_n.tolist(),
        elastic_N=r.elastic_n.tolist(),
        density=r.area_removed_mm2.sum(axis=1).tolist(),
        tip_layer=r.tip_layer.astype(int).tolist(),
        boundaries_mm=schemas.Boundaries(**summ["boundaries_mm"]),
        key_parameters=schemas.KeyParametersOut(**summ["key_parameters"]),
        thresholds=schemas.ThresholdsOut(**summ["thresholds"]),
        predicted_switch_mm=schemas.SwitchPositions(**summ["predicted_switch_mm"]),
        step_mm=r.step_mm,
        w_seg_mm=r.w_seg_mm,
        a=r.a,
        layer_rule=r.layer_rule,
        point_volume_mm3=r.point_volume_mm3,
        bvtv=r.bvtv.tolist(),
        layers=[schemas.LayerOut(**la) for la in summ["layers"]],
        safety=schemas.SafetyOut(**summ["safety"]),
        K_area_N_mm2={n: getattr(r.material, n) for n in _K_NAMES},
        units=dict(labels.UNITS),
        warnings=summ["warnings"],
    )


# --- the service ---------------------------------------------------------------------------


def _xyz(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{float(c):.2f}" for c in v) + ")"


class PathMissesBone(DomainError):
    """A new plan whose path meets no bone, refused before it is stored (mapped to 422)."""


class StopNotFeasible(Conflict):
    """A plan whose automatic stop cannot work was asked to arm it (409 with the reasons)."""

    def __init__(self, plan_id: str, reasons: list[str]) -> None:
        self.reasons = reasons
        super().__init__(
            "automatic stop not feasible: "
            + " ".join(reasons)
            + f" (plan {plan_id!r}: re-plan the path, or set recognition.stop_at to null to"
            " drill without an automatic stop)"
        )


def _params_of(body: schemas.PlanIn) -> schemas.PlanParams:
    """A new plan's parameters (its body without the scan and the name)."""
    return schemas.PlanParams.model_validate(body.model_dump(exclude={"scan_id", "name"}))


class Plans:
    """Plans of one store: read, create, simulate, export, import, arm a recognizer."""

    def __init__(self, store: Store, sims: SimulationCache) -> None:
        self.store = store
        self.sims = sims
        self._params: OrderedDict[str, tuple[str, schemas.PlanParams]] = OrderedDict()
        self._params_seen_removed = store.plans_removed
        self._params_lock = threading.Lock()

    # reading

    def of_row(self, row: PlanRow) -> Plan:
        params, migrated = params_from_stored(row.params, self.store.scan(row.scan_id))
        return Plan(
            id=row.id,
            scan_id=row.scan_id,
            name=row.name,
            created_at=_aware(row.created_at),
            params=params,
            bone_T_image=row.bone_T_image,
            registration=row.registration,
            simulation_summary=row.simulation,
            migrated=migrated,
        )

    def get(self, plan_id: str) -> Plan:
        return self.of_row(self.store.plan(plan_id))

    def _known_params(self, plan_id: str) -> tuple[str, schemas.PlanParams] | None:
        with self._params_lock:
            if self._params_seen_removed != self.store.plans_removed:
                self._params.clear()  # a plan was deleted: forget them all (rare, cheap)
                self._params_seen_removed = self.store.plans_removed
            known = self._params.get(plan_id)
            if known is not None:
                self._params.move_to_end(plan_id)
            return known

    async def params_of(self, plan_id: str) -> tuple[str, schemas.PlanParams]:
        """The plan's scan id and parameters (NotFound for an unknown plan).

        A stored plan's parameters never change (a rename or a registration changes other
        fields; new parameters make a new plan), so they are kept for the 256 most recent
        plans and a simulate request of a known plan reads no database. Deleting plans
        (alone or with their scan) through this server's store drops what was kept; the
        server is one process (the live sessions are in it too), so no other writer deletes
        behind its back."""
        known = self._known_params(plan_id)
        if known is not None:
            return known
        removed = self.store.plans_removed
        plan = await to_thread.run_sync(self.get, plan_id)
        out = (plan.scan_id, plan.params)
        with self._params_lock:
            if removed == self.store.plans_removed == self._params_seen_removed:
                self._params[plan_id] = out
                while len(self._params) > 256:
                    self._params.popitem(last=False)
        return out

    def find(self, scan_id: str | None = None) -> list[Plan]:
        """All plans (of one scan when given), oldest first."""
        return [self.of_row(r) for r in self.store.plans(scan_id)]

    # simulating

    def simulate(
        self, plan: Plan, overrides: schemas.SimulateIn | None = None, *, bounded: bool = True
    ) -> force.SimulationResult:
        """The plan's simulation, with ``overrides`` merged field by field (not stored)."""
        return self.simulate_params(plan.scan_id, merge(plan.params, overrides), bounded=bounded)

    def simulate_params(
        self, scan_id: str, params: schemas.PlanParams, *, bounded: bool = True
    ) -> force.SimulationResult:
        """The simulation of parameters not (yet) stored as a plan, on a scan (cached;
        blocking: in a compute worker when the cache has a pool)."""
        return self.sims.get(lambda: self.store.index(scan_id), scan_id, params, bounded=bounded)

    async def simulate_params_async(
        self, scan_id: str, params: schemas.PlanParams
    ) -> force.SimulationResult:
        """:meth:`simulate_params` for the event loop (it awaits the compute pool)."""
        return await self.sims.get_async(lambda: self.store.index(scan_id), scan_id, params)

    async def simulation_answer_async(
        self, plan_id: str, overrides: schemas.SimulateIn | None = None
    ) -> str:
        """The ``POST .../simulate`` answer (``SimulationOut`` JSON) of the plan with
        ``overrides`` merged: built in the compute worker with the simulation, or kept with a
        cached one, so the event loop only awaits."""
        scan_id, params = await self.params_of(plan_id)
        params = merge(params, overrides)
        return await self.sims.answer_async(lambda: self.store.index(scan_id), scan_id, params)

    def simulation_out(
        self, plan: Plan, overrides: schemas.SimulateIn | None = None
    ) -> schemas.SimulationOut:
        params = merge(plan.params, overrides)
        result = self.simulate_params(plan.scan_id, params)
        return simulation_out(result, recognition=params.recognition)

    def compute(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` in a compute worker when there is a pool, else here
        (blocking; ComputeBusy when the pool is full)."""
        if self.sims.pool is None:
            return fn(*args, **kwargs)
        return self.sims.pool.run(fn, *args, **kwargs)

    async def points_async(self, scan_id: str, max_points: int) -> bytes:
        """The scan's display subsample as its JSON answer, made in a compute worker on the
        index's files (without a pool, in a thread on the index held here)."""
        await to_thread.run_sync(self.store.scan, scan_id)  # 404 first
        if not (self.store.scans_dir / scan_id / "index.npz").exists():
            raise Conflict(f"scan {scan_id!r} has lost its point cloud cache")
        if self.sims.pool is None:
            index = await to_thread.run_sync(self.store.index, scan_id)
            return await to_thread.run_sync(scan_jobs.points_json, index, max_points)
        files = index_files_of(self.store.scans_dir / scan_id)
        return await self.sims.pool.run_async(scan_jobs.points_json, files, max_points)

    async def compute_async(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
        """:meth:`compute` for the event loop (a thread without a pool)."""
        if self.sims.pool is None:
            return await to_thread.run_sync(functools.partial(fn, *args, **kwargs))
        return await self.sims.pool.run_async(fn, *args, **kwargs)

    def safety(self, plan: Plan, *, bounded: bool = True) -> dict[str, Any]:
        return safety_of(self.simulate(plan, bounded=bounded), plan.params.recognition)

    def require_stop_feasible(self, plan: Plan, *, bounded: bool = True) -> None:
        """Raise :class:`StopNotFeasible` when the plan arms a stop that cannot work."""
        if plan.stop_at is None:
            return
        verdict = self.safety(plan, bounded=bounded)
        if not verdict["stop_feasible"]:
            raise StopNotFeasible(plan.id, verdict["reasons"])

    def stop_refusal(self, row: PlanRow) -> str | None:
        """Why a run of the plan may not open (its armed stop cannot work), or None.

        Blocking (a worker thread of the live path): its simulation is admitted to the
        compute pool past the bound (a robot is not refused because others simulate)."""
        try:
            self.require_stop_feasible(self.of_row(row), bounded=False)
        except StopNotFeasible as exc:
            return str(exc)
        except ComputeFailed as exc:  # refused with the reason, not a broken websocket
            return f"the plan's simulation could not be checked: {exc}"
        return None

    def sweep(
        self, plan: Plan, body: schemas.SweepIn, runner: SweepRunner
    ) -> services_sweep.SweepResult:
        """Candidate paths around the plan, each simulated as the plan is (issue 18.4); blocks."""
        options = simulation_options(plan.params, spacing_mm=self.sims.spacing_mm(plan.scan_id))
        self.store.scan(plan.scan_id)
        return runner.run(
            self.store.scans_dir / plan.scan_id,
            plan.path,
            options=options,
            radius_mm=body.radius_mm,
            cone_deg=body.cone_deg,
            n_candidates=body.n_candidates,
        )

    def recognizer_for(self, plan: Plan) -> recognizer.Recognizer:
        """A fresh recognizer armed with the plan's thresholds (Conflict when it has none).

        Blocking; its simulation is admitted to the compute pool past the bound. A worker
        that dies under it is a Conflict naming the cause (the run does not open)."""
        try:
            result = self.simulate(plan, bounded=False)
        except ComputeFailed as exc:
            raise Conflict(f"the plan's simulation failed: {exc}") from exc
        th, key = result.thresholds, result.key
        if th is None or key.f_peak2 is None:
            missing = ", ".join(
                n for n in ("B1", "B2", "B3", "B4") if n not in result.boundaries.found
            )
            raise Conflict(
                "the plan's simulation has no thresholds to recognise against "
                f"(boundaries not found: {missing or 'none'}); re-plan the path"
            )
        return recognizer.Recognizer(
            th,
            f_peak2_n=key.f_peak2,
            plan_end_mm=result.path.length_mm,
            settings=plan.recognizer_settings,
        )

    def identify(
        self, plan: Plan, curve: Any, *, layer_rule: Any = None, csv: bool = False
    ) -> dict[str, Any]:
        """Fit the material (eq. 4) to a measured curve; the answer's fields, K in K_area.

        ``curve`` is (depth_mm, force_n) arrays, or with ``csv`` the bytes of a force CSV.
        The simulation, the CSV parsing and the fit run in a compute worker (blocking)."""
        result = self.simulate(plan)
        axis = plan.params.recognition.axis_sensor
        return self.compute(
            fit_fields, result, curve, layer_rule=layer_rule, csv_axis=axis if csv else None
        )

    # writing

    def _store(
        self,
        *,
        plan_id: str,
        scan_id: str,
        name: str,
        created_at: datetime,
        params: schemas.PlanParams,
        bone_T_image: list[list[float]] | None = None,
        registration: dict[str, Any] | None = None,
        require_bone: bool = False,
        result: force.SimulationResult | None = None,
    ) -> Plan:
        path_of(params)  # refuses a zero-length or non-finite path before storing
        if result is None:
            result = self.simulate_params(scan_id, params)
        if require_bone and not result.layers:
            raise PathMissesBone(self._miss_message(scan_id, params, result))
        row = PlanRow(
            id=plan_id,
            scan_id=scan_id,
            name=name,
            created_at=created_at,
            params=stored_params(params),
            bone_T_image=bone_T_image,
            registration=registration,
            simulation=summary_of(result, recognition=params.recognition),
        )
        return self.of_row(self.store.add_plan(row))

    def create(self, body: schemas.PlanIn, *, require_bone: bool = False) -> Plan:
        """Store a new plan on its scan, simulated.

        With ``require_bone`` a path along which no bone layer is found is refused
        (:class:`PathMissesBone`) before anything is stored; without it, such a plan is
        stored and its simulation says so (warnings, safety verdict).
        """
        return self._store_new(body, _params_of(body), require_bone=require_bone)

    def _store_new(
        self,
        body: schemas.PlanIn,
        params: schemas.PlanParams,
        *,
        require_bone: bool,
        result: force.SimulationResult | None = None,
    ) -> Plan:
        return self._store(
            plan_id=new_id(),
            scan_id=body.scan_id,
            name=body.name,
            created_at=utcnow(),
            params=params,
            require_bone=require_bone,
            result=result,
        )

    async def create_async(self, body: schemas.PlanIn, *, require_bone: bool = False) -> Plan:
        """:meth:`create` for the event loop: it awaits the simulation (compute pool) and
        stores in a thread."""
        params = _params_of(body)
        path_of(params)
        await to_thread.run_sync(self.store.scan, body.scan_id)  # 404 before simulating
        result = await self.simulate_params_async(body.scan_id, params)
        return await to_thread.run_sync(
            functools.partial(
                self._store_new, body, params, require_bone=require_bone, result=result
            )
        )

    def _miss_message(
        self, scan_id: str, params: schemas.PlanParams, result: force.SimulationResult
    ) -> str:
        scan = self.store.scan(scan_id)
        lo, hi = scan.meta["bounds_mm"]
        said = " ".join(result.warnings)
        return (
            f"the path from entry {_xyz(params.entry_mm)} to target {_xyz(params.target_mm)} mm "
            f"meets no bone of scan {scan.name!r} (its bone lies within {_xyz(lo)} to "
            f"{_xyz(hi)} mm, image frame): check the coordinates; nothing was stored."
            + (f" {said}" if said else "")
        )

    def export(self, plan: Plan) -> schemas.ExportDoc:
        """The versioned plan document (material in K_area)."""
        scan = self.store.scan(plan.scan_id)
        out = plan.out()
        return schemas.ExportDoc(
            version=EXPORT_VERSION,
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
                "patient_T_image": self.store.patient_T_image(scan.id).tolist(),
                "frame_source": scan.frame_source or "assumed",
            },
            path_bone=None
            if plan.bone_T_image is None
            else {"entry_mm": out.entry_bone_mm, "target_mm": out.target_bone_mm, "frame": "bone"},
        )

    def import_(self, doc: schemas.ExportDoc) -> Plan:
        """Store a plan from its exported document; the stored plan (see :meth:`import_doc`)."""
        return self.import_doc(doc)[0]

    def import_doc(self, doc: schemas.ExportDoc) -> tuple[Plan, bool]:
        """Store a plan from its exported document, on any installation holding its scan.

        The scan is found by its checksum (``doc.scan["sha256"]``), whatever its id here
        (:meth:`Store.scan_for_import`; Conflict naming the scan when none holds it). The
        plan keeps its id when that is free. When the id is taken by the same plan (same
        scan, name, parameters, registration) nothing is stored: ``(that plan, False)``; by
        another plan, a copy is stored under a new id. Returns ``(plan, created)``.

        A version-1 document (per-point K) is migrated with the scan's voxel volume and step.
        """
        p = doc.plan
        scan = self.store.scan_for_import(doc.scan, p.scan_id)
        raw = p.model_dump(include=set(schemas.PlanParams.model_fields))
        if doc.version != 1:
            raw["params_version"] = PARAMS_VERSION
        params, _ = params_from_stored(raw, scan)
        existing = self.store.find_plan(p.id)
        if existing is not None:
            same = self.of_row(existing)
            if _same_plan(same, scan.id, p, params):
                return same, False
        if p.bone_T_image is not None:  # issue 17: rigid, bounded, and agreeing with its fiducials
            reg = p.registration or {}
            paired = reg.get("method", "paired-point") == "paired-point"
            registration.check_imported(
                p.bone_T_image,
                image_points=reg.get("image_points") if paired else None,
                bone_points=reg.get("bone_points") if paired else None,
                points_image=np.array([params.entry_mm, params.target_mm]),
            )
        plan = self._store(
            plan_id=p.id if existing is None else new_id(),
            scan_id=scan.id,
            name=p.name,
            created_at=p.created_at if existing is None else utcnow(),
            params=params,
            bone_T_image=p.bone_T_image,
            registration=p.registration,
        )
        return plan, True

    def rename(self, plan: Plan, name: str) -> Plan:
        return self.of_row(self.store.update_plan(plan.id, name=name))

    def delete(self, plan: Plan, *, live_run_ids: Sequence[str] = ()) -> None:
        """Delete the plan with its stored runs; Conflict while one of its runs is live."""
        if live_run_ids:
            raise Conflict(
                f"plan {plan.id!r} has a live run ({', '.join(live_run_ids)}): stop it first"
            )
        self.store.delete_plan(plan.id)


def _same_plan(
    plan: Plan, scan_id: str, doc_plan: schemas.PlanOut, params: schemas.PlanParams
) -> bool:
    """Whether a stored plan is the document's plan: same scan, name, parameters and frame."""
    return (
        plan.scan_id == scan_id
        and plan.name == doc_plan.name
        and plan.params == params
        and plan.bone_T_image == doc_plan.bone_T_image
        and (plan.registration or None) == (doc_plan.registration or None)
    )


__all__ = [
    "Plan",
    "PathMissesBone",
    "Plans",
    "SimulationCache",
    "Simulated",
    "StopNotFeasible",
    "merge",
    "migrate_material",
    "params_from_stored",
    "path_of",
    "recognizer_settings_of",
    "simulation_out",
    "summary_of",
]
