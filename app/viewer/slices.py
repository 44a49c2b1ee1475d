"""The scan's image in the 3D viewer: axial, coronal and sagittal slices as textured planes.

``SlicePlanes`` adds a GUI folder ("Image slices": show/hide, one slider per plane, window
preset) and three ``scene.add_image`` nodes under ``/slices``, drawn by
``services.slices`` at the planes' positions, so the point cloud can be read against the
image. ``plane_pose`` (pure) places a slice's pixel grid in the scene: the image's column
axis on ``u``, its rows down ``v``, centred on the slice.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf

from app.store import Conflict, Store
from services import slices

log = logging.getLogger("bonedrill.viewer")

PLANES = ("axial", "coronal", "sagittal")
_AXIS = {"axial": 2, "coronal": 1, "sagittal": 0}


def plane_pose(
    geometry: slices.PlaneGeometry,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``(wxyz, position_mm, width_mm, height_mm)`` of a slice shown with ``add_image``.

    viser draws an image in its node's local x-y plane, centred, columns along +x and row 0 at
    +y; so local x is the slice's ``u``, local y is ``-v`` and local z ``u x -v``.
    """
    u = geometry.u_mm / geometry.pixel_mm
    v = geometry.v_mm / geometry.pixel_mm
    rot = np.stack([u, -v, np.cross(u, -v)], axis=1)
    centre = geometry.to_mm((geometry.width_px - 1) / 2, (geometry.height_px - 1) / 2)
    wxyz = vtf.SO3.from_matrix(rot).wxyz
    return (
        np.asarray(wxyz),
        centre,
        geometry.width_px * geometry.pixel_mm,
        geometry.height_px * geometry.pixel_mm,
    )


class SlicePlanes:
    """Three movable image planes of the chosen scan (hidden for scans without an image)."""

    ROOT = "/slices"

    def __init__(
        self,
        server: viser.ViserServer | viser.ClientHandle,
        store: Store,
        *,
        side_px: int = 256,
    ) -> None:
        self.server = server  # or one browser's client: its own GUI and scene
        self.store = store
        self.side_px = side_px
        self.image: slices.StoredImage | None = None
        self.scan_id: str | None = None
        self.nodes: dict[str, Any] = {}
        self._lock = threading.RLock()
        gui = server.gui
        with gui.add_folder("Image slices", expand_by_default=False):
            self.g_info = gui.add_markdown("No scan.")
            self.g_show = gui.add_checkbox("Show slices", True)
            self.g_preset = gui.add_dropdown("Window", slices.PRESETS, initial_value="bone")
            self.g_pos = {
                p: gui.add_slider(f"{p} ({'xyz'[_AXIS[p]]}, mm)", 0.0, 1.0, 0.01, 0.5)
                for p in PLANES
            }
        self.g_show.on_update(lambda _: self.render())
        self.g_preset.on_update(lambda _: self.render())
        for p, g in self.g_pos.items():
            g.on_update(self._mover(p))

    def _mover(self, plane: str) -> Any:
        def moved(_: Any) -> None:
            self.render(plane)

        return moved

    def set_scan(self, scan_id: str) -> None:
        """Show the scan's slices through its centre (or none, saying why)."""
        with self._lock:
            self.scan_id = scan_id
            try:
                self.image = self.store.image(scan_id)
            except Conflict as exc:
                self.image = None
                self.g_info.content = str(exc)
                self._drop()
                return
            except Exception:  # the planner works on without the image
                log.exception("the image of scan %s could not be read", scan_id)
                self.image = None
                self.g_info.content = "The scan's image could not be read (see the server log)."
                self._drop()
                return
            grid = self.image.grid
            lo, hi = grid.bounds_mm()
            for p, g in self.g_pos.items():
                a = _AXIS[p]
                g.min, g.max = float(lo[a]), float(max(hi[a], lo[a] + 1e-6))
                g.step = float(grid.spacing_mm[a])
                handle: Any = g  # viser's value setter takes more than mypy sees
                handle.value = float((lo[a] + hi[a]) / 2)
            nz, ny, nx = grid.shape
            self.g_info.content = (
                f"{nx} x {ny} x {nz} voxels, {self.image.units}; move a plane with its slider."
            )
            self.render()

    def _drop(self) -> None:
        for h in self.nodes.values():
            h.remove()
        self.nodes.clear()

    def render(self, which: str | None = None) -> None:
        """Draw one plane (or all) at its slider's position."""
        with self._lock:
            if self.image is None or not self.g_show.value:
                self._drop()
                return
            window = slices.window_preset(
                str(self.g_preset.value), units=self.image.units, stats=self.image.stats
            )
            grid0 = self.image.grid
            lo, hi = grid0.bounds_mm()
            extent = hi - lo + np.asarray(grid0.spacing_mm)
            for p in PLANES if which is None else (which,):
                a, b = [i for i in range(3) if i != _AXIS[p]]
                height_px = int(np.clip(round(self.side_px * extent[b] / extent[a]), 16, 1024))
                geom = slices.orthogonal_plane(
                    grid0,
                    p,
                    position_mm=float(self.g_pos[p].value),
                    width_px=self.side_px,
                    height_px=height_px,
                )
                data, grid = self.image.level_for(geom.pixel_mm)
                values = slices.sample_plane(data, grid, geom)
                rgba = np.empty((*values.shape, 4), dtype=np.uint8)
                rgba[..., :3] = slices.apply_window(values, window)[..., None]
                rgba[..., 3] = np.where(np.isnan(values), 0, 255)  # outside the volume: clear
                wxyz, position, width_mm, height_mm = plane_pose(geom)
                self.nodes[p] = self.server.scene.add_image(
                    f"{self.ROOT}/{p}",
                    rgba,
                    width_mm,
                    height_mm,
                    format="png",
                    wxyz=wxyz,
                    position=position,
                    cast_shadow=False,
                    receive_shadow=False,
                )
