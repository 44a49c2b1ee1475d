"""Ready point clouds: ``.ply`` via plyfile, ``.pcd`` via open3d.

PLY goes through plyfile (pure Python on numpy, 150 kB): it reads the records at numpy speed
and raises on a file shorter than its header announces. PCD goes through open3d, which has no
such check (it pads a truncated file with zeros or leftovers and only prints a warning), so
the PCD header is read here and the record count checked against the file's size or lines.
See the README section "Point-cloud files and open3d" for the measurements behind the split.
"""

from __future__ import annotations

import gc
import math
import warnings
from pathlib import Path

import numpy as np

from services.errors import InvalidScan
from services.scan.sources import _read_head
from services.scan.volume import PathLike, PointCloud

_CLOUD_SUFFIXES = (".ply", ".pcd")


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


def _pcd_expected_points(path: Path) -> int:
    """Points the PCD header announces; raises InvalidScan when the file is visibly truncated."""
    fmt, count, row, header_len = _pcd_header(path)
    if fmt not in ("ascii", "binary"):
        return count  # binary_compressed: open3d checks the compressed sizes itself
    if fmt == "binary" and row:
        size = path.stat().st_size
        if size < header_len + count * row:
            raise InvalidScan(
                f"{path.name} is truncated ({size} bytes; the header announces {count} points)"
            )
    elif fmt == "ascii" and _data_lines(path, header_len) < count:
        raise InvalidScan(f"{path.name} is truncated (fewer records than the {count} announced)")
    return count


def _read_ply(p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    # plyfile wraps the stream of an ASCII file in a TextIOWrapper it never closes; it is
    # collected (closing nothing that is still open) as the read returns: keep its
    # ResourceWarning out of the log.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        vertices, problem = _parse_ply(p)
        gc.collect()
    if problem is not None:
        raise InvalidScan(problem)
    assert vertices is not None
    fields = vertices.dtype.names or ()
    if not {"x", "y", "z"} <= set(fields):
        raise InvalidScan(f"{p.name}: PLY vertices need x, y and z (they have {list(fields)})")
    points = np.column_stack([vertices["x"], vertices["y"], vertices["z"]]).astype(np.float32)
    weights = None
    if "weights" in fields:
        weights = np.ascontiguousarray(vertices["weights"], dtype=np.float32)
    return points, weights


def _parse_ply(p: Path) -> tuple[np.ndarray | None, str | None]:
    """The vertex records, or None and why they cannot be read."""
    from plyfile import PlyData, PlyElementParseError, PlyHeaderParseError, PlyParseError

    try:
        with p.open("rb") as fh:
            ply = PlyData.read(fh)
        names = [e.name for e in ply.elements]
        if "vertex" not in names:
            return None, f"{p.name}: PLY file has no 'element vertex' (it has {names})"
        return np.asarray(ply["vertex"].data), None
    except PlyHeaderParseError as exc:
        return None, f"{p.name} is not a PLY file ({exc})"
    except PlyElementParseError as exc:
        return None, f"{p.name} is truncated or corrupt ({exc})"
    except (PlyParseError, ValueError, TypeError, OSError, EOFError, MemoryError) as exc:
        return None, f"{p.name} is not a readable PLY file ({exc})"


def _read_pcd(p: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d

    expected = _pcd_expected_points(p)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pc = o3d.t.io.read_point_cloud(p)
    if "positions" not in pc.point or pc.is_empty():
        raise InvalidScan(f"{p.name} holds no readable points (empty, truncated or corrupt)")
    points = np.ascontiguousarray(pc.point.positions.numpy(), dtype=np.float32).reshape(-1, 3)
    if points.shape[0] != expected:
        raise InvalidScan(
            f"{p.name} is truncated: the header announces {expected} points, {points.shape[0]} read"
        )
    weights = None
    if "weights" in pc.point:
        weights = np.ascontiguousarray(pc.point.weights.numpy(), dtype=np.float32).reshape(-1)
    return points, weights


def load_point_cloud(path: PathLike, *, point_volume_mm3: float | None = None) -> PointCloud:
    """Load a ready point cloud (``.ply`` via plyfile or ``.pcd`` via open3d).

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
    points, weights = _read_ply(p) if p.suffix.lower() == ".ply" else _read_pcd(p)
    if points.shape[0] == 0:
        raise InvalidScan(f"{p.name} holds no points")
    if not np.isfinite(points).all():
        raise InvalidScan(f"{p.name} has NaN or infinite coordinates")
    if weights is not None and (
        weights.shape[0] != points.shape[0] or not np.isfinite(weights).all()
    ):
        raise InvalidScan(f"{p.name}: weights must be one finite number per point")
    return PointCloud(points_mm=points, weights=weights, point_volume_mm3=point_volume_mm3)


def write_point_cloud(cloud: PointCloud, path: PathLike, *, ascii: bool = False) -> None:
    """Write a cloud as ``.ply`` (plyfile) or ``.pcd`` (open3d), weights as ``weights``.

    Parameters
    ----------
    cloud : PointCloud
        Non-empty; coordinates stored as float32 mm.
    path : str or path-like
        Ending in ``.ply`` or ``.pcd``.
    ascii : bool
        Text records instead of binary (larger and, for PLY, much slower: about 10 s per
        100k points; for small exports a human reads).
    """
    p = Path(path)
    if p.suffix.lower() not in _CLOUD_SUFFIXES:
        raise InvalidScan(f"{p.name}: a point cloud is written as .ply or .pcd")
    if cloud.n_points == 0:
        raise InvalidScan("the point cloud is empty; nothing to write")
    pts = np.ascontiguousarray(cloud.points_mm, dtype=np.float32).reshape(-1, 3)
    if p.suffix.lower() == ".ply":
        from plyfile import PlyData, PlyElement

        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if cloud.weights is not None:
            fields.append(("weights", "<f4"))
        rec = np.empty(pts.shape[0], dtype=fields)
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if cloud.weights is not None:
            rec["weights"] = np.asarray(cloud.weights, dtype=np.float32).reshape(-1)
        try:
            PlyData([PlyElement.describe(rec, "vertex")], text=ascii).write(str(p))
        except OSError as exc:
            raise InvalidScan(f"could not write the point cloud to {p.name} ({exc})") from exc
        return
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor.from_numpy(pts)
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
