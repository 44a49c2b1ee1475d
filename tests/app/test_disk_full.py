"""A disk that fills mid-run, for real: the database on a small tmpfs (issue 14, item 4).

The server's SQLite database lives on a tmpfs of a few MiB; the data directory (scans) does
not. A filler file leaves only a little space free, so the run's commits fail with "database
or disk is full" partway through cortex 1. The robot must be told at once (a STOP whose
reason starts "storage failed"); after space is freed, a resume from ``stored_through + 1``
continues the same run, and what the database holds is exactly what was acknowledged as
stored, then the rest: no sample lost, none stored twice, none half written.

Mounting a tmpfs needs root (CAP_SYS_ADMIN); elsewhere the module is skipped, saying so. The
raising-sink version of the same story (no root needed) is in ``test_live_control.py``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import subprocess
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import httpx
import pytest
from websockets.asyncio.client import connect

from services.recognizer import Sample
from tests.app.conftest import wait_until
from tests.app.uvicorn_server import LiveServer, plan_simulation, plan_stream, send_windowed

PHANTOM = {"seed": 4, "lateral_mm": 5.0}
TMPFS_BYTES = 32 * 2**20
FREE_BYTES = 96 * 2**10
"""Left free by the filler: room for a few hundred samples' rows, far fewer than the run's."""
BATCH = 20


def _mount_tmpfs(where: Path, size_bytes: int) -> str | None:
    """Mount a tmpfs at ``where``; None when done, else why it could not be."""
    if os.geteuid() != 0:
        return "mounting a tmpfs needs root"
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        check=False,
    )
    return None if r.returncode == 0 else f"mount -t tmpfs failed: {r.stderr.strip()}"


@pytest.fixture(scope="module")
def tmpfs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    where = tmp_path_factory.mktemp("tmpfs")
    why = _mount_tmpfs(where, TMPFS_BYTES)
    if why is not None:
        pytest.skip(f"no small file system to fill: {why}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.fixture(scope="module")
def server(live_server_factory: Callable[..., LiveServer], tmpfs: Path) -> LiveServer:
    return live_server_factory(
        settings={"database_url": f"sqlite:///{tmpfs / 'bonedrill.sqlite3'}"}
    )


def _fill(fs: Path, *, leave_bytes: int) -> Path:
    """A file taking all of ``fs``'s space but ``leave_bytes``."""
    filler = fs / "filler.bin"
    with filler.open("wb", buffering=0) as f:
        block = b"\0" * 2**16
        with contextlib.suppress(OSError):
            while True:
                f.write(block)
    # Whatever is left over after the write failed, then give back exactly leave_bytes.
    st = os.statvfs(fs)
    assert st.f_bavail * st.f_frsize < 2**16
    size = filler.stat().st_size
    os.truncate(filler, max(0, size - leave_bytes))
    return filler


def _write_fails(fs: Path) -> bool:
    try:
        (fs / "probe").write_bytes(b"\0" * (2 * FREE_BYTES))
    except OSError as exc:
        return exc.errno == errno.ENOSPC
    finally:
        with contextlib.suppress(OSError):
            (fs / "probe").unlink()
    return False


def _run(http: httpx.Client, run_id: str) -> dict[str, Any]:
    r = http.get(f"/api/runs/{run_id}", params={"wrench": "true"})
    assert r.status_code == 200, r.text
    return r.json()


def _assert_stored_exactly(run: dict[str, Any], samples: Sequence[Sample], n: int) -> None:
    assert run["stored_through"] == n - 1
    assert run["samples"]["t_s"] == [s.t_s for s in samples[:n]]
    assert run["samples"]["wrench"] == [list(s.wrench) for s in samples[:n]]


@pytest.mark.timing  # a real server and a real full disk (no real-time pacing, no bound on time)
def test_a_full_disk_stops_the_run_and_after_space_is_freed_the_resume_stores_exactly_the_rest(
    server: LiveServer,
    http: httpx.Client,
    make_live_plan: Callable[..., dict[str, Any]],
    tmpfs: Path,
) -> None:
    plan = make_live_plan(PHANTOM, stall_timeout_s=10.0)
    samples = plan_stream(plan_simulation(PHANTOM, plan), plan)
    assert len(samples) > 5000
    url = server.ws_url(f"/api/plans/{plan['id']}/live")
    head = 1000

    async def first_part() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        async with connect(url, compression=None, max_queue=None) as ws:
            before = await send_windowed(ws, samples[:head], batch=BATCH, window=4)
            # the first 1000 committed before the disk fills (the run's row is now stored)
            _run(http, before[-1]["run_id"])
            filler_holder.append(_fill(tmpfs, leave_bytes=FREE_BYTES))
            after = await send_windowed(ws, samples[head:], batch=BATCH, window=4)
            return before, after

    filler_holder: list[Path] = []
    before, after = asyncio.run(first_part())
    run_id = before[-1]["run_id"]
    assert _write_fails(tmpfs)  # the file system really is full
    stops = [a for a in after if a.get("stop")]
    assert stops, "the run went on although its samples could not be stored"
    first_stop = stops[0]
    assert first_stop["reason"].startswith("storage failed"), first_stop
    # the robot was told while it still drilled: long before the end of the stream
    assert first_stop["n_samples"] < len(samples) - 1000
    acked = max(a["stored_through"] for a in before + after)
    assert head - 1 <= acked < first_stop["n_samples"]
    assert all(a["stop"] for a in after[after.index(first_stop) :])  # it stays stopped

    # While the disk is full the stored run is exactly the acknowledged prefix; once space is
    # freed the server stores the stop it could not store then, with its reason (no resume).
    during = _run(http, run_id)
    _assert_stored_exactly(during, samples, acked + 1)
    # the run says what it recognized but could not store
    assert during["gaps"][0][0] == acked + 1
    assert during["gaps"][-1][1] == during["n_samples"] - 1
    filler_holder[0].unlink()
    run: dict[str, Any] = wait_until(
        lambda: (r := _run(http, run_id))["stop"] and r,
        timeout_s=30,
        what="the stop stored once space is free",
        poll_s=0.2,
    )
    _assert_stored_exactly(run, samples, acked + 1)
    assert run["reason"] == first_stop["reason"]
    assert run["reason"].startswith("storage failed")
    assert f"stored through {acked}" in run["reason"]

    async def resume() -> list[dict[str, Any]]:
        async with connect(
            server.ws_url(f"/api/plans/{plan['id']}/live", run_id=run_id),
            compression=None,
            max_queue=None,
        ) as ws:
            return await send_windowed(ws, samples[acked + 1 :], batch=BATCH, window=4)

    rest = asyncio.run(resume())
    assert max(a["stored_through"] for a in rest) >= acked  # never goes back
    assert all("error" not in a for a in rest), next(a for a in rest if "error" in a)
    assert rest[0]["n_samples"] == min(acked + 1 + BATCH, len(samples))
    assert rest[-1]["n_samples"] == len(samples)
    final = _run(http, run_id)
    _assert_stored_exactly(final, samples, len(samples))
    assert final["n_samples"] == len(samples)
    assert final["gaps"] == []
    assert final["stop"] is True
    assert final["reason"].startswith("storage failed")  # the run's first stop stays its reason
    # stored once, by the retry (the resume did not store it again), and first; the resumed
    # stream's recognizer then reached the planned layer and its stop is recorded after it
    stops = [t["reason"] for t in final["transitions"] if t["kind"] == "stop"]
    assert stops[0] == final["reason"]
    assert stops.count(final["reason"]) == 1
    assert all(str(r).startswith("reached ") for r in stops[1:]), stops
