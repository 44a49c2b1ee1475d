"""Guards of the architecture: the core stays pure, open3d imports on this machine."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SERVICES = Path(__file__).resolve().parents[1] / "services"
FORBIDDEN_MODULES = {
    "fastapi",
    "pydantic",
    "pydantic_settings",
    "viser",
    "app",
    "starlette",
    "sqlalchemy",
    "time",
    "datetime",
}
FORBIDDEN_NAMES = {"environ", "getenv", "putenv"}


@pytest.mark.parametrize(
    "path", sorted(SERVICES.rglob("*.py")), ids=lambda p: str(p.relative_to(SERVICES))
)
def test_services_import_no_web_framework_environment_or_clock(path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots = {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            roots = {(node.module or "").split(".")[0]}
        else:
            roots = set()
        assert not roots & FORBIDDEN_MODULES, (
            f"{path.relative_to(SERVICES)}:{node.lineno} imports {roots & FORBIDDEN_MODULES}"
        )
        if isinstance(node, ast.Attribute):
            assert node.attr not in FORBIDDEN_NAMES, (
                f"{path.relative_to(SERVICES)}:{node.lineno} reads the environment"
            )


def test_open3d_imports():
    """open3d needs Debian's libusb-1.0-0; the set-up installs it (scripts/setup.sh)."""
    import open3d

    assert open3d.__version__
    pcd = open3d.geometry.PointCloud()
    assert not pcd.has_points()
