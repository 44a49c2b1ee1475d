"""The phantom scans of a test session, each built once: a real build the first time a spec is
asked for, a copy of its files every later time.

Dozens of modules make the same phantom (``{"seed": 1, "lateral_mm": 6.0}`` above all) through
``POST /api/scans/phantom``, each in a fresh data directory: ~1.5 s of generation, cloud, index
and image per module. :class:`CachedPhantomBuilder` stands in for
``app.store.build_phantom`` (what ``Store.add_phantom`` hands to ``Store.build``: a compute
worker, or the calling thread): on a spec it has not seen it runs the real builder into the
staging directory and keeps a copy of the staging directory's files and of the
:class:`~app.store.BuiltScan`; on a spec it has seen it copies those files into the staging
directory and returns that ``BuiltScan``. The builder is deterministic in its spec (the same
files, the same sha256), so the store, its row and every answer are those of a real build;
only the time differs. It is a picklable object
holding its cache directory, so it runs in the compute workers like the real builder, and the
server subprocesses of ``tests/app/uvicorn_server.py`` install it from :data:`ENV` (the same
directory: one build per spec for the whole session).

The cache lives in the session's temporary directory: every test session builds each spec
once, from the code under test.
"""

from __future__ import annotations

import os
import pickle
import shutil
import uuid
from pathlib import Path
from typing import Any

from app import store as app_store

ENV = "BONEDRILL_TEST_PHANTOM_CACHE"
"""Environment variable naming the cache directory (read by the server subprocesses)."""

_REAL = app_store.build_phantom
_BUILT = "built.pickle"


class CachedPhantomBuilder:
    """``build_phantom(staging, spec)``, each spec built once into ``cache_dir``."""

    def __init__(self, cache_dir: Path) -> None:
        self.cache_dir = Path(cache_dir)

    def __call__(self, staging: Path, spec: Any) -> app_store.BuiltScan:
        entry = self.cache_dir / uuid.uuid5(uuid.NAMESPACE_OID, repr(spec)).hex
        built_file = entry / _BUILT
        if built_file.exists():
            for item in (entry / "files").iterdir():
                if item.is_dir():
                    shutil.copytree(item, staging / item.name)
                else:
                    shutil.copy2(item, staging / item.name)
            built: app_store.BuiltScan = pickle.loads(built_file.read_bytes())
            return built
        built = _REAL(staging, spec)
        part = self.cache_dir / f"part-{uuid.uuid4().hex}"
        shutil.copytree(staging, part / "files")
        (part / _BUILT).write_bytes(pickle.dumps(built))
        try:
            part.rename(entry)  # atomic: another process may have kept the same spec meanwhile
        except OSError:
            shutil.rmtree(part, ignore_errors=True)
        return built


def install(cache_dir: Path) -> None:
    """Make ``Store.add_phantom`` of this process use the cache in ``cache_dir``."""
    app_store.build_phantom = CachedPhantomBuilder(cache_dir)  # type: ignore[assignment]


def install_from_env() -> None:
    """:func:`install` the directory named by :data:`ENV`, if it is set."""
    d = os.environ.get(ENV)
    if d:
        install(Path(d))
