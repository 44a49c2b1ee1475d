"""The 3D planner: its pure geometry, and a real viser server driven without a browser."""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app import schemas
from app.compute import ComputeBusy
from app.config import Settings
from app.main import create_app
from app.plans import run_simulation as simulate_plan
from app.viewer import ViewerHandle
from app.viewer.planner import PRESET_CUSTOM, Session, png_to_array
from app.viewer.scene import (
    LAYER_COLOURS,
    RING_COLOUR,
    STOP_COLOUR,
    SWITCH_COLOUR,
    UNSIMULATED_COLOUR,
    Marker,
    PathPiece,
    PlannerScene,
    camera_view,
    contrast_ratio,
    density_colours,
    display_subsample,
    label_lanes,
    layer_pieces,
    path_markers,
    ring_segments,
    rotate,
    scene_scale,
    segment_pose,
    side_view,
)
from services.force import LAYER_AIR, LAYER_CANCELLOUS, LAYER_CORTICAL1, LAYER_CORTICAL2
from services.geometry import ScrewPath
from services.path import CloudIndex
from tests.app.conftest import AUTH, TOKEN, wait_until
from tests.conftest import shared_data

Z = np.array([0.0, 0.0, 1.0])


# --- pure geometry ---------------------------------------------------------------------------


def test_segment_pose_turns_the_cylinder_onto_the_segment():
    rng = np.random.default_rng(0)
    dirs = [Z, -Z, np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), *rng.normal(size=(30, 3))]
    for d in dirs:
        a = rng.uniform(-5, 5, 3)
        b = a + d * rng.uniform(0.5, 20)
        pos, wxyz, length = segment_pose(a, b)
        np.testing.assert_allclose(np.linalg.norm(wxyz), 1.0, atol=1e-12)
        np.testing.assert_allclose(rotate(wxyz, Z), (b - a) / np.linalg.norm(b - a), atol=1e-9)
        np.testing.assert_allclose(pos, (a + b) / 2, atol=1e-12)
        assert length == pytest.approx(np.linalg.norm(b - a), rel=1e-12)


def test_layer_pieces_agree_with_the_simulated_tip_layers(default_phantom, default_index):
    params = schemas.PlanParams(
        entry_mm=list(default_phantom.default_path().entry_mm),
        target_mm=list(default_phantom.default_path().target_mm),
    )
    result = simulate_plan(default_index, params)
    L = result.path.length_mm
    pieces = layer_pieces(L, result.boundaries.as_dict())
    assert [p.layer for p in pieces] == [
        LAYER_AIR,
        LAYER_CORTICAL1,
        LAYER_CANCELLOUS,
        LAYER_CORTICAL2,
        LAYER_AIR,
    ]
    assert pieces[0].start_mm == 0.0
    assert pieces[-1].end_mm == pytest.approx(L)
    for p, q in zip(pieces, pieces[1:], strict=False):
        assert p.end_mm == q.start_mm  # contiguous
    bounds = np.array([v for v in result.boundaries.as_dict().values() if v is not None])
    for x, layer in zip(result.depth_mm, result.tip_layer, strict=True):
        if not 0 <= x <= L or np.min(np.abs(bounds - x)) < 1e-9:
            continue
        piece = next(p for p in pieces if p.start_mm <= x <= p.end_mm)
        assert piece.layer == layer, f"depth {x:.3f} mm"


@pytest.mark.parametrize(
    ("bounds", "want"),
    [
        ({"B1": None, "B2": None, "B3": None, "B4": None}, [(0, 10, LAYER_AIR)]),
        (
            {"B1": -0.5, "B2": 2.0, "B3": 6.0, "B4": 8.0},
            [(0, 2, 1), (2, 6, 2), (6, 8, 3), (8, 10, 0)],
        ),
        ({"B1": 1.0, "B2": None, "B3": None, "B4": 4.0}, [(0, 1, 0), (1, 4, 1), (4, 10, 0)]),
        ({"B1": 1.0, "B2": 3.0, "B3": None, "B4": None}, [(0, 1, 0), (1, 3, 1), (3, 10, 2)]),
        (
            {"B1": 1.0, "B2": 3.0, "B3": 7.0, "B4": 12.0},
            [(0, 1, 0), (1, 3, 1), (3, 7, 2), (7, 10, 3)],
        ),
    ],
)
def test_layer_pieces_with_boundaries_missing_or_outside(bounds, want):
    assert layer_pieces(10.0, bounds) == [PathPiece(float(a), float(b), c) for a, b, c in want]


def test_path_markers_sit_on_the_path_and_skip_missing_depths():
    path = ScrewPath((1.0, 2.0, 0.0), (1.0, 2.0, 10.0))
    ms = path_markers(path, {"B1": 1.5, "B2": None, "P_s3": float("nan"), "B4": 9.25})
    assert [m.name for m in ms] == ["B1", "B4"]
    np.testing.assert_allclose(ms[1].position_mm, (1.0, 2.0, 9.25))
    assert ms[0].text == "B1 1.50 mm"


def test_display_subsample_keeps_the_budget_and_tells_cortical_from_cancellous(default_index):
    a = display_subsample(default_index, 200_000, seed=0)
    b = display_subsample(default_index, 200_000, seed=0)
    assert a.n_points == 200_000
    assert a.n_total == default_index.n_points
    np.testing.assert_array_equal(a.rows, b.rows)
    assert np.all(np.diff(a.rows) > 0)
    np.testing.assert_array_equal(a.points_mm, default_index.points_mm[a.rows])
    assert a.points_mm.dtype == np.float32
    assert a.density.min() >= 0.0
    assert a.density.max() <= 1.0
    z = a.points_mm[:, 2]  # default phantom: cortex z 1.5..3.0, cancellous 3.0..7.0
    cortical = np.median(a.density[(z > 1.6) & (z < 2.9)])
    cancellous = np.median(a.density[(z > 3.5) & (z < 6.5)])
    assert cortical > 0.7
    assert cancellous < 0.4
    # 200 k of 2 M points: about 0.05 mm voxels * 10^(1/3)
    assert a.spacing_mm == pytest.approx(
        0.05 * (default_index.n_points / 200_000) ** (1 / 3), rel=0.1
    )
    small = display_subsample(default_index, 10**9)
    assert small.n_points == default_index.n_points


def test_density_colours_run_from_red_to_ivory():
    c = density_colours(np.array([0.0, 0.4, 0.8, 1.0, 2.0]))
    assert c.dtype == np.uint8
    assert c[0, 0] > 1.5 * max(c[0, 1], c[0, 2])  # red
    np.testing.assert_array_equal(c[2], (245, 238, 220))  # ivory
    np.testing.assert_array_equal(c[3], c[4])  # clipped
    assert c[0].sum() < c[1].sum() < c[2].sum()


def test_ring_segments_circle_the_axis():
    axis = np.array([1.0, 2.0, 2.0]) / 3
    seg = ring_segments((1.0, 1.0, 1.0), axis, 2.0, n=36)
    assert seg.shape == (36, 2, 3)
    d = seg.reshape(-1, 3) - 1.0
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 2.0, atol=1e-12)
    np.testing.assert_allclose(d @ axis, 0.0, atol=1e-12)
    np.testing.assert_allclose(seg[1:, 0], seg[:-1, 1])  # closed chain


def test_cameras_look_at_the_box_and_the_path():
    lo, hi = np.zeros(3), np.array([8.0, 8.0, 7.0])
    pos, look, up = camera_view(lo, hi)
    np.testing.assert_allclose(look, (4, 4, 3.5))
    assert np.linalg.norm(pos - look) > np.linalg.norm(hi - lo) / 2  # outside the box
    path = ScrewPath((4.0, 4.0, 0.0), (4.5, 4.0, 9.0))
    pos, look, up, k = side_view(path, lo, hi)
    assert k == 1  # the path runs in x-z: seen along y
    np.testing.assert_allclose(look, (4.25, 4.0, 4.5))
    view = (look - pos) / np.linalg.norm(look - pos)
    assert abs(view @ path.axis) < 1e-9
    assert up @ path.axis < -0.99  # the entry on top


# --- issue 16: sizes, labels and colours that read at any scale -------------------------------

PHANTOM_LO, PHANTOM_HI = np.zeros(3), np.array([8.0, 8.0, 7.0])  # the demo phantom's size


def _clinical_ct_box() -> tuple[np.ndarray, np.ndarray]:
    """The image extent of the shared clinical CT (from its DICOM headers), mm."""
    import pydicom

    files = sorted(shared_data("bonelab_clinicalCT_lowerleg").iterdir())
    ds = [pydicom.dcmread(f, force=True, stop_before_pixels=True) for f in files]
    z = [float(d.ImagePositionPatient[2]) for d in ds]
    dy, dx = (float(v) for v in ds[0].PixelSpacing)
    ext = np.array([dx * int(ds[0].Columns), dy * int(ds[0].Rows), max(z) - min(z)])
    return np.zeros(3), ext


class _Handle:
    def __init__(self, kind: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        self.kind, self.args, self.kw = kind, args, kwargs

    def remove(self) -> None:
        pass


class _RecordingScene:
    """Stands in for ``viser.SceneApi``: keeps every call's arguments."""

    def __init__(self) -> None:
        self.background: np.ndarray | None = None

    def set_background_image(self, image: np.ndarray, **_: Any) -> None:
        self.background = image

    def __getattr__(self, kind: str) -> Callable[..., _Handle]:
        return lambda *args, **kwargs: _Handle(kind, args, kwargs)


def _scene_on(lo: np.ndarray, hi: np.ndarray) -> PlannerScene:
    sc = PlannerScene(_RecordingScene())  # type: ignore[arg-type]
    sc.show_frame(lo, hi)
    return sc


def test_markers_and_labels_scale_with_the_scene():
    ct_lo, ct_hi = _clinical_ct_box()
    ct_diag = float(np.linalg.norm(ct_hi - ct_lo))
    assert ct_diag > 400  # 430 x 430 x 135 mm: the scene the issue found a 0.5 mm marker in
    ph_diag = float(np.linalg.norm(PHANTOM_HI - PHANTOM_LO))
    drill_r = 1.5  # the default 3 mm drill
    ct = _scene_on(ct_lo, ct_hi).scale(drill_r)
    ph = _scene_on(PHANTOM_LO, PHANTOM_HI).scale(drill_r)
    # the CT's markers follow its size, and stay visible: about 1/125 of the scene
    assert ct.marker_radius_mm == pytest.approx(0.008 * ct_diag, rel=1e-9)
    assert ct.marker_radius_mm > 3.0
    # the phantom's are no smaller than the drill, and no larger either (not "huge")
    assert ph.marker_radius_mm == pytest.approx(drill_r)
    assert ph.marker_radius_mm / ph_diag < 0.15
    # a thin drill on the phantom: the markers shrink with it, to the drill's radius
    thin = scene_scale(PHANTOM_LO, PHANTOM_HI, drill_radius_mm=0.4)
    assert thin.marker_radius_mm == pytest.approx(0.4)
    # labels are the same fraction of each scene, so they read alike on both
    assert ct.label_height_mm / ph.label_height_mm == pytest.approx(ct_diag / ph_diag, rel=1e-9)
    for s in (ct, ph, thin):
        assert s.ring_radius_mm >= max(s.marker_radius_mm, 1.25 * 0.4) - 1e-12
        assert s.label_gap_mm > s.ring_radius_mm


def _drawn(
    scene: PlannerScene,
    path: ScrewPath,
    d_mm: float,
    boundaries: list[Marker],
    switches: list[Marker],
) -> dict[str, Any]:
    side = np.array([1.0, 0.0, 0.0])
    scene.show_markers(path, diameter_mm=d_mm, boundaries=boundaries, switches=switches, side=side)
    return {n.rsplit("/", 1)[1]: h for n, h in scene.nodes.items()}


def test_label_lanes_alternate_only_where_labels_would_overlap():
    assert label_lanes([1.0, 1.1, 3.0, 3.05, 3.1, 5.0], 0.3) == [0, 1, 0, 1, 2, 0]
    assert label_lanes([3.1, 1.0, 3.0], 0.3) == [1, 0, 0]  # by depth, not by order given
    assert label_lanes([1.0, 1.3, 1.6], 0.3) == [0, 0, 0]  # exactly a label height apart
    assert label_lanes([], 1.0) == []


@pytest.mark.parametrize("box", ["phantom", "clinical_ct"])
def test_path_labels_do_not_overlap_and_are_sized_to_the_scene(box):
    lo, hi = (PHANTOM_LO, PHANTOM_HI) if box == "phantom" else _clinical_ct_box()
    scene = _scene_on(lo, hi)
    sc = scene.scale(1.5)
    h = sc.label_height_mm
    length = float(np.linalg.norm(hi - lo)) / 3
    path = ScrewPath((1.0, 2.0, 0.0), (1.0, 2.0, length))
    # B1/B2 and B3/B4 closer than a label height (thin cortices); P_s2..P_s5 bunched too
    bd = {"B1": 0.2 * length, "B2": 0.2 * length + 0.4 * h, "B3": 0.7 * length}
    bd["B4"] = bd["B3"] + 0.1 * h
    sw = {"P_s2": bd["B1"] + 0.2 * h, "P_s3": bd["B2"] + 0.5 * h, "P_s4": 0.5 * length}
    sw["P_s5"] = bd["B4"]
    nodes = _drawn(scene, path, 3.0, path_markers(path, bd), path_markers(path, sw))
    for group, sign in ((bd, 1.0), (sw, -1.0)):
        boxes = []
        for name in group:
            lab = nodes[f"{name}_label"]
            assert lab.kw["font_size_mode"] == "scene"
            assert lab.kw["font_scene_height"] == pytest.approx(h)
            pos = np.asarray(lab.kw["position"])
            out = sign * (pos[0] - 1.0)  # sideways distance from the path's axis
            assert out >= sc.label_gap_mm - 1e-9  # beyond the rings
            w = sc.label_width_mm(lab.args[1])
            boxes.append((pos[2] - h / 2, pos[2] + h / 2, out, out + w))
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                along = min(a[1], b[1]) - max(a[0], b[0])
                across = min(a[3], b[3]) - max(a[2], b[2])
                assert along <= 1e-9 or across <= 1e-9, (a, b)
    # labels far apart stay next to the path; a pushed-out one gets a leader line
    assert nodes["B3_label"].kw["position"][0] == pytest.approx(1.0 + sc.label_gap_mm)
    assert (
        nodes["B4_label"].kw["position"][0]
        > 1.0 + sc.label_gap_mm + sc.label_width_mm("B4 0.00 mm") * 0.9
    )
    assert "B4_leader" in nodes
    assert "B3_leader" not in nodes
    ring = np.asarray(nodes["B1"].args[1]).reshape(-1, 3)
    radii = np.linalg.norm(ring[:, :2] - (1.0, 2.0), axis=1)
    np.testing.assert_allclose(radii, sc.ring_radius_mm, rtol=1e-9)
    assert nodes["B1"].kw["colors"] == RING_COLOUR
    assert nodes["P_s4"].kw["colors"] == SWITCH_COLOUR


def test_background_is_dark_and_the_cloud_colours_stand_out_on_it():
    fake = _RecordingScene()
    PlannerScene(fake).show_background()  # type: ignore[arg-type]
    bg = fake.background
    assert bg is not None
    assert bg.dtype == np.uint8
    assert bg.ndim == 3
    assert bg.shape[2] == 3
    assert bg.max() < 70  # dark
    colours = density_colours(np.linspace(0.0, 1.0, 101))
    pixels = bg.reshape(-1, 3)
    # WCAG's 3:1 for graphics, with a margin, against every background pixel
    assert contrast_ratio(colours[:, None, :], pixels[None, :, :]).min() > 3.5
    assert contrast_ratio(np.asarray(RING_COLOUR), pixels).min() > 3.5
    assert contrast_ratio(np.asarray(SWITCH_COLOUR), pixels).min() > 3.5
    # on white the ivory of dense bone had none to speak of (issue 16)
    assert contrast_ratio(colours[-1], np.array([255, 255, 255])) < 1.3


def test_png_to_array():
    from app.plots import force_plot

    params = schemas.PlanParams(entry_mm=[0, 0, -1], target_mm=[0, 0, 3])
    pts = np.random.default_rng(0).uniform(-1, 1, (20_000, 3)).astype(np.float32)
    from services.scan import PointCloud

    result = simulate_plan(CloudIndex(PointCloud(pts)), params)
    img = png_to_array(force_plot(result, fmt="png"))
    assert img.dtype == np.uint8
    assert img.ndim == 3
    assert img.shape[2] == 3
    assert img.shape[0] > 100


# --- a real viser server, driven through the planner ------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def app_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(
        data_dir=tmp_path_factory.mktemp("viewer-data"),
        token=TOKEN,
        demo=False,
        viser_port=_free_port(),
        max_upload_mb=20,
    )
    app = create_app(settings)
    app.state.viewer_max_points = 300_000
    with TestClient(app) as c:
        c.headers.update(AUTH)
        yield c


@pytest.fixture(scope="module")
def viewer(app_client: TestClient) -> ViewerHandle:
    return app_client.app.state.viewer  # type: ignore[attr-defined, no-any-return]


@pytest.fixture(scope="module")
def session(viewer: ViewerHandle) -> Session:
    """A session drawn on the server (every browser), opened before any scan exists."""
    s = viewer.planner.open_session(viewer.server)
    assert s.scan_id is None  # no scan yet: nothing to show
    assert "Upload a scan" in s.g_status.content
    return s


@pytest.fixture(scope="module")
def scan(app_client: TestClient, session: Session) -> dict[str, Any]:
    r = app_client.post("/api/scans/phantom", json={"seed": 2, "lateral_mm": 6.0})
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture
def planner(session: Session, scan: dict[str, Any]) -> Session:
    """The session on the phantom, nothing picked, nothing cut away."""
    pl = session
    wait_until(lambda: scan["id"] in pl._scan_labels.values(), 20.0)  # the poller lists new scans
    if pl.scan_id != scan["id"]:
        pl.select_scan(scan["id"])
    pl.set_cut(None)
    pl.reset()
    return pl


def _pick_through(pl: Session, scan: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Entry clicked on the near cortex from below, target on the far one from above."""
    (x0, y0, z0), (x1, y1, z1) = scan["bounds_mm"]
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    first = pl.pick((cx - 0.3, cy, z0 - 40.0), (0.0, 0.0, 1.0))
    second = pl.pick((cx + 0.4, cy + 0.2, z1 + 40.0), (0.0, 0.0, -1.0))
    assert first is not None
    assert second is not None
    return np.asarray(first.point_mm), np.asarray(second.point_mm)


def test_viewer_serves_on_the_configured_port(app_client, viewer):
    assert viewer.server.get_port() == app_client.app.state.settings.viser_port
    assert viewer.url.startswith("http://127.0.0.1:")
    with socket.create_connection(("127.0.0.1", viewer.server.get_port()), timeout=2):
        pass


def test_scene_shows_the_cloud_axes_and_grid(planner, scan):
    nodes = planner.scene.nodes
    cloud = nodes["/planner/cloud"]
    assert cloud.points.shape == (min(300_000, scan["n_points"]), 3)
    assert cloud.points.dtype == np.float32
    assert cloud.precision == "float32"
    assert cloud.colors.shape == cloud.points.shape
    for name in ("/planner/frame/axes", "/planner/frame/grid", "/planner/frame/axes_label"):
        assert name in nodes
    assert "1 mm" in nodes["/planner/frame/axes_label"].text
    # the handles are the server's scene nodes
    assert set(nodes) <= set(planner.server.scene._handle_from_node_name)


def test_clicks_pick_entry_then_target_on_the_near_surfaces(planner, scan):
    entry, target = _pick_through(planner, scan)
    (_, _, z0), (_, _, z1) = scan["bounds_mm"]
    assert entry[2] == pytest.approx(z0, abs=0.06)
    assert target[2] == pytest.approx(z1, abs=0.06)
    np.testing.assert_allclose(planner.scene.nodes["/planner/entry"].position, entry)
    lo, hi = (np.asarray(b) for b in scan["bounds_mm"])
    want_r = max(0.008 * float(np.linalg.norm(hi - lo)), 1.5)  # the 3 mm drill's radius
    assert planner.scene.nodes["/planner/entry"].radius == pytest.approx(want_r)
    assert planner.scene.nodes["/planner/entry"].opacity == pytest.approx(0.5)  # path shows
    assert planner.scene.background is not None  # the dark background is set on the session
    np.testing.assert_allclose(planner.scene.nodes["/planner/target"].position, target)
    np.testing.assert_allclose(planner.g_entry.value, entry, atol=1e-4)
    assert set(planner._gizmos) == {"entry", "target"}
    assert planner.pick((0.0, 0.0, -40.0), (0.0, 0.0, 1.0)) is None  # a third click does nothing
    np.testing.assert_array_equal(planner.entry, entry)
    path = planner.scene.nodes["/planner/path/0_unsimulated"]
    assert path.height == pytest.approx(np.linalg.norm(target - entry))
    assert tuple(path.color) == UNSIMULATED_COLOUR


def test_a_click_beside_the_bone_picks_nothing(planner, scan):
    (x0, y0, z0), _ = scan["bounds_mm"]
    assert planner.pick((x0 - 5.0, y0 - 5.0, z0 - 40.0), (0.0, 0.0, 1.0)) is None
    assert planner.entry is None
    assert "No bone under the cursor" in planner.g_status.content


def test_display_budget_can_be_changed(planner, scan):
    planner.max_points = 50_000
    try:
        planner._subsample()
        planner._show_cloud()
        assert planner.scene.nodes["/planner/cloud"].points.shape == (50_000, 3)
        assert planner.pick_radius_mm == pytest.approx(1.6 * planner.cloud.spacing_mm)
    finally:
        planner.max_points = 300_000
        planner._subsample()
        planner._show_cloud()


def test_cut_away_hides_points_and_they_cannot_be_picked(planner, scan):
    (x0, y0, z0), (x1, y1, z1) = scan["bounds_mm"]
    planner.set_cut("z", 5.0)
    assert planner.scene.nodes["/planner/cloud"].points[:, 2].max() <= 5.0
    hit = planner.pick(((x0 + x1) / 2, (y0 + y1) / 2, z1 + 40.0), (0.0, 0.0, -1.0))
    assert hit is not None
    assert 3.0 < hit.point_mm[2] <= 5.0  # inside the cancellous bone, not on the hidden cortex


def test_simulate_stores_a_plan_of_the_api_and_draws_the_layers(planner, scan, app_client):
    entry, target = _pick_through(planner, scan)
    _assign_value(planner.g_name, "viewer e2e-less plan")
    plan_id = planner.simulate()
    plans = app_client.get("/api/plans", params={"scan_id": scan["id"]}).json()
    stored = next(p for p in plans if p["id"] == plan_id)
    assert stored["name"] == "viewer e2e-less plan"
    np.testing.assert_allclose(stored["entry_mm"], entry)
    np.testing.assert_allclose(stored["target_mm"], target)
    assert stored["simulation_summary"]["boundaries_mm"]["B4"] is not None
    assert planner.simulate() == plan_id  # nothing changed: the same plan
    assert len(app_client.get("/api/plans").json()) == len(plans)

    path = ScrewPath(tuple(entry), tuple(target))
    pieces = {n: h for n, h in planner.scene.nodes.items() if n.startswith("/planner/path/")}
    layers = [n.rsplit("_", 1)[1] for n in sorted(pieces)]
    assert [n for n in layers if n != "air"] == ["cortical1", "cancellous", "cortical2"]
    assert sum(h.height for h in pieces.values()) == pytest.approx(path.length_mm, abs=1e-9)
    sim = app_client.post(f"/api/plans/{plan_id}/simulate").json()
    b = sim["boundaries_mm"]
    for name, h in pieces.items():
        np.testing.assert_allclose(rotate(h.wxyz, Z), path.axis, atol=1e-9)
        off = np.asarray(h.position) - path.entry
        np.testing.assert_allclose(off - (off @ path.axis) * path.axis, 0.0, atol=1e-9)
        assert h.radius == pytest.approx(1.5)  # the default 3 mm drill
        if name.endswith("_cancellous"):
            assert h.height == pytest.approx(b["B3"] - b["B2"], abs=1e-9)
            assert off @ path.axis == pytest.approx((b["B2"] + b["B3"]) / 2, abs=1e-9)
            assert tuple(h.color) == LAYER_COLOURS[LAYER_CANCELLOUS]
    for name in ("B1", "B2", "B3", "B4"):
        ring = planner.scene.nodes[f"/planner/markers/{name}"]
        centre = np.asarray(ring.points).reshape(-1, 3).mean(axis=0)
        np.testing.assert_allclose(centre, path.point_at(b[name]), atol=1e-4)
        assert planner.scene.nodes[f"/planner/markers/{name}_label"].text == (
            f"{name} {b[name]:.2f} mm"
        )
    for name, v in sim["predicted_switch_mm"].items():
        if v is not None:
            assert f"{v:.2f} mm" in planner.scene.nodes[f"/planner/markers/{name}_label"].text
    assert f"{sim['key_parameters']['f_peak1']:.2f} N" in planner.g_result.content
    assert planner.g_plot.visible
    assert planner.g_plot.image.shape[2] == 3
    assert f"/#/plans/{plan_id}" in planner.g_links.content
    assert f"/api/plans/{plan_id}/export" in planner.g_links.content
    # the side view cuts the cloud along the path's centre plane
    assert planner.g_cut_axis.value != "nothing"


def test_moving_a_point_redraws_the_path_unsimulated_and_a_new_plan_follows(planner, scan):
    entry, target = _pick_through(planner, scan)
    first = planner.simulate()
    planner.set_entry(entry + np.array([0.2, -0.1, 0.0]))  # as the gizmo or the fields do
    pieces = [n for n in planner.scene.nodes if n.startswith("/planner/path/")]
    assert pieces == ["/planner/path/0_unsimulated"]
    assert not any(n.startswith("/planner/markers/") for n in planner.scene.nodes)
    np.testing.assert_allclose(planner.g_entry.value, entry + [0.2, -0.1, 0.0], atol=1e-4)
    _assign_value(planner.g_diameter, 2.5)
    second = planner.simulate()
    assert second != first
    assert planner.store.plan(second).params["drill"]["diameter_mm"] == 2.5
    pieces = [h for n, h in planner.scene.nodes.items() if n.startswith("/planner/path/")]
    assert len(pieces) >= 3
    assert all(h.radius == pytest.approx(1.25) for h in pieces)
    _assign_value(planner.g_diameter, 3.0)


def test_bad_parameters_are_reported_in_the_panel(planner, scan):
    _pick_through(planner, scan)
    _assign_value(planner.g_k1, 1.5)  # the browser's field stops at 0.99; the API at < 1
    try:
        planner._guarded(lambda _: planner.simulate())(None)
        assert "Invalid parameters" in planner.g_status.content
        assert "recognition.k1" in planner.g_status.content
        assert planner.plan_id is None
    finally:
        _assign_value(planner.g_k1, 0.5)


def test_load_plan_and_material_preset(planner, scan, app_client):
    path = scan["ground_truth"]["default_path"]
    r = app_client.post(
        "/api/plans",
        json={
            "scan_id": scan["id"],
            "name": "api plan",
            "entry_mm": path["entry_mm"],
            "target_mm": path["target_mm"],
            "drill": {"diameter_mm": 2.0},
            "material": {"K_s": 1.2},
            "recognition": {"k1": 0.6, "stop_at": 5},
        },
    )
    assert r.status_code == 201, r.text
    planner.refresh_lists()
    planner.load_plan(r.json()["id"])
    assert planner.plan_id == r.json()["id"]
    np.testing.assert_allclose(planner.entry, path["entry_mm"])
    assert planner.g_diameter.value == 2.0
    assert planner.g_k1.value == 0.6
    assert planner.g_stop.value.startswith("5")
    assert planner.g_preset.value == PRESET_CUSTOM
    assert planner.g_material["K_s"].value == 1.2
    fields = set(schemas.PlanParams.model_fields)
    assert planner.params() == schemas.PlanParams.model_validate(
        {k: v for k, v in r.json().items() if k in fields}
    )
    assert planner.simulate() == r.json()["id"]  # unchanged: no new plan


def test_demo_run_moves_the_tip_along_the_path(planner, scan):
    path = scan["ground_truth"]["default_path"]
    planner.set_entry(path["entry_mm"])
    planner.set_target(path["target_mm"])
    planner.simulate()
    _assign_value(planner.g_demo_speed, 12.0)  # within the live rate limit (14 kHz)
    run_id = planner.start_demo()
    lr = planner.manager.runs[run_id]
    depths: list[float] = []

    def stopped() -> bool:
        tip = planner.scene.nodes.get("/planner/tip")
        if tip is not None:
            p = np.asarray(tip.position) - np.asarray(path["entry_mm"])
            depths.append(float(np.linalg.norm(p)))
        return bool(lr.rec.stopped) and planner._live_key is not None and planner._live_key[2]

    wait_until(stopped, timeout_s=30)
    time.sleep(0.2)
    tip = planner.scene.nodes["/planner/tip"]
    sp = ScrewPath(tuple(path["entry_mm"]), tuple(path["target_mm"]))
    np.testing.assert_allclose(tip.position, sp.point_at(lr.last_event.depth_mm), atol=1e-6)
    assert tuple(tip.color) == STOP_COLOUR
    assert "STOP" in planner.scene.nodes["/planner/tip/label"].text
    assert run_id[:8] in planner.g_live.content
    assert len(set(np.round(depths, 3))) >= 3  # it moved while we watched


def test_a_busy_compute_pool_is_said_in_the_panel_not_as_an_error(planner, caplog):
    def busy(_: object) -> None:
        raise ComputeBusy("the server is busy: 64 computations are waiting or running")

    with caplog.at_level(logging.ERROR, logger="bonedrill"):
        planner._guarded(busy)(None)
    assert planner.g_status.content.endswith(
        "\n\nthe server is busy: 64 computations are waiting or running"
    )
    assert not caplog.records  # an expected condition: no traceback in the log


def test_viewer_shows_the_verdict_and_refuses_a_demo_it_cannot_stop(planner, scan):
    path = scan["ground_truth"]["default_path"]
    lo, hi = np.asarray(scan["bounds_mm"][0]), np.asarray(scan["bounds_mm"][1])
    beside = hi + 5.0  # a path in the air beside the phantom
    planner.set_entry([beside[0], beside[1], lo[2]])
    planner.set_target([beside[0], beside[1], hi[2]])
    _assign_value(planner.g_stop, "4 (cortical 2)")
    plan_id = planner.simulate()
    verdict = planner.plans.safety(planner.plans.get(plan_id))
    assert verdict["stop_feasible"] is False
    assert "AUTOMATIC STOP NOT FEASIBLE" in planner.g_result.content
    assert verdict["reasons"][0] in planner.g_result.content
    before = set(planner.manager.runs)
    planner._guarded(lambda _: planner.start_demo())(None)
    assert "automatic stop not feasible" in planner.g_status.content
    assert set(planner.manager.runs) == before  # no run was opened
    # back on the bone: feasible, with the predicted stop depth shown
    planner.set_entry(path["entry_mm"])
    planner.set_target(path["target_mm"])
    planner.simulate()
    assert "Automatic stop feasible" in planner.g_result.content
    assert "predicted stop" in planner.g_result.content


def _assign_value(handle: Any, value: Any) -> None:
    handle.value = value


def test_viewer_stops_cleanly(tmp_path: Path):
    settings = Settings(data_dir=tmp_path, token=TOKEN, demo=False, viser_port=_free_port())
    with TestClient(create_app(settings)) as c:
        handle = c.app.state.viewer  # type: ignore[attr-defined]
        port = handle.server.get_port()
        poller = handle.planner._poller
    assert poller is not None
    assert not poller.is_alive()
    with (
        pytest.raises(ConnectionRefusedError),
        socket.create_connection(("127.0.0.1", port), timeout=1),
    ):
        pass
