"""Slowloris on a real uvicorn: many half-sent requests, and the health check still answers.

The server runs in a subprocess whose open-file limit is 256, with the options of
``bonedrill serve`` (``app.serving.uvicorn_options``) but a 2 s header deadline and at most 50
connections sending headers, and no compute pool (the attack and the health check never reach
one; its start is ~4 s of each server's). 400 clients each send a request line and one header,
then nothing. The control run is plain uvicorn with the same file limit: there the same attack
leaves the health check unanswered, so the test shows the guard is what keeps it answering.
"""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.serving import ServerLimits, guarded_protocol, uvicorn_options

REPO_ROOT = Path(__file__).resolve().parents[2]
N_ATTACKERS = 400
FD_LIMIT = 256
LIMITS = ServerLimits(header_timeout_s=2.0, max_pending=50)

CHILD = """
import json, resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, ({fd}, {fd}))
import uvicorn
from app.main import create_app
from app.serving import ServerLimits, uvicorn_options
from tests.app.conftest import make_settings
app = create_app(make_settings(__import__("pathlib").Path(sys.argv[1]), compute_workers=0))
opts = uvicorn_options(ServerLimits(**json.loads(sys.argv[2]))) if sys.argv[2] != "plain" else {{}}
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[3]), log_level="warning", **opts)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _server(tmp_path: Path, limits: ServerLimits | None) -> Iterator[str]:
    port = _free_port()
    arg = "plain" if limits is None else json.dumps(limits.__dict__)
    log = (tmp_path / "server.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD.format(fd=FD_LIMIT), str(tmp_path / "data"), arg, str(port)],
        cwd=REPO_ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{base}/api/health", timeout=1).status_code == 200:
                    break
            assert proc.poll() is None, (tmp_path / "server.log").read_text()[-3000:]
            time.sleep(0.1)
        else:
            raise AssertionError("the server did not start")
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def _half_sent(port: int, n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        s = socket.socket()
        s.settimeout(5)
        try:
            s.connect(("127.0.0.1", port))
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        except OSError:
            s.close()
            continue
        out.append(s)
    return out


def _closed_by_server(s: socket.socket) -> bool:
    s.settimeout(0.01)
    try:
        return s.recv(1) == b""
    except TimeoutError:
        return False
    except OSError:
        return True


def _attack(base: str) -> tuple[int | None, list[socket.socket]]:
    port = int(base.rsplit(":", 1)[1])
    socks = _half_sent(port, N_ATTACKERS)
    try:
        status = httpx.get(f"{base}/api/health", timeout=8).status_code
    except httpx.HTTPError:
        status = None
    return status, socks


@pytest.mark.slow
@pytest.mark.timing  # header deadlines on the real clock, with seconds of margin
def test_half_sent_requests_do_not_starve_the_health_check(tmp_path: Path) -> None:
    with _server(tmp_path, LIMITS) as base:
        status, socks = _attack(base)
        try:
            assert status == 200, "the health check did not answer under slowloris"
            open_now = sum(not _closed_by_server(s) for s in socks)
            assert open_now <= LIMITS.max_pending, open_now
            time.sleep(LIMITS.header_timeout_s + 1.0)
            still = sum(not _closed_by_server(s) for s in socks)
            assert still == 0, f"{still} half-sent connections outlived the header deadline"
            # a well-behaved client on a kept-alive connection is unaffected
            with httpx.Client(timeout=5) as c:
                assert [c.get(f"{base}/api/health").status_code for _ in range(3)] == [200] * 3
        finally:
            for s in socks:
                s.close()


@pytest.mark.slow
@pytest.mark.timing  # header deadlines on the real clock, with seconds of margin
def test_control_plain_uvicorn_is_starved_by_the_same_attack(tmp_path: Path) -> None:
    with _server(tmp_path, None) as base:
        status, socks = _attack(base)
        try:
            assert status is None, "plain uvicorn answered: the attack is too small to show"
        finally:
            for s in socks:
                s.close()


def test_guarded_protocol_refuses_nonsense_limits() -> None:
    with pytest.raises(ValueError, match="header_timeout_s"):
        guarded_protocol(0.0, 10)
    with pytest.raises(ValueError, match="max_pending"):
        guarded_protocol(1.0, 0)
    opts = uvicorn_options(LIMITS)
    assert opts["limit_concurrency"] == LIMITS.limit_concurrency
    assert opts["timeout_keep_alive"] == LIMITS.timeout_keep_alive_s


def test_serve_help_shows_the_limits_and_their_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["serve", "--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    d = ServerLimits()
    for flag, default in (
        ("--header-timeout", d.header_timeout_s),
        ("--max-pending", d.max_pending),
        ("--limit-concurrency", d.limit_concurrency),
        ("--timeout-keep-alive", d.timeout_keep_alive_s),
    ):
        assert flag in out
        assert f"(default: {default})" in out, flag
