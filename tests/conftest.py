"""Shared fixtures: phantoms and their clouds, built once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.path import CloudIndex
from services.phantom import Phantom, PhantomSpec, make_phantom
from services.scan import volume_to_cloud

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
TEST_DATA = Path(__file__).resolve().parent / "data"


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data, skipping the test (with the reason) when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real scan {p.name} not available (../shared/data absent)")
    return p


def phantom_index(ph: Phantom) -> CloudIndex:
    return CloudIndex(volume_to_cloud(ph.volume))


@pytest.fixture(scope="session")
def default_phantom() -> Phantom:
    return make_phantom(PhantomSpec())


@pytest.fixture(scope="session")
def default_index(default_phantom: Phantom) -> CloudIndex:
    return phantom_index(default_phantom)
