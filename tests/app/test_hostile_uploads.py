"""Hostile scan uploads: each a 4xx naming the problem, nothing left on disk or in the database.

Each case is built in memory (decompression bombs from a repeated deflate block, so a 3.5 GB
member costs a few MB and milliseconds to make) and posted to ``POST /api/scans``. After each:
the answer is the expected 4xx with a detail that names the problem, ``scans/`` and ``tmp/``
of the data directory hold nothing new, the database holds no new scan, the answer came fast
and the process did not grow by more than a fraction of what a bomb declares (it was refused
before inflating). At the end the server still answers and still takes a good scan.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import resource
import struct
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.conftest import AUTH, make_settings

TEST_DATA = Path(__file__).resolve().parents[1] / "data"
DICOM_DIR = TEST_DATA / "clinicalct_3slices"
GB = 10**9
MB = 10**6
MAX_GROWTH_BYTES = 300 * MB
"""A refused upload may cost the process this much memory at most (a bomb declares GBs)."""


# --- builders ----------------------------------------------------------------------------------


def _zeros_deflate(n_bytes: int, *, prefix: bytes = b"") -> bytes:
    """A raw deflate stream of ``prefix`` then ``n_bytes`` zeros (one 1 MiB block, repeated)."""
    block = 1 << 20
    head = zlib.compressobj(9, zlib.DEFLATED, -15)
    out = [head.compress(prefix) + head.flush(zlib.Z_FULL_FLUSH)] if prefix else []
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    chunk = c.compress(b"\0" * block) + c.flush(zlib.Z_FULL_FLUSH)
    k, rest = divmod(n_bytes, block)
    tail = zlib.compressobj(9, zlib.DEFLATED, -15)
    return b"".join([*out, chunk * k, tail.compress(b"\0" * rest) + tail.flush()])


def _raw_zip(entries: list[tuple[str, bytes, int]]) -> bytes:
    """A zip of deflated members ``(name, raw deflate data, declared size)``, CRC left 0.

    Written by hand so that the declared sizes can be anything (zipfile would compress and
    measure the data itself).
    """
    out, central = bytearray(), bytearray()
    for name, data, size in entries:
        offset, n = len(out), name.encode()
        out += struct.pack(
            "<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, 0, len(data), size, len(n), 0
        )
        out += n + data
        central += struct.pack(
            "<IHHHHHHIIIHHHHHII",
            *(0x02014B50, 20, 20, 0, 8, 0, 0, 0, len(data), size, len(n), 0, 0, 0, 0, 0, offset),
        )
        central += n
    cd = len(out)
    out += central
    out += struct.pack(
        "<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(central), cd, 0
    )
    return bytes(out)


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _npy(arr: np.ndarray, *, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _npy_header(shape: tuple[int, ...], dtype: str = "|u1") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": dtype, "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()


def _npz(arrays: dict[str, np.ndarray], *, allow_pickle: bool = False) -> bytes:
    return _zip({f"{k}.npy": _npy(v, allow_pickle=allow_pickle) for k, v in arrays.items()})


def _tiff(arr: np.ndarray, **kw: Any) -> bytes:
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, arr, photometric="minisblack", **kw)
    return buf.getvalue()


def _nifti(arr: np.ndarray) -> bytes:
    import nibabel as nib

    img = nib.Nifti1Image(arr, np.eye(4))
    return img.header.binaryblock + b"\0" * 4 + arr.tobytes(order="F")


def _nifti_gz_bomb(shape: tuple[int, int, int]) -> bytes:
    """A .nii.gz whose header announces ``shape`` uint8 voxels, all zeros, gzip-deflated."""
    import nibabel as nib

    img = nib.Nifti1Image(np.zeros((1, 1, 1), np.uint8), np.eye(4))
    img.header.set_data_shape(shape)
    header = img.header.binaryblock + b"\0" * 4
    n = int(np.prod(shape))
    body = _zeros_deflate(n, prefix=header)
    isize = (len(header) + n) & 0xFFFFFFFF
    return b"\x1f\x8b\x08\x00\0\0\0\0\x02\xff" + body + struct.pack("<II", 0, isize)


def _tiff_deflate_bomb(side: int) -> bytes:
    """A tiled, deflate-compressed TIFF of ``side`` x ``side`` zeros (400 MB at 20000)."""
    import tifffile

    tile = np.zeros((1024, 1024), np.uint8)
    n = math.ceil(side / 1024) ** 2
    buf = io.BytesIO()
    tifffile.imwrite(
        buf,
        (tile for _ in range(n)),
        shape=(side, side),
        dtype=np.uint8,
        tile=(1024, 1024),
        compression="zlib",
        photometric="minisblack",
    )
    return buf.getvalue()


def _dicom(path: Path, **changes: Any) -> bytes:
    import pydicom

    ds = pydicom.dcmread(path, force=True)
    for k, v in changes.items():
        setattr(ds, k, v)
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=False)
    return buf.getvalue()


def _dicom_slices() -> list[Path]:
    return sorted(p for p in DICOM_DIR.iterdir() if p.suffix.lower() == ".dcm")


def _ply(count: int, rows: list[str]) -> bytes:
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {count}\nproperty float x\n"
        "property float y\nproperty float z\nend_header\n"
    )
    return (head + "".join(r + "\n" for r in rows)).encode()


def _png() -> bytes:
    return bytes.fromhex(
        "89504e470d0a1a0a0000000d4948445200000001000000010800000000"
        "3a7e9b550000000a49444154789c6360000000020001e221bc330000000049454e44ae426082"
    )


# --- the cases -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hostile:
    id: str
    name: str
    make: Callable[[], bytes]
    code: int
    words: tuple[str, ...]
    """At least one of these appears in the detail (lower case)."""
    form: dict[str, str] = field(default_factory=lambda: {"spacing_mm": "0.1"})


VOLUME = (np.arange(4 * 5 * 6).reshape(4, 5, 6) % 7).astype(np.uint16) * 300
BOMB_BYTES = 3_500_000_000
"""What the zip bombs unpack to (3.5 GB, under the 4 GiB of a plain zip, 1000:1)."""


def _dicom_mixed_sizes() -> bytes:
    a, b, _ = _dicom_slices()
    small = _dicom(b, Rows=256, Columns=256, PixelData=b"\0" * (256 * 256 * 2))
    return _zip({"a.dcm": a.read_bytes(), "b.dcm": small})


def _dicom_truncated_slice() -> bytes:
    a, b, c = _dicom_slices()
    return _zip(
        {"a.dcm": a.read_bytes(), "b.dcm": b.read_bytes()[:20_000], "c.dcm": c.read_bytes()}
    )


def _dicom_huge_rows() -> bytes:
    a = _dicom_slices()[0]
    return _zip({"a.dcm": _dicom(a, Rows=40_000, Columns=40_000)})


CASES = [
    # empty and wrong files
    Hostile("empty-tif", "e.tif", lambda: b"", 400, ("empty",)),
    Hostile("empty-npy", "e.npy", lambda: b"", 400, ("empty",)),
    Hostile("empty-zip-file", "e.zip", lambda: b"", 400, ("empty",)),
    Hostile("zip-without-members", "e.zip", lambda: _zip({}), 400, ("empty",)),
    Hostile("png-named-tif", "x.tif", _png, 400, ("not a tiff",)),
    Hostile("text-named-npy", "x.npy", lambda: b"just some text\n" * 10, 400, ("not a .npy",)),
    Hostile("text-named-zip", "x.zip", lambda: b"not a zip at all" * 10, 400, ("not a zip",)),
    Hostile("text-named-nii", "x.nii", lambda: b"hello" * 100, 400, ("nifti",)),
    Hostile("text-named-ply", "x.ply", lambda: b"hello" * 100, 400, ("ply",)),
    Hostile("unknown-extension", "x.png", _png, 415, ("extension",)),
    # truncated and corrupt
    Hostile("truncated-tif", "t.tif", lambda: _tiff(VOLUME)[:300], 400, ("truncated", "corrupt")),
    Hostile("corrupt-tif", "c.tif", lambda: b"II*\x00" + b"\xff" * 200, 400, ("corrupt",)),
    Hostile("truncated-npy", "t.npy", lambda: _npy(VOLUME)[:-50], 400, ("truncated",)),
    Hostile(
        "corrupt-npy-header",
        "c.npy",
        lambda: b"\x93NUMPY\x01\x00\x20\x00{nope" + b" " * 40,
        400,
        ("header",),
    ),
    Hostile(
        "truncated-zip",
        "t.zip",
        lambda: _zip({"a.dcm": _dicom_slices()[0].read_bytes()})[:5000],
        400,
        ("truncated", "zip"),
    ),
    Hostile(
        "truncated-nii",
        "t.nii",
        lambda: _nifti(np.ones((20, 20, 20), np.int16))[:2000],
        400,
        ("nifti",),
    ),
    Hostile(
        "truncated-dicom-slice",
        "s.zip",
        _dicom_truncated_slice,
        400,
        ("truncated", "pixel", "readable"),
    ),
    # numpy payloads
    Hostile(
        "pickled-npy",
        "p.npy",
        lambda: _npy(np.array([{"os": "system"}], dtype=object), allow_pickle=True),
        400,
        ("pickle",),
    ),
    Hostile(
        "pickled-npz-member",
        "p.npz",
        lambda: _npz({"volume": np.array([print], dtype=object)}, allow_pickle=True),
        400,
        ("pickle",),
    ),
    Hostile(
        "huge-npy-header-little-data",
        "h.npy",
        lambda: _npy_header((100_000, 100_000, 100_000)) + b"\0" * 1000,
        400,
        ("voxels",),
    ),
    Hostile(
        "npy-below-limit-little-data",
        "h.npy",
        lambda: _npy_header((1000, 1000, 1000)) + b"\0" * 1000,
        400,
        ("truncated",),
    ),
    Hostile(
        "complex-npy", "c.npy", lambda: _npy(VOLUME.astype(np.complex64)), 400, ("non-numeric",)
    ),
    Hostile("string-npy", "s.npy", lambda: _npy(np.array(["a", "b"])), 400, ("non-numeric",)),
    Hostile("nan-volume", "n.npy", lambda: _npy(np.where(VOLUME > 0, np.nan, 1.0)), 400, ("nan",)),
    Hostile(
        "inf-volume",
        "i.npy",
        lambda: _npy(np.full((3, 4, 5), np.inf, np.float32)),
        400,
        ("infinite",),
    ),
    Hostile("one-d-npy", "o.npy", lambda: _npy(np.arange(10.0)), 400, ("1-d",)),
    Hostile("four-d-npy", "f.npy", lambda: _npy(np.zeros((2, 2, 2, 2))), 400, ("4-d",)),
    Hostile(
        "npz-without-arrays",
        "n.npz",
        lambda: _npz({"spacing_mm": np.array([0.1, 0.1, 0.1])}),
        400,
        ("no array",),
    ),
    Hostile(
        "npz-several-arrays", "n.npz", lambda: _npz({"a": VOLUME, "b": VOLUME}), 400, ("several",)
    ),
    Hostile(
        "nan-nifti", "n.nii", lambda: _nifti(np.full((4, 4, 4), np.nan, np.float32)), 400, ("nan",)
    ),
    # archives
    Hostile("zip-dotdot-path", "z.zip", lambda: _zip({"../../evil.dcm": b"x"}), 400, ("unsafe",)),
    Hostile("zip-absolute-path", "z.zip", lambda: _zip({"/etc/evil.dcm": b"x"}), 400, ("unsafe",)),
    Hostile("zip-drive-path", "z.zip", lambda: _zip({"C:\\evil.dcm": b"x"}), 400, ("unsafe",)),
    Hostile(
        "zip-mixed-tiff-and-other",
        "m.zip",
        lambda: _zip({"a.tif": _tiff(VOLUME[0]), "b.dcm": b"x"}),
        400,
        ("mixes",),
    ),
    Hostile(
        "zip-junk-dicom", "j.zip", lambda: _zip({"a.dcm": b"hello world" * 20}), 400, ("dicom",)
    ),
    Hostile("dicom-zip-mixed-sizes", "d.zip", _dicom_mixed_sizes, 400, ("different sizes",)),
    Hostile("dicom-huge-rows-no-data", "d.zip", _dicom_huge_rows, 400, ("pixel",)),
    Hostile(
        "zip-declares-20-gb",
        "z.zip",
        lambda: _raw_zip([(f"s{i}.dcm", _zeros_deflate(1000), 4_000_000_000) for i in range(5)]),
        400,
        ("gib", "gb"),
    ),
    Hostile(
        "zip-bomb-3.5-gb",
        "b.zip",
        lambda: _raw_zip([("s.dcm", _zeros_deflate(BOMB_BYTES), BOMB_BYTES)]),
        400,
        ("bomb",),
    ),
    Hostile(
        "zip-bomb-understated-size",
        "b.zip",
        lambda: _raw_zip([("s.dcm", _zeros_deflate(BOMB_BYTES), 2000)]),
        400,
        ("corrupt", "dicom", "crc"),
    ),
    Hostile(
        "npz-bomb",
        "b.npz",
        lambda: _raw_zip(
            [
                (
                    "volume.npy",
                    _zeros_deflate(1200**3, prefix=_npy_header((1200, 1200, 1200))),
                    1200**3 + 128,
                )
            ]
        ),
        400,
        ("bomb",),
    ),
    Hostile("tiff-deflate-bomb", "b.tif", lambda: _tiff_deflate_bomb(20_000), 400, ("bomb",)),
    Hostile(
        "nifti-gz-bomb", "b.nii.gz", lambda: _nifti_gz_bomb((1200, 1200, 1200)), 400, ("bomb",)
    ),
    # point clouds
    Hostile(
        "ply-lying-vertex-count",
        "l.ply",
        lambda: _ply(1_000_000, ["0 0 0", "1 0 0", "0 1 0"]),
        400,
        ("truncated",),
    ),
    Hostile("ply-nan-coordinates", "n.ply", lambda: _ply(2, ["nan 0 0", "1 0 0"]), 400, ("nan",)),
    Hostile(
        "ply-no-vertex-element",
        "v.ply",
        lambda: b"ply\nformat ascii 1.0\nend_header\n",
        400,
        ("vertex",),
    ),
    Hostile(
        "pcd-lying-point-count",
        "l.pcd",
        lambda: (
            b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
            b"WIDTH 500\nHEIGHT 1\nPOINTS 500\nDATA ascii\n0 0 0\n"
        ),
        400,
        ("truncated",),
    ),
    # form fields
    Hostile("spacing-nan", "v.npy", lambda: _npy(VOLUME), 422, ("finite",), {"spacing_mm": "nan"}),
    Hostile(
        "spacing-huge", "v.npy", lambda: _npy(VOLUME), 422, ("finite",), {"spacing_mm": "1e400"}
    ),
    Hostile(
        "spacing-negative", "v.npy", lambda: _npy(VOLUME), 400, ("spacing",), {"spacing_mm": "-0.1"}
    ),
    Hostile("spacing-missing", "v.npy", lambda: _npy(VOLUME), 400, ("spacing",), {}),
    Hostile(
        "origin-two-numbers",
        "v.npy",
        lambda: _npy(VOLUME),
        422,
        ("origin_mm",),
        {"spacing_mm": "0.1", "origin_mm": "1,2"},
    ),
    Hostile(
        "threshold-inf",
        "v.npy",
        lambda: _npy(VOLUME),
        422,
        ("threshold",),
        {"spacing_mm": "0.1", "threshold": "inf"},
    ),
    Hostile("traversal-filename", "../../../escape.npy", lambda: b"junk", 400, ("not a .npy",)),
]


# --- the app ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("hostile") / "data"


@pytest.fixture(scope="module")
def client(data_dir: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(data_dir))) as c:
        c.headers.update(AUTH)
        yield c


def _disk(data_dir: Path) -> set[str]:
    """Every path in and beside the data directory, except the database's own files."""
    root = data_dir.parent
    return {
        str(p.relative_to(root))
        for p in root.rglob("*")
        if not p.name.startswith("bonedrill.sqlite3")
    }


def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * resource.getpagesize()


@pytest.mark.timing  # refused in < 5 s: a bomb that is unpacked takes minutes, not seconds
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_upload_is_refused_and_leaves_nothing(
    client: TestClient, data_dir: Path, case: Hostile
) -> None:
    body = case.make()
    before = _disk(data_dir)
    rss0 = _rss_bytes()
    t0 = time.perf_counter()
    r = client.post("/api/scans", files={"file": (case.name, body)}, data=case.form)
    dt = time.perf_counter() - t0
    growth = _rss_bytes() - rss0
    print(f"{case.id}: {len(body)} bytes -> {r.status_code} in {dt * 1e3:.0f} ms: {r.text[:160]}")
    assert r.status_code == case.code, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str)
    assert any(w in detail.lower() for w in case.words), detail
    assert "Traceback" not in detail
    assert str(data_dir.parent) not in detail, "the answer shows the server's directories"
    assert _disk(data_dir) == before
    assert list((data_dir / "tmp").iterdir()) == []
    assert client.get("/api/scans").json() == []
    assert dt < 5.0, f"{case.id} took {dt:.1f} s"
    assert growth < MAX_GROWTH_BYTES, f"{case.id} grew the process by {growth / MB:.0f} MB"


def test_oversize_bodies_are_413_declared_or_streamed(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path / "data", max_upload_mb=1))) as c:
        c.headers.update(AUTH)
        big = _npy(np.zeros((2, 1024, 1024), np.uint8))
        r = c.post("/api/scans", files={"file": ("big.npy", big)}, data={"spacing_mm": "0.1"})
        assert r.status_code == 413, r.text
        assert "limit of 1 MB" in r.json()["detail"]

        def chunks() -> Iterator[bytes]:  # no Content-Length: counted as it streams
            boundary = b"--xyz\r\n"
            yield (
                boundary + b'Content-Disposition: form-data; name="file"; filename="b.npy"\r\n\r\n'
            )
            for _ in range(40):
                yield b"\0" * 65536
            yield b"\r\n--xyz--\r\n"

        r = c.post(
            "/api/scans",
            content=chunks(),
            headers={"Content-Type": "multipart/form-data; boundary=xyz"},
        )
        assert r.status_code == 413, r.text
        assert list((tmp_path / "data" / "tmp").iterdir()) == []
        assert list((tmp_path / "data" / "scans").iterdir()) == []
        assert c.get("/api/health").status_code == 200


def test_server_is_healthy_after_the_hostile_uploads(client: TestClient, data_dir: Path) -> None:
    assert client.get("/api/health").json()["status"] == "ok"
    r = client.post(
        "/api/scans", files={"file": ("good.npy", _npy(VOLUME))}, data={"spacing_mm": "0.1"}
    )
    assert r.status_code == 201, r.text
    assert [s["id"] for s in client.get("/api/scans").json()] == [r.json()["id"]]
    assert list((data_dir / "scans").iterdir()) == [data_dir / "scans" / r.json()["id"]]
    assert json.loads((data_dir / "scans" / r.json()["id"] / "meta.json").read_text())


def test_there_are_at_least_thirty_kinds() -> None:
    assert len({c.id for c in CASES}) == len(CASES) >= 30
    assert gzip  # the .nii.gz bomb is a hand-made gzip stream


# --- zipped ROS bags (POST /api/plans/{id}/identify-recording) -------------------------------


def _bad_crc_zip() -> bytes:
    """A well-formed zip of one member whose stored CRC-32 does not match its data."""
    good = _zip({"bag/metadata.yaml": b"rosbag2_bagfile_information: {}\n" * 50})
    info = zipfile.ZipFile(io.BytesIO(good)).infolist()[0]
    wrong = struct.pack("<I", info.CRC ^ 0xFFFFFFFF)
    return good.replace(struct.pack("<I", info.CRC), wrong)


ROS_CASES = [
    Hostile("ros-not-a-zip", "run.zip", lambda: b"not a zip at all" * 10, 400, ("not a readable",)),
    Hostile(
        "ros-truncated-zip",
        "run.zip",
        lambda: _zip({"bag/a.db3": np.random.default_rng(0).bytes(9000)})[:3000],
        400,
        ("not a readable", "corrupt"),
    ),
    Hostile("ros-bad-crc", "run.zip", _bad_crc_zip, 400, ("crc",)),
    Hostile(
        "ros-zip-bomb-3.5-gb",
        "run.zip",
        lambda: _raw_zip([("bag/b.db3", _zeros_deflate(BOMB_BYTES), BOMB_BYTES)]),
        400,
        ("bomb",),
    ),
    Hostile(
        "ros-zip-declares-20-gb",
        "run.zip",
        lambda: _raw_zip([(f"bag/s{i}.db3", _zeros_deflate(1000), 4 * GB) for i in range(5)]),
        400,
        ("gib",),
    ),
    Hostile(
        "ros-zip-bomb-understated-size",
        "run.zip",
        lambda: _raw_zip([("bag/b.db3", _zeros_deflate(BOMB_BYTES), 2000)]),
        400,
        ("crc", "corrupt"),
    ),
    Hostile(
        "ros-zip-dotdot-path", "run.zip", lambda: _zip({"../metadata.yaml": b"x"}), 400, ("'..'",)
    ),
]


@pytest.fixture(scope="module")
def ros_plan(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path, str]]:
    data = tmp_path_factory.mktemp("hostile-ros") / "data"
    with TestClient(create_app(make_settings(data))) as c:
        c.headers.update(AUTH)
        scan = c.post("/api/scans/phantom", json={"seed": 1, "lateral_mm": 6.0}).json()
        path = scan["ground_truth"]["default_path"]
        body = {"scan_id": scan["id"], "entry_mm": path["entry_mm"], "target_mm": path["target_mm"]}
        r = c.post("/api/plans", json=body)
        assert r.status_code == 201, r.text
        yield c, data, r.json()["id"]


@pytest.mark.timing  # refused in < 5 s: a bomb that is unpacked takes minutes, not seconds
@pytest.mark.parametrize("case", ROS_CASES, ids=[c.id for c in ROS_CASES])
def test_hostile_bag_zip_is_refused_before_it_fills_the_disk(
    ros_plan: tuple[TestClient, Path, str], case: Hostile
) -> None:
    client, data_dir, plan_id = ros_plan
    body = case.make()
    before = _disk(data_dir)
    rss0 = _rss_bytes()
    t0 = time.perf_counter()
    r = client.post(f"/api/plans/{plan_id}/identify-recording", files={"file": (case.name, body)})
    dt = time.perf_counter() - t0
    growth = _rss_bytes() - rss0
    print(f"{case.id}: {len(body)} bytes -> {r.status_code} in {dt * 1e3:.0f} ms: {r.text[:160]}")
    assert r.status_code == case.code, r.text
    detail = r.json()["detail"]
    assert any(w in detail.lower() for w in case.words), detail
    assert str(data_dir.parent) not in detail, "the answer shows the server's directories"
    assert _disk(data_dir) == before
    assert list((data_dir / "tmp").iterdir()) == []
    assert dt < 5.0, f"{case.id} took {dt:.1f} s"
    assert growth < MAX_GROWTH_BYTES, f"{case.id} grew the process by {growth / MB:.0f} MB"
