"""Shared fixtures: phantoms and their clouds, built once per session; the store's phantom
scans too (``tests/phantom_cache.py``: each spec built once, copied into every later store)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from services.path import CloudIndex
from services.phantom import Phantom, PhantomSpec, make_phantom
from services.scan import volume_to_cloud
from tests import phantom_cache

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


@pytest.fixture(scope="session", autouse=True)
def phantom_builds(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Every ``Store.add_phantom`` of the session (in this process, its compute workers and the
    server subprocesses, which read the directory from ``phantom_cache.ENV``) builds each spec
    once and copies it afterwards: the same files and row, without ~1.5 s per module."""
    d = tmp_path_factory.mktemp("phantom-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(phantom_cache.ENV, str(d))
        mp.setattr(phantom_cache.app_store, "build_phantom", phantom_cache.CachedPhantomBuilder(d))
        yield d
