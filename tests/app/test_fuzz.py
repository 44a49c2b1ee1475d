"""Schemathesis over /openapi.json against a real uvicorn: no 5xx, every answer as documented.

The app runs in a subprocess (:class:`tests.app.uvicorn_server.LiveServer`) on a temporary data
directory holding one phantom scan, one plan on it and one recorded run. Path parameters are
either generated (mostly unknown ids: 404) or those real ids, so the handlers behind the 404 are
reached too. Each operation gets a bounded, derandomized set of valid (positive) and invalid
(negative) requests; the checks are: no 5xx, a documented status code and content type, and a
body matching the documented schema of that status.

schemathesis' own pytest integration (``@schema.parametrize()`` on a lazy fixture) does not run
under pytest 9 (it reads ``node._nodeid``), so the operations are parametrized here and each
one's case strategy is driven by hypothesis directly.

A second test sends every numeric field of the simulation overrides at the edges of its
documented range (the values a generator rarely draws): a clear 4xx or a finite answer, fast,
and no numpy warning in the server's log.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from websockets.sync.client import connect

from app.main import create_app
from tests.app.conftest import make_settings
from tests.app.uvicorn_server import AUTH, LiveServer

MAX_EXAMPLES = {GenerationMode.POSITIVE: 15, GenerationMode.NEGATIVE: 10}
FEWER = {"POST /api/scans/phantom": 6, "POST /api/plans/{plan_id}/sweep": 6}
"""Examples per mode for operations that cost seconds each (a phantom: ~1.5 s; a sweep without
a body: 1000 candidates)."""
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
]
# Expensive operations are bounded, not skipped: the fuzzer checks validation and answers, not
# the generators' speed. A phantom may have up to 4e8 voxels (minutes and GBs to make one);
# a demo run at 20 kHz and 200x real time streams 4e6 samples/s into the server in the
# background and would slow every later request of this module.
BOUNDS: dict[str, dict[str, tuple[float, float]]] = {
    "POST /api/scans/phantom": {
        "lateral_mm": (3.0, 5.0),
        "voxel_mm": (0.1, 0.5),
        "margin_mm": (0.0, 1.0),
        "cancellous_mm": (0.1, 4.0),
    },
    "POST /api/plans/{plan_id}/demo-run": {"rate_hz": (50.0, 1000.0), "speed": (1.0, 20.0)},
    # 5e6 points are a 100 MB answer: that measures the loopback, not the app
    "GET /api/scans/{scan_id}/points": {"max_points": (1, 20_000)},
    # a sweep of 5000 candidates is tens of seconds of simulation; its bound has its own test
    "POST /api/plans/{plan_id}/sweep": {"n_candidates": (1, 4)},
}
SEEN: Counter[tuple[str, str, int]] = Counter()
"""(operation, mode, status) of every fuzzed request, for the summary and the reach check."""


def _operations() -> list[tuple[str, str]]:
    """(METHOD, path) of every documented operation (the app's schema, built without a start)."""
    with tempfile.TemporaryDirectory() as d:
        spec = create_app(make_settings(Path(d))).openapi()
    return [(m.upper(), p) for p, ops in spec["paths"].items() for m in ops]


OPERATIONS = _operations()
CASES = [
    (m, p, mode)
    for m, p in OPERATIONS
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)
    # /api/health takes nothing that could be made invalid
    if not (mode is GenerationMode.NEGATIVE and p == "/api/health")
]


@pytest.fixture(scope="module")
def server(live_server_factory: Callable[..., LiveServer]) -> LiveServer:
    """tests/app/conftest.py's real uvicorn, with a 2 MB upload limit."""
    return live_server_factory(settings={"max_upload_mb": 2})


@pytest.fixture(scope="module")
def known_ids(server: LiveServer) -> dict[str, str]:
    """One scan, one plan and one short stored run: ids the fuzzer also uses."""
    with httpx.Client(headers=AUTH, timeout=60) as http:
        r = http.post(server.url("/api/scans/phantom"), json={"seed": 1, "lateral_mm": 6.0})
        assert r.status_code == 201, r.text
        scan = r.json()
        path = scan["ground_truth"]["default_path"]
        r = http.post(server.url("/api/plans"), json={"scan_id": scan["id"], **path})
        assert r.status_code == 201, r.text
        plan_id = r.json()["id"]
    with connect(server.ws_url(f"/api/plans/{plan_id}/live")) as ws:
        ws.send(json.dumps({"t": 0.0, "depth_mm": 0.0, "wrench": [0, 0, 0, 0, 0, 0]}))
        run_id = json.loads(ws.recv(timeout=10))["run_id"]
    return {"scan_id": scan["id"], "plan_id": plan_id, "run_id": run_id}


def _clamp(body: Any, bounds: dict[str, tuple[float, float]]) -> Any:
    if not isinstance(body, dict):
        return body
    out = dict(body)
    for k, (lo, hi) in bounds.items():
        v = out.get(k)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            out[k] = min(max(v, lo), hi)
    return out


@pytest.fixture(scope="module")
def api_schema(server: LiveServer, known_ids: dict[str, str]) -> Any:
    schema = schemathesis.openapi.from_url(server.url("/openapi.json"), headers=AUTH)

    @schema.hook
    def flatmap_path_parameters(ctx: Any, path_parameters: dict[str, Any] | None) -> Any:
        if not path_parameters:
            return st.just(path_parameters)
        if ctx.operation is not None and ctx.operation.method.upper() == "DELETE":
            # the known scan and plan must outlive the fuzzing (tests/app/test_plans_travel.py
            # deletes real ones); a DELETE gets generated ids only
            return st.just(path_parameters)
        real = {k: known_ids.get(k, v) for k, v in path_parameters.items()}
        return st.sampled_from([path_parameters, real])

    return schema


@pytest.mark.parametrize(
    ("method", "path", "mode"), CASES, ids=[f"{m} {p} {g.value}" for m, p, g in CASES]
)
def test_operation_answers_as_documented(
    api_schema: Any, server: LiveServer, method: str, path: str, mode: GenerationMode
) -> None:
    op = api_schema[path][method]
    strategy = op.as_strategy(generation_mode=mode, hooks=api_schema.get_local_hook_dispatcher())

    @settings(
        max_examples=FEWER.get(op.label, MAX_EXAMPLES[mode]),
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def run(case: Any) -> None:
        bounds = BOUNDS.get(op.label)
        if bounds is not None:
            case.body = _clamp(case.body, bounds)
            case.query = _clamp(case.query, bounds)
        r = case.call_and_validate(base_url=server.url(""), headers=AUTH, checks=CHECKS, timeout=60)
        SEEN[(op.label, mode.value, r.status_code)] += 1

    run()
    assert server.proc is not None
    assert server.proc.poll() is None, server.log_tail()


# Operations whose real-id requests must get past validation at least once (else the fuzzer
# only ever saw 404 and 422 there and proved little).
REACHED = [
    "GET /api/scans/{scan_id}",
    "GET /api/scans/{scan_id}/points",
    "GET /api/plans/{plan_id}",
    "POST /api/plans/{plan_id}/simulate",
    "GET /api/plans/{plan_id}/force.png",
    "GET /api/plans/{plan_id}/export",
    "GET /api/plans/{plan_id}/runs",
    "GET /api/runs/{run_id}",
    "POST /api/scans/phantom",
    "POST /api/plans/{plan_id}/demo-run",
]


def test_fuzzing_reached_the_handlers(server: LiveServer) -> None:
    if not SEEN:
        pytest.skip("the fuzzing tests did not run in this session")
    by_op: dict[str, Counter[int]] = {}
    for (label, _, status), n in SEEN.items():
        by_op.setdefault(label, Counter())[status] += n
    for label, counts in sorted(by_op.items()):
        print(f"{label:55s} {dict(sorted(counts.items()))}")
    print(f"{sum(SEEN.values())} requests")
    missed = [op for op in REACHED if op in by_op and not any(200 <= s < 300 for s in by_op[op])]
    assert not missed, f"no 2xx answer at all from {missed}"


# --- edges of the documented ranges ---------------------------------------------------------


def _edges(schema: dict[str, Any]) -> list[float]:
    """Values at (and just inside) the bounds of a numeric JSON schema."""
    tiny = 5e-324
    out: list[float] = []
    for key, inside in (
        ("minimum", 0.0),
        ("exclusiveMinimum", tiny),
        ("maximum", 0.0),
        ("exclusiveMaximum", -tiny),
    ):
        if key in schema:
            v = float(schema[key])
            out.append(v + inside if inside else v)
            out.append(math.nextafter(v, math.inf if "inimum" in key else -math.inf))
    if not any(k in schema for k in ("minimum", "exclusiveMinimum")):
        out += [-1e308, -1e-300]
    if not any(k in schema for k in ("maximum", "exclusiveMaximum")):
        out += [1e308, 1e-300]
    return out


@pytest.mark.timing  # the slowest edge request < 10 s: a runaway simulation takes minutes
def test_simulation_overrides_at_the_edges_of_their_ranges(
    server: LiveServer, known_ids: dict[str, str]
) -> None:
    spec = httpx.get(server.url("/openapi.json")).json()["components"]["schemas"]
    log_before = len(server.log_tail(10**7))
    n = 0
    slowest = (0.0, "")
    with httpx.Client(headers=AUTH, timeout=60) as http:
        for group, model in (
            ("drill", "DrillIn"),
            ("simulation", "SimulationIn"),
            ("material", "MaterialIn"),
            ("recognition", "RecognitionIn"),
        ):
            for name, prop in spec[model]["properties"].items():
                if prop.get("type") not in ("number", "integer"):
                    continue
                for v in _edges(prop):
                    body = {group: {name: v}}
                    t0 = time.perf_counter()
                    r = http.post(
                        server.url(f"/api/plans/{known_ids['plan_id']}/simulate"), json=body
                    )
                    dt = time.perf_counter() - t0
                    slowest = max(slowest, (dt, json.dumps(body)))
                    n += 1
                    assert r.status_code in (200, 422), (body, r.status_code, r.text[:300])
                    if r.status_code == 422:
                        detail = r.json()["detail"]
                        assert isinstance(detail, str), (body, detail)
                        assert len(detail) < 500, (body, detail)
                    else:
                        out = r.json()
                        assert all(math.isfinite(f) for f in out["force_N"]), body
                        assert all(math.isfinite(d) for d in out["depth_mm"]), body
    print(f"{n} edge requests, slowest {slowest[0]:.2f} s: {slowest[1]}")
    assert slowest[0] < 10, slowest
    new_log = server.log_tail(10**7)[log_before:]
    # An overflow to inf that the model then refuses (422 "... must be finite") is fine; a NaN
    # cast to an index is garbage in a result, and a traceback is a 500.
    assert "invalid value encountered in cast" not in new_log, new_log[-3000:]
    assert "Traceback" not in new_log, new_log[-3000:]
