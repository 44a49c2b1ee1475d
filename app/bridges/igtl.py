"""OpenIGTLink: the recognized state and the drill tip, published while runs are live.

An OpenIGTLink server (TCP, default port 18944, bound to 127.0.0.1 unless told otherwise)
that 3D Slicer's OpenIGTLinkIF module or any OpenIGTLink client (PLUS, pyigtl) connects to.
For every run that received samples since the last tick it sends, at ``rate_hz``:

- a STRING message, device ``BonedrillState``: the state as compact JSON
  (``{"run_id", "plan_id", "source", "t", "depth_mm", "thrust_N", "state", "state_name",
  "switch_positions", "stop", "reason", "n_samples", "frame"}``, ASCII);
- a TRANSFORM message, device ``BonedrillTip``: the drill tip on the plan's path at the
  recognized depth. Its z axis is the drilling direction ``u`` (entry to target), x and y
  complete a right-handed frame, and the translation is ``E + depth u``.

Frames: when the plan is registered (``bone_T_image``), the tip is in the bone (tracker /
robot) frame, ``"frame": "bone"``; otherwise in the patient frame written as Slicer's RAS: the
image-frame tip is mapped through the scan's ``patient_T_image`` to LPS, then x and y are
negated, so the tip moves along the Line markup exported for the same plan (see
:mod:`services.slicer`). ``"frame"`` is ``"RAS"`` when the scan's file gave its patient
orientation (DICOM, NIfTI) and ``"RAS-assumed"`` when it did not (TIFF, NumPy, clouds,
phantoms: the image frame is taken as LPS, left and right unverified).

The publisher subscribes to the run manager's events (:mod:`app.live.events`): it keeps the
newest state of each run and sends those that changed on its own tick; a registration event
replaces the plan's frame at once (and re-sends its runs in the new frame). Meant for one
drilling at a time: with several live runs, the devices carry the last one published.
Off by default: the app starts it only when a port is configured (see
:func:`start_publisher`). pyigtl packs the messages; it is imported on start.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from services.wrench_sim import orthonormal_frame

if TYPE_CHECKING:
    from app.live import RunEvent, RunManager

__all__ = ["IgtlPublisher", "PlanGeometry", "start_publisher", "tip_matrix"]

log = logging.getLogger("bonedrill.igtl")

STATE_DEVICE = "BonedrillState"
TIP_DEVICE = "BonedrillTip"
_RAS_FROM_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
_MAX_BUFFER = 1 << 20  # bytes queued for a slow client before its messages are skipped


@dataclass(frozen=True)
class PlanGeometry:
    """What the tip transform needs of a plan: its path, its scan's patient_T_image and, when
    registered, bone_T_image."""

    entry_mm: np.ndarray
    axis: np.ndarray
    bone_T_image: np.ndarray | None
    patient_T_image: np.ndarray | None = None
    frame_source: str = "assumed"

    @property
    def frame(self) -> str:
        if self.bone_T_image is not None:
            return "bone"
        return "RAS-assumed" if self.frame_source == "assumed" else "RAS"


def tip_matrix(geom: PlanGeometry, depth_mm: float) -> np.ndarray:
    """The 4x4 tip pose at ``depth_mm`` along the path (z axis = drilling direction).

    Returns
    -------
    ndarray, shape (4, 4)
        In the bone frame when registered, else in patient RAS (``patient_T_image`` then x
        and y negated). Always a proper rigid pose: the z axis is the drilling direction in
        the output frame, even when ``patient_T_image`` mirrors the image (a NIfTI stored
        radiologically).
    """
    tip_image = geom.entry_mm + depth_mm * geom.axis
    if geom.bone_T_image is not None:
        e1, e2, n = orthonormal_frame(geom.axis)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = e1, e2, n
        m[:3, 3] = tip_image
        return geom.bone_T_image @ m
    patient = np.eye(4) if geom.patient_T_image is None else geom.patient_T_image
    to_ras = _RAS_FROM_LPS @ patient
    axis = to_ras[:3, :3] @ geom.axis
    e1, e2, n = orthonormal_frame(axis / np.linalg.norm(axis))
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = e1, e2, n
    m[:3, 3] = to_ras[:3, :3] @ tip_image + to_ras[:3, 3]
    return m


class IgtlPublisher:
    """An OpenIGTLink server publishing the live runs of a :class:`~app.live.RunManager`.

    Parameters
    ----------
    manager : RunManager
        The app's run manager (``app.state.manager``).
    host, port : str, int
        Where to listen; ``port=0`` binds a free port (see :attr:`port` after start).
    rate_hz : float
        Publishing rate (messages per device per second, at most).
    """

    def __init__(
        self,
        manager: RunManager,
        *,
        host: str = "127.0.0.1",
        port: int = 18944,
        rate_hz: float = 30.0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.manager = manager
        self.host = host
        self.port = port
        self.rate_hz = rate_hz
        self.n_published = 0
        self._server: asyncio.Server | None = None
        self._task: asyncio.Task[None] | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self._geometry: dict[str, PlanGeometry] = {}
        self._latest: dict[str, tuple[str, dict[str, Any]]] = {}
        """Run id -> (plan id, newest state message), from the manager's events."""
        self._changed: set[str] = set()
        self._unsubscribe: Any = None

    async def start(self) -> IgtlPublisher:
        import pyigtl  # noqa: F401  (fail at start, not at the first message, when absent)

        self._unsubscribe = self.manager.events.subscribe(self.on_event)
        self._server = await asyncio.start_server(self._on_client, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        self._task = asyncio.create_task(self._loop(), name="bonedrill-igtl")
        log.info("OpenIGTLink server on %s:%d", self.host, self.port)
        return self

    async def stop(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for w in list(self._clients):
            w.close()
        self._clients.clear()
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2)

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        try:
            while await reader.read(65536):  # clients may send; nothing here needs it
                pass
        except (ConnectionError, OSError):
            pass
        finally:
            self._clients.discard(writer)
            writer.close()

    def geometry(self, plan_id: str) -> PlanGeometry:
        """The plan's path and registration (read once per plan and kept)."""
        geom = self._geometry.get(plan_id)
        if geom is None:
            row = self.manager.store.plan(plan_id)
            path = self.manager.plans.of_row(row).path
            bone = None if row.bone_T_image is None else np.asarray(row.bone_T_image, float)
            scan_row = self.manager.store.scan(row.scan_id)
            geom = PlanGeometry(
                path.entry,
                path.axis,
                bone,
                self.manager.store.patient_T_image(row.scan_id),
                scan_row.frame_source or "assumed",
            )
            self._geometry[plan_id] = geom
        return geom

    def on_event(self, ev: RunEvent) -> None:
        """The manager's events (on the event loop): keep the newest state, follow frames."""
        from app.live import RegistrationChanged, SamplesRecognized

        if isinstance(ev, SamplesRecognized):
            self._latest[ev.run_id] = (ev.plan_id, ev.message)
            self._changed.add(ev.run_id)
        elif isinstance(ev, RegistrationChanged):
            geom = self._geometry.get(ev.plan_id)
            if geom is not None:
                bone = None if ev.bone_T_image is None else np.asarray(ev.bone_T_image, float)
                self._geometry[ev.plan_id] = replace(geom, bone_T_image=bone)
            # the tip of the plan's runs, at once in the new frame
            self._changed.update(r for r, (p, _) in self._latest.items() if p == ev.plan_id)

    def messages(self, plan_id: str, state: dict[str, Any]) -> list[Any]:
        """The STRING and TRANSFORM messages of a run's state message (pyigtl messages)."""
        import pyigtl

        geom = self.geometry(plan_id)
        # the watchers' state message, without its trace, plus the frame of the tip
        msg = {k: v for k, v in state.items() if k not in ("trace", "type")}
        msg["frame"] = geom.frame
        for k, v in msg.items():
            if isinstance(v, float) and not math.isfinite(v):
                msg[k] = None
        out = [
            pyigtl.StringMessage(
                json.dumps(msg, separators=(",", ":"), allow_nan=False, default=float),
                device_name=STATE_DEVICE,
            )
        ]
        depth = msg.get("depth_mm")
        if isinstance(depth, int | float):
            out.append(
                pyigtl.TransformMessage(tip_matrix(geom, float(depth)), device_name=TIP_DEVICE)
            )
        return out

    def publish(self) -> int:
        """Send the runs that changed since the last call; the number of runs sent."""
        sent = 0
        changed, self._changed = self._changed, set()
        for run_id in sorted(changed, key=lambda r: self._latest[r][1].get("t") or 0.0):
            plan_id, state = self._latest[run_id]
            if state.get("t") is None:
                continue
            try:
                packed = b"".join(m.pack() for m in self.messages(plan_id, state))
            except Exception:  # a plan that vanished, a value pyigtl cannot pack
                log.exception("OpenIGTLink: run %s could not be packed", run_id)
                continue
            for w in list(self._clients):
                if w.transport.get_write_buffer_size() > _MAX_BUFFER:
                    continue  # a slow client loses messages, never slows the app
                try:
                    w.write(packed)
                except (ConnectionError, OSError, RuntimeError):
                    self._clients.discard(w)
            sent += 1
        self.n_published += sent
        if len(self._latest) > 256:  # ended runs: keep the newest few
            for r in list(self._latest)[: len(self._latest) - 256]:
                del self._latest[r]
        return sent

    async def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        while True:
            await asyncio.sleep(period)
            if self._clients:
                self.publish()


async def start_publisher(
    manager: RunManager, *, host: str = "127.0.0.1", port: int = 18944, rate_hz: float = 30.0
) -> IgtlPublisher:
    """Start an :class:`IgtlPublisher` in the running event loop (call from the lifespan).

    Example, in ``create_app``'s lifespan, with settings ``igtl_port`` (0 = off) and
    ``igtl_host``::

        igtl = None
        if settings.igtl_port:
            from app.bridges.igtl import start_publisher
            igtl = await start_publisher(manager, host=settings.igtl_host,
                                         port=settings.igtl_port)
        ...
        finally:
            if igtl is not None:
                await igtl.stop()
    """
    return await IgtlPublisher(manager, host=host, port=port, rate_hz=rate_hz).start()
