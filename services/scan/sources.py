"""Where a scan's bytes come from: one file, a folder of files or a zip of files.

Zip archives are read member by member in memory, never extracted; members with absolute or
``..`` paths make the whole archive refused, and declared sizes are checked against
decompression bombs before anything is inflated.
"""

from __future__ import annotations

import io
import re
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, Any, Literal

import numpy as np

from services.errors import InvalidScan
from services.scan.volume import FrameSource, _check_expansion

_ZIP_MAGIC = b"PK\x03\x04"
#: Largest total uncompressed size of a zip of slices (guards against zip bombs).
_MAX_ZIP_BYTES = 16 * 2**30


_TIFF_SUFFIXES = (".tif", ".tiff")


_IGNORED_SUFFIXES = frozenset(
    {".txt", ".md", ".json", ".xml", ".csv", ".log", ".ini", ".htm", ".html", ".pdf", ".db"}
)


@dataclass(frozen=True)
class Member:
    """One file of a folder or zip: a display name and a way to open it (binary, readable)."""

    name: str
    open: Callable[[], IO[bytes]]


@dataclass(frozen=True)
class Loaded:
    """What a reader found in a file (spacing/origin None when the file does not say)."""

    data: np.ndarray
    spacing_mm: tuple[float, float, float] | None = None
    origin_mm: tuple[float, float, float] | None = None
    units: Literal["raw", "HU"] = "raw"
    #: Unit vectors, as columns, of the image x, y and z axes in patient LPS (None: unknown).
    directions_lps: np.ndarray | None = None
    #: Patient LPS position of voxel (0, 0, 0)'s centre, mm (with ``directions_lps``).
    corner_lps_mm: np.ndarray | None = None
    frame_source: FrameSource = "assumed"
    warnings: tuple[str, ...] = ()


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _ignored(name: str) -> bool:
    parts = PurePosixPath(name).parts
    base = parts[-1] if parts else name
    return (
        base.startswith(".")
        or "__MACOSX" in parts
        or base.upper() == "DICOMDIR"
        or PurePosixPath(base).suffix.lower() in _IGNORED_SUFFIXES
    )


def _is_tiff_name(name: str) -> bool:
    return name.lower().endswith(_TIFF_SUFFIXES)


def _file_opener(path: Path) -> Callable[[], IO[bytes]]:
    def open_file() -> IO[bytes]:
        return path.open("rb")

    return open_file


def _folder_members(folder: Path) -> list[Member]:
    files = [p for p in folder.rglob("*") if p.is_file()]
    return [Member(name=p.relative_to(folder).as_posix(), open=_file_opener(p)) for p in files]


def _unsafe_member_name(name: str) -> bool:
    norm = name.replace("\\", "/")
    return (
        norm.startswith("/")
        or re.match(r"^[A-Za-z]:", norm) is not None
        or ".." in PurePosixPath(norm).parts
    )


def _zip_members(zf: zipfile.ZipFile, what: str) -> list[Member]:
    infos = zf.infolist()
    for info in infos:
        if _unsafe_member_name(info.filename):
            raise InvalidScan(
                f"{what} has a member with an unsafe path {info.filename!r} (absolute or with "
                "'..'); refused"
            )
    files = [i for i in infos if not i.is_dir()]
    total = sum(i.file_size for i in files)
    if total > _MAX_ZIP_BYTES:
        raise InvalidScan(f"{what} unpacks to {total / 2**30:.1f} GiB; at most 16 GiB accepted")
    _check_expansion(total, sum(i.compress_size for i in files), what)
    for i in files:
        _check_expansion(i.file_size, i.compress_size, f"{what}: member {i.filename!r}")

    def opener(info: zipfile.ZipInfo) -> Callable[[], IO[bytes]]:
        def read() -> IO[bytes]:
            try:
                # In chunks: one zf.read() inflates up to 2 GiB in a single call before it
                # cuts the data to the member's declared size, whatever the header says.
                buf = io.BytesIO()
                with zf.open(info) as fh:
                    while chunk := fh.read(1 << 20):
                        buf.write(chunk)
                buf.seek(0)
                return buf
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
                raise InvalidScan(
                    f"{what}: member {info.filename!r} is truncated or corrupt ({exc})"
                ) from exc
            except (NotImplementedError, RuntimeError) as exc:
                raise InvalidScan(
                    f"{what}: member {info.filename!r} cannot be read ({exc})"
                ) from exc

        return read

    return [Member(name=i.filename, open=opener(i)) for i in files]


def _read_head(path: Path, n: int = 512) -> bytes:
    with path.open("rb") as fh:
        return fh.read(n)
