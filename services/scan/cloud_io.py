"""Ready point clouds: ``.ply`` / ``.pcd`` read and written via open3d."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import _read_head
from services.scan.volume import PathLike, PointCloud

_CLOUD_SUFFIXES = (".ply", ".pcd")


def _ply_header(path: Path) -> tuple[str, int, int | None, int]:
    """``(format, vertex count, vertex row bytes or None, header bytes)`` of a PLY file."""
    sizes = {
        "char": 1,
        "int8": 1,
        "uchar": 1,
        "uint8": 1,
        "short": 2,
        "int16": 2,
        "ushort": 2,
        "uint16": 2,
        "int": 4,
        "int32": 4,
        "uint": 4,
        "uint32": 4,
        "float": 4,
        "float32": 4,
        "double": 8,
        "float64": 8,
    }
    head = _read_head(path, 1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InvalidScan(f"{path.name} is not a PLY file (no 'ply ... end_header' header)")
    header_len = head.index(b"\n", end) + 1 if b"\n" in head[end:] else len(head)
    fmt = ""
    count: int | None = None
    row: int | None = 0
    first_element = True
    current = ""
    for raw in head[:end].decode("ascii", "replace").splitlines():
        words = raw.split()
        if not words:
            continue
        if words[0] == "format" and len(words) > 1:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            if current == "vertex":
                break
            current = words[1]
            if current == "vertex":
                count = int(words[2]) if words[2].isdigit() else None
                row = 0 if first_element else None
            first_element = False
        elif words[0] == "property" and current == "vertex" and row is not None:
            row = None if words[1] == "list" else row + sizes.get(words[1], 0)
    if count is None:
        raise InvalidScan(f"{path.name}: PLY header has no 'element vertex N'")
    return fmt, count, row, header_len


def _data_lines(path: Path, offset: int) -> int:
    """Non-empty lines from byte ``offset`` to the end (the records of an ASCII cloud)."""
    lines, last = 0, b"\n"
    with path.open("rb") as fh:
        fh.seek(offset)
        while block := fh.read(1 << 20):
            lines += block.count(b"\n") - block.count(b"\n\n")
            last = block[-1:]
    return lines + (last != b"\n")


def _pcd_header(path: Path) -> tuple[str, int, int | None, int]:
    """``(DATA kind, POINTS, record bytes or None, header bytes)`` of a PCD file."""
    head = _read_head(path, 1 << 16)
    count: int | None = None
    row: int | None = None
    sizes: list[int] = []
    counts: list[int] = []
    pos = 0
    for raw in head.splitlines(keepends=True):
        pos += len(raw)
        words = raw.decode("ascii", "replace").split()
        if not words or words[0].startswith("#"):
            continue
        key, values = words[0].upper(), words[1:]
        if key == "POINTS" and values and values[0].isdigit():
            count = int(values[0])
        elif key == "SIZE":
            sizes = [int(v) for v in values if v.isdigit()]
        elif key == "COUNT":
            counts = [int(v) for v in values if v.isdigit()]
        elif key == "DATA":
            if count is None:
                break
            if sizes:
                row = sum(a * b for a, b in zip(sizes, counts or [1] * len(sizes), strict=False))
            return (values[0].lower() if values else ""), count, row, pos
    raise InvalidScan(f"{path.name} is not a PCD file (no 'POINTS N' ... 'DATA' header)")


def _expected_points(path: Path) -> int:
    """Points announced by the header; raises InvalidScan when the file is visibly truncated.

    open3d fills the records a truncated file lacks with zeros or leftovers and only prints a
    warning, so the record count is checked here against the file's size or its lines.
    """
    if path.suffix.lower() == ".ply":
        fmt, count, row, header_len = _ply_header(path)
        binary = fmt.startswith("binary")
    else:
        fmt, count, row, header_len = _pcd_header(path)
        binary = fmt == "binary"
        if fmt not in ("ascii", "binary"):
            return count  # binary_compressed: open3d checks the compressed sizes itself
    if binary and row:
        size = path.stat().st_size
        if size < header_len + count * row:
            raise InvalidScan(
                f"{path.name} is truncated ({size} bytes; the header announces {count} points)"
            )
    elif not binary and _data_lines(path, header_len) < count:
        raise InvalidScan(f"{path.name} is truncated (fewer records than the {count} announced)")
    return count


def load_point_cloud(path: PathLike, *, point_volume_mm3: float | None = None) -> PointCloud:
    """Load a ready point cloud (``.ply`` or ``.pcd``) via open3d.

    Parameters
    ----------
    path : str or path-like
    point_volume_mm3 : float, optional
        The volume one point stands for (spec section 5's ``v_point``), > 0.

    Returns
    -------
    PointCloud
        ``points_mm`` float32 (N, 3) in mm as stored; ``weights`` from a ``weights``
        attribute when the file has one (as :func:`write_point_cloud` writes), else None.

    Raises
    ------
    InvalidScan
        A nonexistent, empty, truncated or unreadable file, no points, NaN coordinates.
    """
    import open3d as o3d

    p = Path(path)
    if point_volume_mm3 is not None and not (
        math.isfinite(point_volume_mm3) and point_volume_mm3 > 0
    ):
        raise InvalidScan(f"point_volume_mm3 must be finite and > 0, got {point_volume_mm3!r}")
    if not p.is_file():
        raise InvalidScan(f"point cloud file does not exist: {p.name!r}")
    if p.suffix.lower() not in _CLOUD_SUFFIXES:
        raise InvalidScan(f"{p.name}: a point cloud must be .ply or .pcd")
    if p.stat().st_size == 0:
        raise InvalidScan(f"{p.name} is an empty file")
    expected = _expected_points(p)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.t.io.read_point_cloud(p)
    if "positions" not in pc.point or pc.is_empty():
        raise InvalidScan(f"{p.name} holds no readable points (empty, truncated or corrupt)")
    points = np.ascontiguousarray(pc.point.positions.numpy(), dtype=np.float32).reshape(-1, 3)
    if points.shape[0] != expected:
        raise InvalidScan(
            f"{p.name} is truncated: the header announces {expected} points, {points.shape[0]} read"
        )
    if not np.isfinite(points).all():
        raise InvalidScan(f"{p.name} has NaN or infinite coordinates")
    weights = None
    if "weights" in pc.point:
        weights = np.ascontiguousarray(pc.point.weights.numpy(), dtype=np.float32).reshape(-1)
        if weights.shape[0] != points.shape[0] or not np.isfinite(weights).all():
            raise InvalidScan(f"{p.name}: weights must be one finite number per point")
    return PointCloud(points_mm=points, weights=weights, point_volume_mm3=point_volume_mm3)


def write_point_cloud(cloud: PointCloud, path: PathLike, *, ascii: bool = False) -> None:
    """Write a cloud as ``.ply`` or ``.pcd``, weights as a ``weights`` attribute.

    Parameters
    ----------
    cloud : PointCloud
        Non-empty; coordinates stored as float32 mm.
    path : str or path-like
        Ending in ``.ply`` or ``.pcd``.
    ascii : bool
        Text records instead of binary (larger, but readable).
    """
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() not in _CLOUD_SUFFIXES:
        raise InvalidScan(f"{p.name}: a point cloud is written as .ply or .pcd")
    if cloud.n_points == 0:
        raise InvalidScan("the point cloud is empty; nothing to write")
    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor.from_numpy(
        np.ascontiguousarray(cloud.points_mm, dtype=np.float32).reshape(-1, 3)
    )
    if cloud.weights is not None:
        pc.point.weights = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(cloud.weights, dtype=np.float32).reshape(-1, 1)
        )
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        ok = o3d.t.io.write_point_cloud(p, pc, write_ascii=ascii)
    if not ok:
        raise InvalidScan(f"could not write the point cloud to {p.name}")


def sniff(path: Path, head: bytes) -> bool:
    return head.startswith(b"ply")
