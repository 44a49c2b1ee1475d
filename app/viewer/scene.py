"""The viewer's geometry as pure functions, and the viser scene nodes built from it.

The pure part (``display_subsample``, ``density_colours``, ``segment_pose``, ``layer_pieces``,
``path_markers``) is tested without a browser; ``PlannerScene`` only turns its results into
named viser nodes and keeps their handles.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import viser

from services import labels
from services.force import LAYER_AIR, LAYER_CANCELLOUS, LAYER_CORTICAL1, LAYER_CORTICAL2
from services.geometry import ScrewPath
from services.path import CloudIndex

RGB = tuple[int, int, int]

LAYER_NAMES: dict[int, str] = {code: la.name for code, la in labels.LAYERS.items()}
LAYER_COLOURS: dict[int, RGB] = {code: labels.rgb(la.colour) for code, la in labels.LAYERS.items()}
UNSIMULATED_COLOUR: RGB = (235, 235, 240)
"""The path before it is simulated (or after it moved)."""

STATE_COLOURS: dict[int, RGB] = {code: labels.rgb(la.colour) for code, la in labels.STATES.items()}
STOP_COLOUR: RGB = labels.rgb(labels.STOP_COLOUR)

# Cloud colours by local density: porous (cancellous) red -> dense (cortical) ivory. Every colour
# of the map keeps a contrast ratio of at least 3.5 against the dark background (issue 16: the
# ivory cloud on white had little contrast, and a dark red on the dark background would have none).
_DENSITY_STOPS = np.array([0.0, 0.4, 0.8])
_DENSITY_RGB = np.array([[225, 90, 70], [235, 140, 60], [245, 238, 220]], dtype=np.float64)

BACKGROUND_TOP: RGB = (38, 42, 52)
"""The scene's background at the top of the canvas (a dark blue-grey)..."""
BACKGROUND_BOTTOM: RGB = (14, 15, 20)
"""...running to near black at the bottom."""
RING_COLOUR: RGB = (80, 210, 255)
"""The B1..B4 rings: cyan, apart from the cloud's red-ivory map and the dark background."""
SWITCH_COLOUR: RGB = (255, 150, 0)
MARKER_OPACITY = 0.5
"""Entry and target spheres: the path and rings inside them stay visible."""


def relative_luminance(rgb: np.ndarray) -> np.ndarray:
    """WCAG 2 relative luminance of sRGB colours (uint8 ..., 3), in [0, 1]."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return np.asarray(lin @ np.array([0.2126, 0.7152, 0.0722]), dtype=np.float64)


def contrast_ratio(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """WCAG 2 contrast ratio (1 .. 21) between colours ``a`` and ``b`` (broadcast, ..., 3)."""
    la, lb = relative_luminance(a), relative_luminance(b)
    return np.asarray((np.maximum(la, lb) + 0.05) / (np.minimum(la, lb) + 0.05))


def background_image(height_px: int = 64) -> np.ndarray:
    """The dark vertical gradient set behind the scene, shape (height_px, 2, 3), uint8."""
    t = np.linspace(0.0, 1.0, height_px)[:, None]
    col = (1 - t) * np.asarray(BACKGROUND_TOP, float) + t * np.asarray(BACKGROUND_BOTTOM, float)
    return np.ascontiguousarray(np.repeat(np.round(col)[:, None, :], 2, axis=1), dtype=np.uint8)


@dataclass(frozen=True)
class SceneScale:
    """Sizes of the markers and labels for a scene (issue 16: one 0.5 mm marker is lost in a
    300 mm CT and a 2 mm one hides an 8 mm phantom).

    Everything follows the scan's bounding-box diagonal; the markers never get thinner than
    the drill, so they show around its cylinder.

    Attributes
    ----------
    diagonal_mm : float
        The scan's bounding-box diagonal.
    marker_radius_mm : float
        Entry and target spheres: 0.8 % of the diagonal, at least the drill radius.
    ring_radius_mm : float
        The B1..B4 rings around the path: outside both the drill and the markers.
    label_height_mm : float
        Text height of the path's labels (drawn in scene units, so this is their true size).
    label_gap_mm : float
        Distance from the path's axis to the nearest label (beyond the ring).
    tip_radius_mm : float
        The drill tip's sphere during a run.
    """

    diagonal_mm: float
    marker_radius_mm: float
    ring_radius_mm: float
    label_height_mm: float
    label_gap_mm: float
    tip_radius_mm: float

    #: characters' mean width relative to their height (the viewer's sans-serif font)
    CHAR_WIDTH = 0.62

    def label_width_mm(self, text: str) -> float:
        """About how wide ``text`` is drawn (mm), with a little padding."""
        return (len(text) * self.CHAR_WIDTH + 1.0) * self.label_height_mm


def scene_scale(lo_mm: np.ndarray, hi_mm: np.ndarray, *, drill_radius_mm: float) -> SceneScale:
    """The :class:`SceneScale` of a scan with bounds ``[lo, hi]`` and a drill of that radius."""
    diag = float(np.linalg.norm(np.asarray(hi_mm, float) - np.asarray(lo_mm, float)))
    diag = max(diag, 1e-3)
    r = max(float(drill_radius_mm), 0.0)
    marker = max(0.008 * diag, r)
    ring = max(1.25 * r, 1.05 * marker)
    height = 0.03 * diag
    return SceneScale(
        diagonal_mm=diag,
        marker_radius_mm=marker,
        ring_radius_mm=ring,
        label_height_mm=height,
        label_gap_mm=ring + 0.4 * height,
        tip_radius_mm=max(0.6 * r, 0.7 * marker),
    )


def label_lanes(depths_mm: list[float] | np.ndarray, min_gap_mm: float) -> list[int]:
    """A sideways lane (0, 1, 2, ...) for each label at these depths along the path.

    Labels closer than ``min_gap_mm`` (a label height) along the path would overlap on the
    side view: each label takes the lowest lane no nearer label already holds, so close pairs
    alternate 0, 1, 0, 1 and a tight cluster fans out. Lane 0 sits next to the path.
    """
    d = np.asarray(depths_mm, dtype=np.float64)
    lanes = [0] * d.size
    placed: list[int] = []
    for i in np.argsort(d, kind="stable"):
        taken = {lanes[j] for j in placed if abs(d[j] - d[i]) < min_gap_mm}
        lane = 0
        while lane in taken:
            lane += 1
        lanes[int(i)] = lane
        placed.append(int(i))
    return lanes


@dataclass(frozen=True)
class DisplayCloud:
    """A reproducible subsample of a scan's cloud for display.

    Attributes
    ----------
    points_mm : ndarray, shape (M, 3), float32
    density : ndarray, shape (M,), float32
        Local point density 0..1 of the point's grid cell (``cell_density``): cortical bone
        near 1, cancellous lower.
    rows : ndarray, shape (M,), int64
        Rows of ``CloudIndex.points_mm`` shown.
    n_total : int
        Points in the whole cloud.
    spacing_mm : float
        Typical distance between neighbouring displayed points in dense bone (mm).
    """

    points_mm: np.ndarray
    density: np.ndarray
    rows: np.ndarray
    n_total: int
    spacing_mm: float

    @property
    def n_points(self) -> int:
        return int(self.points_mm.shape[0])


def cell_density(index: CloudIndex) -> np.ndarray:
    """Local density 0..1 of each occupied grid cell, shape (n_cells,).

    A cell's count is averaged over its occupied neighbours (3 x 3 x 3 cells, empty ones left
    out so the outer surface of a cortex stays dense) and divided by the 99th percentile of
    these averages: compact cortical bone comes out near 1, cancellous bone near its BV/TV.
    A cloud with bone fractions counts bone volume (the sum of its points' fractions), not
    points: partial-volume voxels at the trabeculae's edges would make cancellous bone look
    dense.
    """
    keys, starts = index.cell_keys, index.cell_starts
    counts = np.diff(starts).astype(np.float64)
    if index.weights is not None and keys.size:
        counts = np.add.reduceat(index.weights.astype(np.float64), starts[:-1])
    dx, dy, dz = (int(v) for v in index.dims)
    x, y, z = keys % dx, (keys // dx) % dy, keys // (dx * dy)
    total = np.zeros(keys.size)
    occupied = np.zeros(keys.size)
    for ox in (-1, 0, 1):
        for oy in (-1, 0, 1):
            for oz in (-1, 0, 1):
                nx, ny, nz = x + ox, y + oy, z + oz
                ok = (nx >= 0) & (nx < dx) & (ny >= 0) & (ny < dy) & (nz >= 0) & (nz < dz)
                nk = (nz * dy + ny) * dx + nx
                pos = np.minimum(np.searchsorted(keys, nk), keys.size - 1)
                ok &= keys[pos] == nk
                total += np.where(ok, counts[pos], 0.0)
                occupied += ok
    mean = total / np.maximum(occupied, 1.0)
    ref = max(1.0, float(np.percentile(mean, 99)))
    return np.minimum(mean / ref, 1.0)


def display_subsample(index: CloudIndex, max_points: int, *, seed: int = 0) -> DisplayCloud:
    """At most ``max_points`` points of the indexed cloud, with their local density for colour.

    The same ``(index, max_points, seed)`` gives the same points.
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    n = index.n_points
    counts = np.diff(index.cell_starts)
    density = np.repeat(cell_density(index).astype(np.float32), counts)
    rows = (
        np.arange(n, dtype=np.int64)
        if n <= max_points
        else np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))
    )
    # spacing in dense bone: a full cell holds about `full` points of the whole cloud
    full = max(1.0, float(np.percentile(counts, 99)))
    spacing = index.cell_mm / full ** (1 / 3) * (n / rows.size) ** (1 / 3)
    return DisplayCloud(
        points_mm=np.ascontiguousarray(index.points_mm[rows], dtype=np.float32),
        density=density[rows],
        rows=rows,
        n_total=n,
        spacing_mm=float(spacing),
    )


def density_colours(density: np.ndarray) -> np.ndarray:
    """RGB uint8 colours, shape (M, 3), of densities 0..1 (cancellous red, cortical ivory)."""
    d = np.clip(np.asarray(density, dtype=np.float64), 0.0, 1.0)
    rgb = np.column_stack([np.interp(d, _DENSITY_STOPS, _DENSITY_RGB[:, c]) for c in range(3)])
    return np.round(rgb).astype(np.uint8)


def segment_pose(
    a_mm: np.ndarray | tuple[float, float, float], b_mm: np.ndarray | tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose of a viser cylinder (height along its local +z) spanning ``a`` to ``b``.

    Returns
    -------
    position_mm : ndarray, shape (3,)
        The segment's midpoint.
    wxyz : ndarray, shape (4,)
        Unit quaternion turning +z onto ``(b - a) / |b - a|``.
    length_mm : float
    """
    a = np.asarray(a_mm, dtype=np.float64)
    b = np.asarray(b_mm, dtype=np.float64)
    d = b - a
    length = float(np.linalg.norm(d))
    if length < 1e-12:
        return (a + b) / 2, np.array([1.0, 0.0, 0.0, 0.0]), 0.0
    u = d / length
    if u[2] < -1.0 + 1e-12:  # opposite to +z: half a turn about x
        q = np.array([0.0, 1.0, 0.0, 0.0])
    else:
        # half-way quaternion: (1 + z.u, z x u), normalised
        q = np.array([1.0 + u[2], -u[1], u[0], 0.0])
        q /= np.linalg.norm(q)
    return (a + b) / 2, q, length


def rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` (shape (3,)) rotated by the unit quaternion ``wxyz``."""
    w, x, y, z = (float(c) for c in wxyz)
    q = np.array([x, y, z])
    t = 2.0 * np.cross(q, v)
    return np.asarray(v + w * t + np.cross(q, t), dtype=np.float64)


@dataclass(frozen=True)
class PathPiece:
    """A stretch of the path ``[start_mm, end_mm]`` (depth from the entry) in one layer."""

    start_mm: float
    end_mm: float
    layer: int


def layer_pieces(length_mm: float, boundaries: Mapping[str, float | None]) -> list[PathPiece]:
    """The path ``[0, length_mm]`` cut into layers by ``B1..B4`` (spec section 4).

    Follows the tip-layer rule of the simulation: air before B1 and after B4, cortical 1 from
    B1 to B2, cancellous from B2 to B3, cortical 2 from B3 to B4; a missing B2 makes the bone
    after B1 cortical 1 up to B4 (or the end), a missing B3 or B4 extends the layer before it
    to the end. Boundaries outside ``[0, length]`` are clipped; empty pieces are dropped.
    """
    L = float(length_mm)
    b1, b2, b3, b4 = (boundaries.get(n) for n in ("B1", "B2", "B3", "B4"))
    if b1 is None:
        return [PathPiece(0.0, L, LAYER_AIR)]
    end = b4 if b4 is not None else math.inf
    marks: list[tuple[float, int]] = [(-math.inf, LAYER_AIR), (b1, LAYER_CORTICAL1)]
    if b2 is not None:
        marks.append((b2, LAYER_CANCELLOUS))
        if b3 is not None:
            marks.append((b3, LAYER_CORTICAL2))
    marks.append((end, LAYER_AIR))
    pieces: list[PathPiece] = []
    for (s, layer), (e, _) in zip(marks, [*marks[1:], (math.inf, LAYER_AIR)], strict=True):
        s0, e0 = max(s, 0.0), min(e, L)
        if e0 - s0 > 1e-9:
            if pieces and pieces[-1].layer == layer:
                pieces[-1] = PathPiece(pieces[-1].start_mm, e0, layer)
            else:
                pieces.append(PathPiece(s0, e0, layer))
    return pieces


@dataclass(frozen=True)
class Marker:
    """A named depth on the path (``B1``.. or ``P_s2``..) and where it lies (mm)."""

    name: str
    depth_mm: float
    position_mm: tuple[float, float, float]

    @property
    def text(self) -> str:
        return f"{self.name} {self.depth_mm:.2f} mm"


def path_markers(path: ScrewPath, depths_mm: Mapping[str, float | None]) -> list[Marker]:
    """Markers for the named depths that are set (None and non-finite ones are skipped)."""
    out = []
    for name, v in depths_mm.items():
        if v is None or not math.isfinite(v):
            continue
        p = path.point_at(float(v))
        out.append(Marker(name, float(v), (float(p[0]), float(p[1]), float(p[2]))))
    return out


def side_direction(axis: np.ndarray, *, view: np.ndarray | None = None) -> np.ndarray:
    """A unit vector perpendicular to ``axis`` (where labels sit beside the path).

    With ``view`` (the direction the camera looks along) it is also perpendicular to that, so
    labels stay apart on screen.
    """
    a = np.asarray(axis, dtype=np.float64)
    if view is not None:
        s = np.cross(a, np.asarray(view, dtype=np.float64))
        if float(np.linalg.norm(s)) > 1e-6:
            return np.asarray(s / np.linalg.norm(s), dtype=np.float64)
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    s = np.cross(a, ref)
    return np.asarray(s / np.linalg.norm(s), dtype=np.float64)


def section_axis(axis: np.ndarray) -> int:
    """The coordinate axis (0, 1, 2) most perpendicular to the path: the side view's."""
    return int(np.argmin(np.abs(np.asarray(axis, dtype=np.float64))))


def ring_segments(
    centre_mm: np.ndarray | tuple[float, float, float],
    axis: np.ndarray,
    radius_mm: float,
    *,
    n: int = 48,
) -> np.ndarray:
    """A circle around ``axis`` through ``centre`` as line segments, shape (n, 2, 3)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    e1 = side_direction(a)
    e2 = np.cross(a, e1)
    phi = np.linspace(0.0, 2 * math.pi, n + 1)
    pts = np.asarray(centre_mm, dtype=np.float64) + radius_mm * (
        np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    )
    return np.stack([pts[:-1], pts[1:]], axis=1)


def camera_view(
    lo_mm: np.ndarray, hi_mm: np.ndarray, *, view_dir: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera ``(position, look_at, up)`` that shows the box ``[lo, hi]`` whole.

    ``view_dir`` is where the camera looks (default: up +z, from below and aside).
    """
    lo = np.asarray(lo_mm, dtype=np.float64)
    hi = np.asarray(hi_mm, dtype=np.float64)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    d = np.array([0.25, 0.35, 1.0]) if view_dir is None else np.asarray(view_dir, dtype=float)
    d = d / np.linalg.norm(d)
    up = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.8 else np.array([0.0, 1.0, 0.0])
    # 2.2 radii keeps the box inside a 75 degree field of view with some margin
    return centre - d * radius * 2.2, centre, up


#: Patient LPS axes and the anatomical letter of their + and - ends.
_LPS_LETTERS = (("L", "R"), ("P", "A"), ("S", "I"))


def orientation_labels(
    patient_T_image: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray
) -> list[tuple[str, np.ndarray]]:
    """Anatomical letters (R/L/A/P/S/I) at the six faces of the box ``[lo, hi]``.

    The image frame's +x, -x, +y, ... ends each get the letter of the patient direction they
    point to most (``patient_T_image`` columns are the image axes in LPS), as Slicer labels
    its views; an oblique axis gets two letters, the main one first (e.g. ``"LA"``).

    Returns
    -------
    list of (str, ndarray shape (3,))
        Letter and image-frame position (mm), for +x, -x, +y, -y, +z, -z.
    """
    m = np.asarray(patient_T_image, dtype=np.float64)[:3, :3]
    lo, hi = np.asarray(lo_mm, dtype=np.float64), np.asarray(hi_mm, dtype=np.float64)
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1e-3)
    out = []
    for a in range(3):
        d = m[:, a] / np.linalg.norm(m[:, a])
        order = np.argsort(-np.abs(d))
        for sign in (1.0, -1.0):
            letters = [
                _LPS_LETTERS[k][0 if sign * d[k] > 0 else 1]
                for k in order[:2]
                if abs(d[k]) > 0.3 or k == order[0]
            ]
            pos = centre.copy()
            pos[a] += sign * half[a] * 1.15
            out.append(("".join(letters), pos))
    return out


def patient_camera(
    patient_T_image: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera ``(position, look_at, up)`` of Slicer's axial view, in the image frame.

    It looks from the patient's feet towards the head (along +S) with the anterior up, so
    the patient's right is on the screen's left (the radiological convention): for an axial
    CT the image looks as it does in Slicer, whatever the scan's orientation.
    """
    m = np.asarray(patient_T_image, dtype=np.float64)[:3, :3]
    inv = np.linalg.inv(m)
    view = inv @ np.array([0.0, 0.0, 1.0])  # superior
    up = inv @ np.array([0.0, -1.0, 0.0])  # anterior (LPS y points posterior)
    view, up = view / np.linalg.norm(view), up / np.linalg.norm(up)
    lo, hi = np.asarray(lo_mm, dtype=np.float64), np.asarray(hi_mm, dtype=np.float64)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    return centre - view * radius * 2.2, centre, up


def side_view(
    path: ScrewPath, lo_mm: np.ndarray, hi_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Camera ``(position, look_at, up, k)`` looking at the path from the side, along axis k.

    The camera sits on the + side of coordinate ``k`` (where the cut-away hides the cloud),
    looks at the path's midpoint, and has the entry up.
    """
    k = section_axis(path.axis)
    e = np.zeros(3)
    e[k] = 1.0
    mid = (path.entry + path.target) / 2
    size = max(path.length_mm, float(np.max(np.asarray(hi_mm) - np.asarray(lo_mm))))
    up = -(path.axis - path.axis[k] * e)
    up = up / np.linalg.norm(up)
    return mid + e * size * 1.9, mid, up, k


def _v(x: object) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(3)


class PlannerScene:
    """The named viser nodes of the planner: cloud, axes, path pieces, markers, tip.

    Every node lives under ``/planner``; ``nodes`` maps names to handles so tests (and the
    planner) can read what is shown.
    """

    ROOT = "/planner"

    def __init__(self, scene: viser.SceneApi) -> None:
        self.scene = scene
        self.nodes: dict[str, Any] = {}
        self.lo_mm = np.zeros(3)
        self.hi_mm = np.ones(3)
        """The scan's bounds (set by ``show_frame``): what the markers are sized to."""
        self.background: np.ndarray | None = None
        """The background image set by ``show_background`` (None: viser's default white)."""

    def scale(self, drill_radius_mm: float) -> SceneScale:
        """Marker and label sizes for the current scan and a drill of this radius."""
        return scene_scale(self.lo_mm, self.hi_mm, drill_radius_mm=drill_radius_mm)

    def show_background(self) -> None:
        """A dark gradient behind the scene, so the red-to-ivory cloud stands out."""
        self.background = background_image()
        self.scene.set_background_image(self.background, format="png")

    def _put(self, name: str, handle: Any) -> Any:
        self.nodes[name] = handle
        return handle

    def _drop(self, prefix: str) -> None:
        doomed = [n for n in self.nodes if n == prefix or n.startswith(prefix + "/")]
        for name in sorted(doomed, key=len, reverse=True):  # children before their parents
            self.nodes.pop(name).remove()

    # --- the cloud and its frame -----------------------------------------------------------

    def show_cloud(
        self, cloud: DisplayCloud, *, keep: tuple[np.ndarray, np.ndarray] | None = None
    ) -> None:
        """The cloud coloured by density; only the points inside the box ``keep`` if given."""
        self._drop(f"{self.ROOT}/cloud")
        pts, dens = cloud.points_mm, cloud.density
        if keep is not None:
            inside = np.all((pts >= keep[0]) & (pts <= keep[1]), axis=1)
            pts, dens = pts[inside], dens[inside]
        if pts.shape[0] == 0:
            return
        self._put(
            f"{self.ROOT}/cloud",
            self.scene.add_point_cloud(
                f"{self.ROOT}/cloud",
                points=pts,
                colors=density_colours(dens),
                point_size=1.6 * cloud.spacing_mm,
                point_shape="square",
                point_shading="flat",
                precision="float32",
            ),
        )

    def show_frame(self, lo_mm: np.ndarray, hi_mm: np.ndarray) -> None:
        """Axes at the origin with their length in mm, a grid under the box ``[lo, hi]``."""
        self._drop(f"{self.ROOT}/frame")
        self.lo_mm = np.asarray(lo_mm, dtype=np.float64).copy()
        self.hi_mm = np.asarray(hi_mm, dtype=np.float64).copy()
        extent = float(np.max(hi_mm - lo_mm))
        axes_mm = float(10 ** math.floor(math.log10(max(extent, 1e-3))))
        self._put(
            f"{self.ROOT}/frame/axes",
            self.scene.add_frame(
                f"{self.ROOT}/frame/axes",
                axes_length=axes_mm,
                axes_radius=axes_mm / 60,
            ),
        )
        self._put(
            f"{self.ROOT}/frame/axes_label",
            self.scene.add_label(
                f"{self.ROOT}/frame/axes_label",
                f"axes {axes_mm:g} mm (x red, y green, z blue)",
                position=(0.0, 0.0, 0.0),
                anchor="top-right",
            ),
        )
        margin = axes_mm
        w = float(hi_mm[0] - lo_mm[0]) + 2 * margin
        h = float(hi_mm[1] - lo_mm[1]) + 2 * margin
        centre = (lo_mm + hi_mm) / 2
        cell = 10 ** math.floor(math.log10(max(extent / 4, 1e-3)))
        self._put(
            f"{self.ROOT}/frame/grid",
            self.scene.add_grid(
                f"{self.ROOT}/frame/grid",
                width=math.ceil(w / cell) * cell,
                height=math.ceil(h / cell) * cell,
                plane="xy",
                cell_size=cell,
                section_size=cell * 5,
                position=(float(centre[0]), float(centre[1]), float(lo_mm[2]) - margin / 2),
            ),
        )
        self._put(
            f"{self.ROOT}/frame/grid_label",
            self.scene.add_label(
                f"{self.ROOT}/frame/grid_label",
                f"grid {cell:g} mm",
                position=(float(lo_mm[0]) - margin, float(lo_mm[1]) - margin, float(lo_mm[2])),
                anchor="bottom-left",
            ),
        )

    def show_orientation(
        self, patient_T_image: np.ndarray, lo_mm: np.ndarray, hi_mm: np.ndarray, *, assumed: bool
    ) -> None:
        """R/L/A/P/S/I at the box faces; marked as assumed when the file gave no orientation."""
        self._drop(f"{self.ROOT}/orientation")
        for k, (text, pos) in enumerate(orientation_labels(patient_T_image, lo_mm, hi_mm)):
            name = f"{self.ROOT}/orientation/{k}_{text}"
            shown = f"{text}?" if assumed else text
            self._put(
                name, self.scene.add_label(name, shown, position=_v(pos), anchor="center-center")
            )
        if assumed:
            name = f"{self.ROOT}/orientation/assumed"
            note = "patient orientation not in the file: left/right not verified"
            at = _v(np.asarray(hi_mm, dtype=np.float64))
            self._put(name, self.scene.add_label(name, note, position=at, anchor="bottom-left"))

    # --- the planned path --------------------------------------------------------------------

    def show_point(self, which: str, position_mm: np.ndarray | None, *, radius_mm: float) -> None:
        """The entry or target sphere (``which`` is "entry" or "target"); None removes it.

        Half transparent: at the drill's radius or more (``SceneScale.marker_radius_mm``) an
        opaque sphere would hide the path's end and the B1/B4 rings there.
        """
        name = f"{self.ROOT}/{which}"
        self._drop(name)
        if position_mm is None:
            return
        colour = (250, 200, 30) if which == "entry" else (230, 60, 160)
        self._put(
            name,
            self.scene.add_icosphere(
                name,
                radius=radius_mm,
                color=colour,
                opacity=MARKER_OPACITY,
                position=_v(position_mm),
                cast_shadow=False,
                receive_shadow=False,
            ),
        )

    def show_path(
        self,
        path: ScrewPath | None,
        *,
        diameter_mm: float,
        pieces: list[PathPiece] | None,
    ) -> None:
        """The drill's cylinder from entry to target, one piece per layer (or one unsimulated).

        Pieces are translucent so the bone stays visible around the path.
        """
        self._drop(f"{self.ROOT}/path")
        if path is None:
            return
        if pieces is None:
            spans = [(0.0, path.length_mm, UNSIMULATED_COLOUR, "unsimulated")]
        else:
            spans = [
                (
                    p.start_mm,
                    p.end_mm,
                    LAYER_COLOURS[p.layer],
                    LAYER_NAMES[p.layer].replace(" ", ""),
                )
                for p in pieces
            ]
        for i, (s0, s1, colour, label) in enumerate(spans):
            pos, wxyz, length = segment_pose(path.point_at(s0), path.point_at(s1))
            name = f"{self.ROOT}/path/{i}_{label}"
            self._put(
                name,
                self.scene.add_cylinder(
                    name,
                    radius=diameter_mm / 2,
                    height=length,
                    color=colour,
                    opacity=0.6,
                    radial_segments=24,
                    cast_shadow=False,
                    receive_shadow=False,
                    wxyz=wxyz,
                    position=pos,
                ),
            )

    def show_markers(
        self,
        path: ScrewPath | None,
        *,
        diameter_mm: float,
        boundaries: list[Marker],
        switches: list[Marker],
        side: np.ndarray | None = None,
    ) -> None:
        """Rings at ``B1..B4`` and ticks at the predicted switch positions, labelled in mm.

        Boundary labels sit on one side of the path (``side``, a unit vector), switch labels
        on the other, each text running away from the path when ``side`` points to the
        screen's left (as in the planner's side view, where ``side = axis x view``). Sizes
        follow the scene (:meth:`scale`); two labels of a side closer than a label height
        along the path go to different lanes, one a label's width further out (with a leader
        line back to its mark), so they do not overlap.
        """
        self._drop(f"{self.ROOT}/markers")
        if path is None:
            return
        side = side_direction(path.axis) if side is None else np.asarray(side, dtype=np.float64)
        sc = self.scale(diameter_mm / 2)
        for m in boundaries:
            name = f"{self.ROOT}/markers/{m.name}"
            self._put(
                name,
                self.scene.add_line_segments(
                    name,
                    ring_segments(m.position_mm, path.axis, sc.ring_radius_mm),
                    colors=RING_COLOUR,
                    thickness=2.5,
                    thickness_units="screen",
                ),
            )
        for m in switches:
            name = f"{self.ROOT}/markers/{m.name}"
            p = np.asarray(m.position_mm, dtype=np.float64)
            self._put(
                name,
                self.scene.add_line_segments(
                    name,
                    np.stack([p - side * diameter_mm / 2, p - side * sc.ring_radius_mm])[None],
                    colors=SWITCH_COLOUR,
                    thickness=3.0,
                    thickness_units="screen",
                ),
            )
        self._label_column(boundaries, side, sc, anchor="center-right")
        self._label_column(switches, -side, sc, anchor="center-left")

    def _label_column(
        self,
        markers: list[Marker],
        out: np.ndarray,
        sc: SceneScale,
        *,
        anchor: Literal["center-right", "center-left"],
    ) -> None:
        """The markers' labels beside the path towards ``out``, in non-overlapping lanes."""
        lanes = label_lanes([m.depth_mm for m in markers], sc.label_height_mm)
        lane_mm = max((sc.label_width_mm(m.text) for m in markers), default=0.0)
        for m, lane in zip(markers, lanes, strict=True):
            name = f"{self.ROOT}/markers/{m.name}_label"
            p = np.asarray(m.position_mm, dtype=np.float64)
            at = p + out * (sc.label_gap_mm + lane * lane_mm)
            self._put(
                name,
                self.scene.add_label(
                    name,
                    m.text,
                    position=_v(at),
                    anchor=anchor,
                    font_size_mode="scene",
                    font_scene_height=sc.label_height_mm,
                ),
            )
            if lane:
                lead = f"{self.ROOT}/markers/{m.name}_leader"
                self._put(
                    lead,
                    self.scene.add_line_segments(
                        lead,
                        np.stack([p + out * sc.ring_radius_mm, at])[None],
                        colors=(200, 200, 210),
                        thickness=1.0,
                        thickness_units="screen",
                    ),
                )

    # --- the drill during a run --------------------------------------------------------------

    def show_tip(
        self,
        path: ScrewPath | None,
        depth_mm: float | None,
        *,
        diameter_mm: float,
        state: int,
        stopped: bool,
        text: str,
        side: np.ndarray | None = None,
    ) -> None:
        """The drill's tip at ``depth_mm`` along the path, coloured by the recognized state.

        The nodes are moved, not rebuilt, on each call (this runs at the polling rate).
        """
        name = f"{self.ROOT}/tip"
        if path is None or depth_mm is None or not math.isfinite(depth_mm):
            self._drop(name)
            return
        pos = path.point_at(depth_mm)
        colour = STOP_COLOUR if stopped else STATE_COLOURS.get(state, STATE_COLOURS[1])
        tip = self.nodes.get(name)
        if tip is None:
            sc = self.scale(diameter_mm / 2)
            tip = self._put(
                name,
                self.scene.add_icosphere(
                    name,
                    radius=sc.tip_radius_mm,
                    color=colour,
                    position=_v(pos),
                    cast_shadow=False,
                    receive_shadow=False,
                ),
            )
            self._put(
                f"{name}/label",
                self.scene.add_label(
                    f"{name}/label",
                    text,
                    position=_v(
                        (side_direction(path.axis) if side is None else side)
                        * -(sc.tip_radius_mm + 0.4 * sc.label_height_mm)
                    ),
                    anchor="center-left",
                ),
            )
            return
        tip.position = _v(pos)
        if tuple(tip.color) != colour:
            tip.color = colour
        label = self.nodes[f"{name}/label"]
        if label.text != text:
            label.text = text
