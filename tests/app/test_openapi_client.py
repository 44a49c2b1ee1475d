"""A client generated from /openapi.json (openapi-python-client) calls simulate and identify.

What an outside tool would do: generate a typed client from the published contract and use it.
A ``$ref`` to a schema that the document lacks, or a body the generator cannot see, shows here
as a missing function or argument.
"""

from __future__ import annotations

import importlib
import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.app.conftest import TOKEN


def _operation(pkg: str, tag: str, path_part: str) -> ModuleType:
    """The generated module of the operation on ``tag`` whose name contains ``path_part``."""
    folder = Path(sys.modules[pkg].__path__[0]) / "api" / tag
    names = sorted(p.stem for p in folder.glob("*.py") if path_part in p.stem)
    assert len(names) == 1, f"expected one {path_part} operation in {tag}, got {names}"
    return importlib.import_module(f"{pkg}.api.{tag}.{names[0]}")


def _import_unset_where_used(package: Path) -> None:
    """Work around openapi-python-client 0.29: an operation with a body in several content
    types (identify: JSON or CSV upload) annotates ``Unset`` without importing it."""
    for module in package.glob("api/*/*.py"):
        text = module.read_text()
        imported = re.search(r"^from \.\.\.types import (.*)$", text, flags=re.MULTILINE)
        if "| Unset" in text and imported and "Unset" not in imported.group(1).split(", "):
            # the import's order depends on whether the generator's ruff hook ran
            text = text.replace(
                imported.group(0), imported.group(0) + "\nfrom ...types import Unset"
            )
            module.write_text(text)


@pytest.fixture(scope="module")
def generated(client: TestClient, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    root = tmp_path_factory.mktemp("client")
    spec = root / "openapi.json"
    spec.write_text(json.dumps(client.get("/openapi.json").json()))
    out = root / "bonedrill_client"
    exe = Path(sys.executable).with_name("openapi-python-client")
    proc = subprocess.run(
        [str(exe), "generate", "--path", str(spec), "--output-path", str(out), "--meta", "none"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Unable to" not in proc.stdout, proc.stdout
    _import_unset_where_used(out)
    sys.path.insert(0, str(root))
    try:
        importlib.import_module("bonedrill_client")
        yield "bonedrill_client"
    finally:
        sys.path.remove(str(root))
        for name in [m for m in sys.modules if m.split(".")[0] == "bonedrill_client"]:
            del sys.modules[name]


def test_generated_client_simulates_and_identifies(
    generated: str, client: TestClient, plan: dict[str, Any]
) -> None:
    pkg = importlib.import_module(generated)
    api = pkg.AuthenticatedClient(base_url=str(client.base_url), token=TOKEN)
    api.set_httpx_client(client)  # the app in-process; the generated code drives it unchanged
    simulate = _operation(generated, "plans", "_simulate_")
    # (body=None: the generated code sends its UNSET marker as JSON when no body is given)
    sim = simulate.sync(plan_id=plan["id"], client=api, body=None)
    assert type(sim).__name__ == "SimulationOut", sim
    depth, force = sim.depth_mm, sim.force_n
    assert len(depth) == len(force) > 100
    assert max(force) > 1.0  # newtons on a phantom with two cortices

    identify = _operation(generated, "plans", "_identify_post")
    body_cls = importlib.import_module(f"{generated}.models.identify_in").IdentifyIn
    fit = identify.sync(
        plan_id=plan["id"], client=api, body=body_cls(depth_mm=depth, force_n=force)
    )
    assert type(fit).__name__ == "IdentifyOut", fit
    # a noise-free model curve gives the plan's own material back
    refit = fit.material.to_dict()
    for name, value in plan["material"].items():
        assert refit[name] == pytest.approx(value, rel=0.02, abs=1e-9), name
