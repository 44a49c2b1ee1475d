"""Compute jobs on a stored scan's cloud index, run in a compute worker (``app.compute``).

The server process never loads a large index for them: a worker memory-maps the scan's index
files and sends back the finished JSON answer as bytes.
"""

from __future__ import annotations

import numpy as np

from app import schemas
from app.compute import open_index
from services import sweep as sweep_core
from services.path import CloudIndex


def points_json(source: CloudIndex | sweep_core.IndexFiles, max_points: int) -> bytes:
    """The ``GET /api/scans/{id}/points`` answer: a reproducible subsample of at most
    ``max_points`` points (seeded), each with the local point density of its cell (0..1)."""
    index = open_index(source)
    n = index.n_points
    counts = np.diff(index.cell_starts)
    density = np.repeat(counts / max(1, counts.max()), counts)
    pick = (
        np.arange(n)
        if n <= max_points
        else np.sort(np.random.default_rng(0).choice(n, size=max_points, replace=False))
    )
    # built from arrays of known types: constructed, not validated again (1.7 s of 4.3 for
    # 2 M points)
    out = schemas.PointsOut.model_construct(
        n_total=int(n),
        points_mm=np.round(index.points_mm[pick].astype(np.float64), 4).tolist(),
        density=np.round(density[pick], 3).tolist(),
    )
    return out.model_dump_json().encode()
