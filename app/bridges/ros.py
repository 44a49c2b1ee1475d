"""Recorded wrenches from ROS: bags (ROS 1 ``.bag``, ROS 2 folders, ``.db3``/``.mcap``) and CSV.

A recording is a ``geometry_msgs/WrenchStamped`` topic (force N, torque N m, in the sensor
frame given by ``header.frame_id``), optionally with a depth topic (``std_msgs/Float64`` or
``Float32``: the tip depth along the plan's path, mm unless ``depth_scale`` says otherwise).

Choices fixed here:

- **Time.** Each sample's time is its ``header.stamp``; a zero stamp (publishers that leave
  it unset) falls back to the time the bag recorded the message. Samples are sorted by time,
  a repeated time keeps the first sample, and ``t_s`` counts from the first sample (``t0_s``
  keeps the absolute epoch time).
- **Depth.** A depth topic is interpolated linearly at the times the bag received the wrenches
  (Float messages carry no stamp); samples outside its
  time span get NaN (no depth: the recognizer integrates the feed there).
- **CSV.** ``rostopic echo -b file.bag -p /topic`` output (header ``%time,field.header.seq,
  field.header.stamp,field.header.frame_id,field.wrench.force.x,...``; times in integer ns)
  and this project's wrench log ``t_s,depth_mm,fx,fy,fz,tx,ty,tz``.
- **Uploads.** A ROS 2 bag folder is uploaded as a ``.zip`` of it (``metadata.yaml`` and its
  storage files); members with absolute or ``..`` paths, a corrupt archive (bad CRC, truncated)
  or a decompression bomb (the scan loader's guard) make the archive refused with a 400.
"""

from __future__ import annotations

import csv
import io
import math
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from services.errors import DomainError, InvalidScan
from services.recognizer import Sample, tare_bias_n
from services.scan import check_zip_listing

__all__ = [
    "BAG_SUFFIXES",
    "CSV_SUFFIXES",
    "InvalidArchive",
    "InvalidRecording",
    "WrenchRecording",
    "read_recording",
    "read_wrench_bag",
    "read_wrench_csv",
    "samples_of",
    "thrust_curve",
]

WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"
DEPTH_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32")
BAG_SUFFIXES = (".bag", ".db3", ".mcap", ".zip")
CSV_SUFFIXES = (".csv", ".txt")

ROSTOPIC_HEADER = (
    "%time",
    "field.header.seq",
    "field.header.stamp",
    "field.header.frame_id",
    "field.wrench.force.x",
    "field.wrench.force.y",
    "field.wrench.force.z",
    "field.wrench.torque.x",
    "field.wrench.torque.y",
    "field.wrench.torque.z",
)
WRENCH_LOG_HEADER = ("t_s", "depth_mm", "fx", "fy", "fz", "tx", "ty", "tz")
MAX_ABS_WRENCH = 1e6
"""Largest accepted force (N) or torque (N m) component, as the live endpoint's."""
MAX_ABS_DEPTH_MM = 1e6
"""Largest accepted |depth| (mm)."""


class InvalidRecording(DomainError):
    """A bag or CSV recording that holds no usable wrench topic (mapped to 422)."""


@dataclass(frozen=True)
class WrenchRecording:
    """A recorded wrench stream.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Sample times (s) from the first sample, strictly increasing.
    wrench : ndarray, shape (n, 6)
        ``(fx, fy, fz, tx, ty, tz)`` in the sensor frame (N, N m).
    depth_mm : ndarray, shape (n,) or None
        Tip depth (mm) from a depth topic or column, NaN where unknown; None without one.
    t0_s : float
        Absolute time of the first sample (s since the epoch; 0 when the source has none).
    frame_id : str or None
        The sensor frame of the messages (the first message's ``header.frame_id``).
    topic : str
        The topic read ("" for a CSV file without one).
    """

    t_s: np.ndarray
    wrench: np.ndarray
    depth_mm: np.ndarray | None
    t0_s: float
    frame_id: str | None
    topic: str

    @property
    def n(self) -> int:
        return int(self.t_s.size)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if self.n else 0.0


def _finish(
    t_abs: np.ndarray,
    wrench: np.ndarray,
    depth: np.ndarray | None,
    *,
    frame_id: str | None,
    topic: str,
    what: str,
) -> WrenchRecording:
    if t_abs.size == 0:
        raise InvalidRecording(f"{what} holds no wrench sample")
    if not (np.all(np.isfinite(t_abs)) and np.all(np.isfinite(wrench))):
        raise InvalidRecording(f"{what} has non-finite times or wrench values")
    if np.max(np.abs(wrench)) > MAX_ABS_WRENCH:
        raise InvalidRecording(
            f"{what} has a wrench component beyond +-{MAX_ABS_WRENCH:g} N (or N m): "
            "not a drilling sensor's reading (wrong units?)"
        )
    if depth is not None and np.any(
        np.isinf(depth) | (np.abs(np.nan_to_num(depth)) > MAX_ABS_DEPTH_MM)
    ):
        raise InvalidRecording(f"{what} has a depth beyond +-{MAX_ABS_DEPTH_MM:g} mm")
    order = np.argsort(t_abs, kind="stable")
    t_abs, wrench = t_abs[order], wrench[order]
    depth = None if depth is None else depth[order]
    keep = np.ones(t_abs.size, dtype=bool)
    keep[1:] = np.diff(t_abs) > 0
    t_abs, wrench = t_abs[keep], wrench[keep]
    depth = None if depth is None else depth[keep]
    # Integer ns (bags, rostopic CSV) are made relative before the float conversion: a float
    # of an epoch time in s keeps only ~0.2 us.
    if np.issubdtype(t_abs.dtype, np.integer):
        t0 = float(t_abs[0]) * 1e-9
        t_rel = (t_abs - t_abs[0]).astype(np.float64) * 1e-9
    else:
        t0 = float(t_abs[0])
        t_rel = t_abs - t_abs[0]
    return WrenchRecording(
        t_s=t_rel,
        wrench=np.ascontiguousarray(wrench, dtype=np.float64),
        depth_mm=depth,
        t0_s=t0,
        frame_id=frame_id,
        topic=topic,
    )


# --- bags ----------------------------------------------------------------------------------


class InvalidArchive(InvalidRecording, InvalidScan):
    """A zipped bag that cannot be unpacked: not a zip, corrupt, unsafe or a bomb (400)."""


def _safe_extract(archive: Path, into: Path) -> Path:
    """Extract a zipped ROS 2 bag folder; the folder that holds ``metadata.yaml``.

    Before anything is written, the members' paths are checked (no absolute or ``..`` path)
    and their declared sizes go through the scan loader's decompression-bomb guard (the same
    :data:`services.scan.MAX_EXPANSION` rule as a zipped scan) and its total cap. zipfile
    never inflates a member past its declared size, and checks each member's CRC.
    """
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as exc:
        raise InvalidArchive(f"{archive.name!r} is not a readable zip archive ({exc})") from None
    with zf:
        try:
            check_zip_listing(zf, f"the zipped bag {archive.name!r}")
        except InvalidScan as exc:
            raise InvalidArchive(str(exc)) from None
        try:
            zf.extractall(into)
        except (zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError) as exc:
            # a bad CRC, a truncated member, an unknown compression method
            raise InvalidArchive(f"{archive.name!r} is corrupt: {exc}") from None
    metas = sorted(into.rglob("metadata.yaml"), key=lambda m: len(m.parts))
    if metas:
        return metas[0].parent
    storage = sorted(p for p in into.rglob("*") if p.suffix in (".db3", ".mcap"))
    if storage:
        return storage[0]
    raise InvalidRecording(
        f"{archive.name!r} holds no ROS 2 bag (no metadata.yaml, .db3 or .mcap file)"
    )


def _stamp_ns(header: Any) -> int:
    stamp = header.stamp
    sec = getattr(stamp, "sec", None)
    if sec is None:  # ROS 1 time
        sec = getattr(stamp, "secs", 0) or 0
        nsec = getattr(stamp, "nsecs", 0)
    else:
        nsec = getattr(stamp, "nanosec", 0)
    return int(sec) * 1_000_000_000 + int(nsec)


def _pick_topic(conns: Sequence[Any], topic: str | None, types: Sequence[str], what: str) -> Any:
    found = {c.topic: c for c in conns if c.msgtype in types}
    if topic is not None:
        hit = [c for c in conns if c.topic == topic]
        if not hit:
            raise InvalidRecording(f"the bag has no topic {topic!r} (topics: {sorted(found)})")
        if hit[0].msgtype not in types:
            raise InvalidRecording(
                f"topic {topic!r} carries {hit[0].msgtype}, expected {' or '.join(types)}"
            )
        return hit
    if not found:
        listed = sorted({f"{c.topic} ({c.msgtype})" for c in conns})
        raise InvalidRecording(f"the bag has no {what} topic ({' or '.join(types)}): {listed}")
    if len(found) > 1:
        raise InvalidRecording(f"the bag has several {what} topics {sorted(found)}: name one")
    only = next(iter(found))
    return [c for c in conns if c.topic == only]


def read_wrench_bag(
    path: str | Path,
    *,
    topic: str | None = None,
    depth_topic: str | None = None,
    depth_scale: float = 1.0,
    workdir: str | Path | None = None,
) -> WrenchRecording:
    """Read a WrenchStamped topic (and optionally a depth topic) from a ROS 1 or ROS 2 bag.

    Parameters
    ----------
    path : str or Path
        A ROS 1 ``.bag`` file, a ROS 2 bag folder, a bare ``.db3`` / ``.mcap`` file, or a
        ``.zip`` of a ROS 2 bag folder (extracted into ``workdir``).
    topic : str, optional
        The wrench topic; default the bag's only ``geometry_msgs/WrenchStamped`` topic.
    depth_topic : str, optional
        A ``std_msgs/Float64`` or ``Float32`` topic with the tip depth along the path.
    depth_scale : float
        Multiplies the depth values to give mm (1000 for metres).
    workdir : str or Path, optional
        Where a zip is extracted (needed for ``.zip``).

    Returns
    -------
    WrenchRecording

    Raises
    ------
    InvalidRecording
        Not a bag, no or several wrench topics, an unknown topic, no samples.
    """
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    p = Path(path)
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise InvalidRecording(f"depth_scale must be finite and > 0, got {depth_scale!r}")
    if p.suffix.lower() == ".zip":
        if workdir is None:
            raise InvalidRecording("a zipped bag needs a work directory to be extracted into")
        p = _safe_extract(p, Path(workdir))
    is_ros1 = p.suffix.lower() == ".bag"
    typestore = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.LATEST)
    try:
        with AnyReader([p], default_typestore=typestore) as reader:
            conns = _pick_topic(reader.connections, topic, (WRENCH_TYPE,), "wrench")
            t_list: list[int] = []
            recv_list: list[int] = []
            rows: list[tuple[float, ...]] = []
            frame_id: str | None = None
            for conn, bag_ns, raw in reader.messages(connections=conns):
                msg: Any = reader.deserialize(raw, conn.msgtype)
                t = _stamp_ns(msg.header)
                t_list.append(t if t > 0 else bag_ns)
                recv_list.append(bag_ns)
                f, m = msg.wrench.force, msg.wrench.torque
                rows.append((f.x, f.y, f.z, m.x, m.y, m.z))
                if frame_id is None:
                    frame_id = str(msg.header.frame_id) or None
            depth_t: list[int] = []
            depth_v: list[float] = []
            if depth_topic is not None:
                dconns = _pick_topic(reader.connections, depth_topic, DEPTH_TYPES, "depth")
                for conn, bag_ns, raw in reader.messages(connections=dconns):
                    depth_t.append(bag_ns)
                    value: Any = reader.deserialize(raw, conn.msgtype)
                    depth_v.append(float(value.data))
    except AnyReaderError as exc:
        # rosbags names the file with its full path: keep the server's folders out of it
        why = str(exc).replace(str(p.parent) + "/", "").replace(str(Path(path).parent) + "/", "")
        raise InvalidRecording(f"{Path(path).name!r} is not a readable ROS bag: {why}") from None
    except (KeyError, ValueError, AttributeError) as exc:
        raise InvalidRecording(
            f"{Path(path).name!r}: a message could not be read ({exc})"
        ) from None
    t_abs = np.asarray(t_list, dtype=np.int64)
    wrench = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
    depth = None
    if depth_topic is not None:
        if not depth_t:
            raise InvalidRecording(f"the depth topic {depth_topic!r} has no message")
        dt = np.asarray(depth_t, dtype=np.int64)
        dv = np.asarray(depth_v) * depth_scale
        order = np.argsort(dt, kind="stable")
        dt, dv = dt[order], dv[order]
        # Float messages carry no stamp: line them up by the times the bag received both.
        t_recv = np.asarray(recv_list, dtype=np.int64)
        depth = np.interp(t_recv - dt[0], dt - dt[0], dv, left=np.nan, right=np.nan)
    return _finish(
        t_abs,
        wrench,
        depth,
        frame_id=frame_id,
        topic=str(conns[0].topic),
        what=f"topic {conns[0].topic!r}",
    )


# --- CSV -----------------------------------------------------------------------------------


def _csv_text(src: str | Path | bytes) -> str:
    if isinstance(src, bytes):
        raw = src
    elif isinstance(src, str) and ("\n" in src or "," in src):
        return src
    else:
        try:
            raw = Path(src).read_bytes()
        except OSError as exc:
            raise InvalidRecording(f"cannot read {Path(src).name!r}: {exc.strerror}") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InvalidRecording("the CSV file is not UTF-8 text") from None


def read_wrench_csv(src: str | Path | bytes) -> WrenchRecording:
    """Read ``rostopic echo -p`` CSV of a WrenchStamped topic, or a ``t_s,depth_mm,fx..`` log.

    Parameters
    ----------
    src : str, Path or bytes
        CSV text (a ``str`` with a newline or comma), bytes, or a file path.

    Returns
    -------
    WrenchRecording
        For the rostopic layout: times from ``field.header.stamp`` (``%time`` when the stamp
        is 0), ns to s; no depth. For the wrench log: ``t_s`` as is and its depth column.

    Raises
    ------
    InvalidRecording
        An unknown header, a short row, a cell that is not a number (the line is named).
    """
    text = _csv_text(src)
    reader = csv.reader(io.StringIO(text))
    rows = [(no, r) for no, r in enumerate(reader, start=1) if r and not r[0].startswith("#")]
    if not rows:
        raise InvalidRecording("the CSV file is empty: expected a header and data rows")
    head_no, head = rows[0]
    header = tuple(c.strip().lower() for c in head)
    if header[: len(ROSTOPIC_HEADER)] == ROSTOPIC_HEADER:
        layout = "rostopic"
    elif header == WRENCH_LOG_HEADER:
        layout = "log"
    else:
        raise InvalidRecording(
            f"unknown CSV header on line {head_no} ({','.join(header)[:120]!r}): expected "
            f"rostopic echo -p of a WrenchStamped topic ({','.join(ROSTOPIC_HEADER[:4])},...) "
            f"or {','.join(WRENCH_LOG_HEADER)!r}"
        )
    n = len(rows) - 1
    if n == 0:
        raise InvalidRecording("the CSV file has a header but no data rows")
    t: np.ndarray = np.empty(n, dtype=np.int64 if layout == "rostopic" else np.float64)
    wrench = np.empty((n, 6))
    depth = np.empty(n) if layout == "log" else None
    frame_id: str | None = None
    for k, (no, r) in enumerate(rows[1:]):
        if len(r) < len(header):
            raise InvalidRecording(f"CSV line {no} has {len(r)} cells, expected {len(header)}")
        try:
            if layout == "rostopic":
                stamp = int(r[2])
                t[k] = stamp if stamp > 0 else int(r[0])
                wrench[k] = [float(v) for v in r[4:10]]
                if frame_id is None:
                    frame_id = r[3].strip() or None
            else:
                t[k] = float(r[0])
                depth[k] = float(r[1]) if r[1].strip() else np.nan  # type: ignore[index]
                wrench[k] = [float(v) for v in r[2:8]]
        except ValueError:
            raise InvalidRecording(f"CSV line {no}: a cell is not a number ({r!r:.120})") from None
    return _finish(t, wrench, depth, frame_id=frame_id, topic="", what="the CSV file")


def read_recording(
    path: str | Path,
    *,
    topic: str | None = None,
    depth_topic: str | None = None,
    depth_scale: float = 1.0,
    workdir: str | Path | None = None,
) -> WrenchRecording:
    """A bag or a CSV file, told apart by the suffix (:data:`BAG_SUFFIXES`, ``.csv``)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in CSV_SUFFIXES:
        return read_wrench_csv(p)
    if suffix in BAG_SUFFIXES or p.is_dir():
        return read_wrench_bag(
            p, topic=topic, depth_topic=depth_topic, depth_scale=depth_scale, workdir=workdir
        )
    raise InvalidRecording(
        f"file {p.name!r}: expected a ROS bag ({', '.join(BAG_SUFFIXES)}) or a CSV file"
    )


# --- uses ----------------------------------------------------------------------------------


def _axis(axis_sensor: Sequence[float]) -> np.ndarray:
    a = np.asarray(axis_sensor, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        raise InvalidRecording(f"axis_sensor must be three finite numbers, not zero: {a!r}")
    return a / np.linalg.norm(a)


def thrust_curve(
    rec: WrenchRecording,
    *,
    axis_sensor: Sequence[float],
    feed_mm_s: float,
    start_depth_mm: float,
    start_time_s: float = 0.0,
    tare_s: float = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """The measured thrust against depth, for the material fit (spec section 7).

    Parameters
    ----------
    rec : WrenchRecording
    axis_sensor : 3 floats
        Drill axis in the sensor frame; thrust ``f = F . n``.
    feed_mm_s : float
        Feed speed (mm/s) for samples without a recorded depth.
    start_depth_mm : float
        Depth at ``start_time_s`` for the feed integration (mm).
    start_time_s : float
        Time (s from the first sample) at which the tip was at ``start_depth_mm``.
    tare_s : float
        The mean thrust of the first ``tare_s`` seconds (tip in air) is the bias removed,
        as the recognizer's tare does; 0 keeps the thrust as recorded.

    Returns
    -------
    depth_mm : ndarray, shape (n,)
        Recorded depth where known, else ``start_depth_mm + feed_mm_s (t - start_time_s)``.
    force_n : ndarray, shape (n,)
        Tared thrust (N).
    """
    if not (math.isfinite(feed_mm_s) and feed_mm_s > 0):
        raise InvalidRecording(f"feed_mm_s must be finite and > 0, got {feed_mm_s!r}")
    for name, v in (("start_depth_mm", start_depth_mm), ("start_time_s", start_time_s)):
        if not math.isfinite(v):
            raise InvalidRecording(f"{name} must be finite, got {v!r}")
    if not (math.isfinite(tare_s) and tare_s >= 0):
        raise InvalidRecording(f"tare_s must be finite and >= 0, got {tare_s!r}")
    thrust = rec.wrench[:, :3] @ _axis(axis_sensor)
    if tare_s > 0:
        thrust = thrust - tare_bias_n(rec.t_s, thrust, tare_s)
    depth = start_depth_mm + feed_mm_s * (rec.t_s - start_time_s)
    if rec.depth_mm is not None:
        depth = np.where(np.isfinite(rec.depth_mm), rec.depth_mm, depth)
    return depth, thrust


def samples_of(
    rec: WrenchRecording,
    *,
    use_depth: bool = True,
    feed_mm_s: float | None = None,
    start_depth_mm: float = 0.0,
    start_time_s: float | None = None,
) -> list[Sample]:
    """The recording as live samples (spec section 10) for replaying into the recognizer.

    Depth per sample: the recorded depth when ``use_depth`` and known; else, when
    ``start_time_s`` is given, ``start_depth_mm + feed_mm_s (t - start_time_s)``; else None
    (the recognizer integrates the plan's feed from its start depth).
    """
    if start_time_s is not None and (feed_mm_s is None or not math.isfinite(start_time_s)):
        raise InvalidRecording("start_time_s needs a finite value and the feed speed")
    depth: list[float | None]
    if start_time_s is not None and feed_mm_s is not None:
        depth = (start_depth_mm + feed_mm_s * (rec.t_s - start_time_s)).tolist()
    else:
        depth = [None] * rec.n
    if use_depth and rec.depth_mm is not None:
        for k, d in enumerate(rec.depth_mm.tolist()):
            if math.isfinite(d):
                depth[k] = d
    return [
        Sample(t, d, (w[0], w[1], w[2], w[3], w[4], w[5]))
        for t, d, w in zip(rec.t_s.tolist(), depth, rec.wrench.tolist(), strict=True)
    ]
