"""A real uvicorn serving ``create_app(make_settings(data_dir))`` on 127.0.0.1, in a subprocess.

The parent binds a free loopback port and hands the listening socket to the child, so there is
no window in which another process could take the port. ``start`` waits until ``/api/health``
answers; ``stop`` asks uvicorn to shut down (SIGINT: the lifespan drains the run writer) or, with
``kill=True``, kills the process as a crash would. The child's output goes to a log file whose
tail is quoted when the server fails to start.

Also the client's side of a live run: :func:`plan_simulation` rebuilds a phantom plan's
simulation in the calling process, :func:`plan_stream` dresses it as a sensor stream
(:func:`services.wrench_sim.simulate_wrench`), :func:`batch_text` makes the messages.

Used by the real-server fixtures of ``tests/app/conftest.py`` (``test_live_uvicorn.py``,
``test_durability.py``, ``test_stream_faults.py``, ``test_load.py``, ``test_fuzz.py``) and
``bench/bench_live.py``::

    with LiveServer(tmp_path) as server:
        httpx.get(server.url("/api/health"))
        server.ws_url(f"/api/plans/{plan_id}/live")   # ws://127.0.0.1:PORT/...?token=...

Run as ``python -m tests.app.uvicorn_server --data-dir D --fd N [--settings JSON] [--timing]``
(:class:`LiveServer` runs ``tests.app.uvicorn_child``, the same with the compute pool's
forkserver started before the app is imported, ~3 s sooner up); ``--timing`` sets
``app.state.live_timing`` so every live answer carries ``server_ms``, the time from the
message's arrival to its answer.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

from services.force import SimulationResult
from services.recognizer import Sample
from services.wrench_sim import simulate_wrench
from tests.app.conftest import AUTH, TOKEN

REPO_ROOT = Path(__file__).resolve().parents[2]
__all__ = [
    "AUTH",
    "TOKEN",
    "LiveServer",
    "ServerFailed",
    "batch_text",
    "plan_simulation",
    "plan_stream",
    "sample_json",
    "send_windowed",
]


class ServerFailed(RuntimeError):
    """The uvicorn subprocess did not come up (the message quotes its log)."""


class LiveServer:
    """One uvicorn process on a free loopback port; a context manager.

    Parameters
    ----------
    data_dir : Path
        The app's data directory (SQLite file, scans); reuse it to restart on the same data.
    settings : dict, optional
        Extra keyword arguments of ``make_settings`` (for example ``{"watch_hz": 20}``).
    timing : bool
        Add ``server_ms`` to every live answer (``app.state.live_timing``).
    """

    def __init__(
        self, data_dir: Path, *, settings: dict[str, Any] | None = None, timing: bool = False
    ) -> None:
        self.data_dir = Path(data_dir)
        self.settings = dict(settings or {})
        self.timing = timing
        self.port = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self._log = tempfile.NamedTemporaryFile(
            prefix="bonedrill-uvicorn-", suffix=".log", delete=False
        )
        self.log_path = Path(self._log.name)

    # --- addresses -----------------------------------------------------------------------

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def ws_url(self, path: str, **query: str) -> str:
        """``ws://`` address of ``path`` with the token (and the other query items)."""
        return f"ws://127.0.0.1:{self.port}{path}?" + urlencode({"token": TOKEN, **query})

    # --- lifecycle -----------------------------------------------------------------------

    def start(self, *, timeout_s: float = 60.0) -> LiveServer:
        if self.proc is not None:
            raise RuntimeError("the server is running already")
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        sock.listen(1024)
        self.port = sock.getsockname()[1]
        cmd = [
            sys.executable,
            "-m",
            "tests.app.uvicorn_child",  # _serve, after starting the pool's forkserver
            "--data-dir",
            str(self.data_dir),
            "--fd",
            str(sock.fileno()),
            "--settings",
            json.dumps(self.settings),
        ]
        if self.timing:
            cmd.append("--timing")
        env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
        try:
            self.proc = subprocess.Popen(
                cmd,
                cwd=REPO_ROOT,
                env=env,
                pass_fds=(sock.fileno(),),
                stdout=self._log,
                stderr=subprocess.STDOUT,
            )
        finally:
            sock.close()  # the child holds its own copy
        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                code = self.proc.returncode
                raise ServerFailed(f"uvicorn exited with {code}:\n{self.log_tail()}")
            try:
                with urllib.request.urlopen(self.url("/api/health"), timeout=2) as r:
                    if r.status == 200:
                        return self
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            if time.monotonic() > deadline:
                self.stop(kill=True)
                raise ServerFailed(
                    f"/api/health did not answer in {timeout_s} s:\n{self.log_tail()}"
                )
            time.sleep(0.05)

    def stop(self, *, kill: bool = False, timeout_s: float = 20.0) -> int | None:
        """Shut the server down (SIGINT, graceful) or kill it (SIGKILL); the exit code."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL if kill else signal.SIGINT)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        return proc.returncode

    def log_tail(self, n_chars: int = 4000) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")[-n_chars:]

    def close(self) -> None:
        self.stop()
        self._log.close()
        self.log_path.unlink(missing_ok=True)

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- the client's side: a plan's wrench stream, as messages -------------------------------


def sample_json(s: Sample) -> dict[str, Any]:
    """A sample as the live endpoint takes it (spec section 10)."""
    return {"t": s.t_s, "depth_mm": s.depth_mm, "wrench": list(s.wrench)}


def batch_text(samples: Sequence[Sample]) -> str:
    """One message holding ``samples`` (a single sample is sent as itself)."""
    if len(samples) == 1:
        return json.dumps(sample_json(samples[0]))
    return json.dumps({"samples": [sample_json(s) for s in samples]})


async def send_windowed(
    ws: Any,
    samples: Sequence[Sample],
    *,
    batch: int = 10,
    window: int = 8,
    timeout_s: float = 120.0,
    check: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Stream ``samples`` in messages of ``batch``, ``window`` of them in flight (as fast as the
    server answers, without waiting for each answer); the answers, in order. ``check`` is
    called on every answer as it arrives."""
    texts = [batch_text(samples[i : i + batch]) for i in range(0, len(samples), batch)]
    credit = asyncio.Semaphore(window)
    answers: list[dict[str, Any]] = []

    async def reader() -> None:
        while len(answers) < len(texts):
            a = json.loads(await ws.recv())
            if check is not None:
                check(a)
            answers.append(a)
            credit.release()

    task = asyncio.create_task(reader())
    for text in texts:
        await credit.acquire()
        await ws.send(text)
    await asyncio.wait_for(task, timeout_s)
    return answers


def plan_simulation(phantom: dict[str, Any], plan: dict[str, Any]) -> SimulationResult:
    """The simulation of a stored plan on a phantom scan, rebuilt here exactly as the server does.

    ``phantom`` is the body that made the scan (``POST /api/scans/phantom``), ``plan`` the plan
    as ``GET /api/plans/{id}`` returns it.
    """
    from app import plans, schemas
    from services.path import CloudIndex
    from services.phantom import PhantomSpec, make_phantom
    from services.scan import volume_to_cloud

    ph = make_phantom(PhantomSpec(**phantom))
    params = schemas.PlanParams.model_validate(
        {k: plan[k] for k in schemas.PlanParams.model_fields}
    )
    return plans.run_simulation(CloudIndex(volume_to_cloud(ph.volume)), params)


def plan_stream(result: SimulationResult, plan: dict[str, Any], *, seed: int = 0) -> list[Sample]:
    """The wrench simulator's stream over ``result`` on the plan's sensor axis (spec section 9)."""
    ax = plan["recognition"]["axis_sensor"]
    return list(simulate_wrench(result, seed=seed, axis_sensor=(ax[0], ax[1], ax[2])))


def _serve() -> None:
    """The child: build the app on the inherited socket and run uvicorn until SIGINT."""
    import uvicorn

    from app.main import create_app
    from tests.app.conftest import make_settings

    ap = argparse.ArgumentParser()
    ap.add_argument("--data-dir", type=Path, required=True)
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--settings", default="{}")
    ap.add_argument("--timing", action="store_true")
    args = ap.parse_args()
    app = create_app(make_settings(args.data_dir, **json.loads(args.settings)))
    app.state.live_timing = args.timing
    config = uvicorn.Config(app, log_level="warning", lifespan="on", timeout_graceful_shutdown=10)
    uvicorn.Server(config).run(sockets=[socket.socket(fileno=args.fd)])


if __name__ == "__main__":
    _serve()
