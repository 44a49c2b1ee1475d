"""Slice routes (app/api/slices.py) and the image the store keeps beside the cloud."""

from __future__ import annotations

import io
import json
import zipfile
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from app.main import create_app
from services import slices
from services.phantom import PhantomSpec, make_phantom
from services.scan import PointCloud, load_volume, write_point_cloud
from tests.app.conftest import AUTH, make_settings
from tests.conftest import shared_data


def _png(r: Any) -> tuple[np.ndarray, dict[str, Any]]:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    return np.asarray(Image.open(io.BytesIO(r.content))), json.loads(r.headers["x-slice-geometry"])


def test_image_describes_the_phantom_grid_and_presets(client, phantom_scan):
    r = client.get(f"/api/scans/{phantom_scan['id']}/image")
    assert r.status_code == 200, r.text
    info = r.json()
    ph = make_phantom(PhantomSpec(seed=1, lateral_mm=6.0))
    assert tuple(info["shape"]) == ph.volume.shape
    np.testing.assert_allclose(info["spacing_mm"], ph.volume.spacing_mm)
    np.testing.assert_allclose(info["origin_mm"], ph.volume.origin_mm)
    assert set(info["presets"]) == {"bone", "soft_tissue", "full"}
    full = info["presets"]["full"]
    assert full["level"] - full["width"] / 2 == pytest.approx(float(ph.volume.data.min()))
    assert full["level"] + full["width"] / 2 == pytest.approx(float(ph.volume.data.max()))


def test_axial_slice_at_voxel_resolution_is_the_windowed_phantom_slice(client, phantom_scan):
    ph = make_phantom(PhantomSpec(seed=1, lateral_mm=6.0))
    v = ph.volume
    nz, ny, nx = v.shape
    assert v.spacing_mm[0] == v.spacing_mm[1]
    k = nz // 3
    z = v.origin_mm[2] + k * v.spacing_mm[2]
    r = client.get(
        f"/api/scans/{phantom_scan['id']}/slice",
        params={
            "plane": "axial",
            "position_mm": z,
            "width_px": nx,
            "height_px": ny,
            "pixel_mm": v.spacing_mm[0],
            "preset": "full",
        },
    )
    img, geom = _png(r)
    assert img.shape == (ny, nx)
    np.testing.assert_allclose(geom["origin_mm"], [v.origin_mm[0], v.origin_mm[1], z], atol=1e-6)
    w = slices.Window(geom["window"]["level"], geom["window"]["width"])
    truth = slices.apply_window(v.data[k].astype(np.float32), w)
    assert np.abs(img.astype(int) - truth.astype(int)).max() <= 1
    assert img.std() > 10, "the phantom's layers should show"


def test_window_and_level_change_the_image(client, phantom_scan):
    url = f"/api/scans/{phantom_scan['id']}/slice"
    base = {"plane": "coronal", "width_px": 128}
    full, _ = _png(client.get(url, params=base | {"preset": "full"}))
    bone, _ = _png(client.get(url, params=base | {"preset": "bone"}))
    assert np.abs(full.astype(int) - bone.astype(int)).mean() > 5
    _, g = _png(client.get(url, params=base | {"level": 100, "width": 50}))
    narrow, _ = _png(client.get(url, params=base | {"level": 100, "width": 50}))
    assert (g["window"]["level"], g["window"]["width"]) == (100, 50)
    # a narrow window saturates: nearly everything is black or white
    assert np.isin(narrow, (0, 255)).mean() > np.isin(full, (0, 255)).mean()


def test_inline_slice_of_a_plan_puts_its_entry_on_the_middle_row(client, phantom_scan, plan):
    r = client.get(
        f"/api/scans/{phantom_scan['id']}/slice",
        params={"plane": "inline", "plan_id": plan["id"], "width_px": 256, "height_px": 129},
    )
    img, geom = _png(r)
    assert img.shape == (129, 256)
    np.testing.assert_allclose(geom["entry_mm"], plan["entry_mm"])
    g = slices.PlaneGeometry(
        kind=geom["kind"],
        origin_mm=np.array(geom["origin_mm"]),
        u_mm=np.array(geom["u_mm"]),
        v_mm=np.array(geom["v_mm"]),
        width_px=geom["width_px"],
        height_px=geom["height_px"],
        pixel_mm=geom["pixel_mm"],
        letters=geom["letters"],
        position_mm=geom["position_mm"],
    )
    px, dist = g.to_pixel(np.array([plan["entry_mm"], plan["target_mm"]]))
    np.testing.assert_allclose(px[:, 1], 64, atol=1e-6)
    np.testing.assert_allclose(dist, 0, atol=1e-6)
    assert px[0, 0] < px[1, 0]
    probe = client.get(
        f"/api/scans/{phantom_scan['id']}/slice/geometry",
        params={"plane": "probe", "plan_id": plan["id"], "depth_mm": 2.0, "width_px": 64},
    )
    assert probe.status_code == 200, probe.text
    assert probe.json()["position_mm"] == 2.0
    webp = client.get(
        f"/api/scans/{phantom_scan['id']}/slice",
        params={"plane": "probe", "plan_id": plan["id"], "format": "webp", "width_px": 64},
    )
    assert webp.headers["content-type"] == "image/webp"
    assert np.asarray(Image.open(io.BytesIO(webp.content))).shape[:2] == (64, 64)  # WebP is RGB


@pytest.mark.parametrize(
    ("params", "code", "words"),
    [
        ({"plane": "oblique"}, 422, "plane"),
        ({"plane": "axial", "position_mm": 1e6}, 422, "outside the volume"),
        ({"plane": "inline"}, 422, "entry_mm and target_mm"),
        ({"plane": "inline", "entry_mm": "1,2", "target_mm": "1,2,3"}, 422, "entry_mm must be 3"),
        ({"plane": "inline", "entry_mm": "1,2,3", "target_mm": "1,2,3"}, 422, "coincide"),
        ({"plane": "axial", "level": 100}, 422, "both level and width"),
        ({"plane": "axial", "width_px": 100000}, 422, "width_px"),
        ({"plane": "inline", "plan_id": "nope"}, 404, "no plan"),
        ({"plane": "axial", "positon_mm": 3}, 422, "positon_mm"),
        ({"plane": "axial", "pixel_mm": -1}, 422, "pixel_mm"),
        ({"plane": "axial", "level": 100, "width": 0}, 422, "width"),
    ],
)
def test_bad_slice_requests_are_4xx_naming_the_problem(client, phantom_scan, params, code, words):
    r = client.get(f"/api/scans/{phantom_scan['id']}/slice", params=params)
    assert r.status_code == code, r.text
    assert words in r.text


def test_unknown_scan_is_404(client):
    assert client.get("/api/scans/nope/slice").status_code == 404


def test_a_point_cloud_upload_has_no_image(client, tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "cloud.ply"
    write_point_cloud(PointCloud(points_mm=rng.uniform(0, 10, (500, 3)).astype(np.float32)), path)
    r = client.post("/api/scans", files={"file": ("cloud.ply", path.read_bytes())}, data={})
    assert r.status_code == 201, r.text
    r = client.get(f"/api/scans/{r.json()['id']}/slice")
    assert r.status_code == 409
    assert "has no image" in r.json()["detail"]


def test_large_volumes_get_a_coarser_level_used_for_coarse_slices(tmp_path):
    rng = np.random.default_rng(0)
    data = rng.integers(0, 255, (64, 64, 64)).astype(np.uint8)
    grid = slices.ImageGrid(data.shape, (0.1, 0.1, 0.1))
    slices.save_image(tmp_path / "im", data, grid, units="raw", pyramid_above_voxels=32**3 - 1)
    image = slices.load_image(tmp_path / "im")
    assert [g.shape for _, g in image.levels] == [(64, 64, 64), (32, 32, 32), (16, 16, 16)]
    np.testing.assert_array_equal(image.levels[0][0], data)
    assert image.level_for(0.1)[1].spacing_mm == (0.1, 0.1, 0.1)
    assert image.level_for(0.25)[1].spacing_mm == pytest.approx((0.2, 0.2, 0.2))
    assert image.level_for(1.0)[1].spacing_mm == pytest.approx((0.4, 0.4, 0.4))


def _zip(folder, pattern):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(folder.glob(pattern)):
            zf.write(f, f.name)
    return buf.getvalue()


def test_clinical_ct_axial_slice_is_the_dicom_slice_in_the_bone_window(tmp_path):
    folder = shared_data("bonelab_clinicalCT_lowerleg")
    vol = load_volume(folder)
    with TestClient(create_app(make_settings(tmp_path, max_upload_mb=200))) as c:
        c.headers.update(AUTH)
        r = c.post("/api/scans", files={"file": ("lowerleg.zip", _zip(folder, "*.DCM"))})
        assert r.status_code == 201, r.text
        scan_id = r.json()["id"]
        info = c.get(f"/api/scans/{scan_id}/image").json()
        assert info["units"] == "HU"
        assert info["presets"]["bone"] == {"level": 400.0, "width": 1800.0}
        nz, ny, nx = vol.shape
        k = 20
        z = vol.origin_mm[2] + k * vol.spacing_mm[2]
        img, geom = _png(
            c.get(
                f"/api/scans/{scan_id}/slice",
                params={"plane": "axial", "position_mm": z, "width_px": nx, "height_px": ny},
            )
        )
    truth = slices.apply_window(vol.data[k].astype(np.float32), slices.Window(400, 1800))
    assert geom["pixel_mm"] == pytest.approx(vol.spacing_mm[0])
    assert np.abs(img.astype(int) - truth.astype(int)).max() <= 1
    assert (img == 255).sum() > 200, "both tibiae's cortices are white in the bone window"


# --- the 3D viewer's image planes (app/viewer/slices.py) -----------------------------------


def _rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3(np.asarray(wxyz)).apply(v)


@pytest.mark.parametrize("kind", ["axial", "coronal", "sagittal", "inline"])
def test_plane_pose_puts_each_viser_pixel_where_the_slice_sampled_it(kind):
    from app.viewer.slices import plane_pose

    grid = slices.ImageGrid((30, 40, 50), (0.5, 0.5, 1.0), (1.0, -2.0, 3.0))
    if kind == "inline":
        geom = slices.inline_plane(
            grid,
            np.array([2.0, 0, 5]),
            np.array([20.0, 9, 25]),
            angle_deg=30,
            width_px=64,
            height_px=32,
        )
    else:
        geom = slices.orthogonal_plane(grid, kind, width_px=48, height_px=36)
    wxyz, position, width_mm, height_mm = plane_pose(geom)
    w, h = geom.width_px, geom.height_px
    for col, row in [(0, 0), (w - 1, 0), (0, h - 1), (w // 3, h // 2), (w - 1, h - 1)]:
        # viser: the image centred in the local x-y plane, columns along +x, row 0 at +y
        local = np.array(
            [((col + 0.5) / w - 0.5) * width_mm, (0.5 - (row + 0.5) / h) * height_mm, 0.0]
        )
        np.testing.assert_allclose(position + _rotate(wxyz, local), geom.to_mm(col, row), atol=1e-9)


def test_viewer_shows_three_movable_slices_and_none_for_a_cloud(tmp_path):
    import viser

    from app.store import Store
    from app.viewer.slices import SlicePlanes
    from services.phantom import PhantomSpec as Spec

    store = Store(make_settings(tmp_path))
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    try:
        row = store.add_phantom(Spec(seed=2, lateral_mm=3.0))
        planes = SlicePlanes(server, store, side_px=64)
        planes.set_scan(row.id)
        assert set(planes.nodes) == {"axial", "coronal", "sagittal"}
        z0 = planes.nodes["axial"].position[2]
        np.testing.assert_allclose(z0, planes.g_pos["axial"].value)
        planes.g_pos["axial"].value = planes.g_pos["axial"].min  # as a user's slider drag does
        planes.render("axial")
        assert planes.nodes["axial"].position[2] == pytest.approx(planes.g_pos["axial"].min)
        planes.g_show.value = False
        planes.render()
        assert planes.nodes == {}
        cloud = PointCloud(
            points_mm=np.random.default_rng(0).uniform(0, 5, (300, 3)).astype(np.float32)
        )
        staging = store.staging_dir()
        path = staging / "c.ply"
        write_point_cloud(cloud, path)
        crow = store.add_scan_file(staging, path, filename="c.ply")
        planes.g_show.value = True
        planes.set_scan(crow.id)
        assert planes.nodes == {}
        assert "has no image" in planes.g_info.content
    finally:
        server.stop()
        store.close()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
