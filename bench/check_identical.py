"""Are ``services.sweep.evaluate_path``'s results the same before and after a change?

``python bench/check_identical.py dump FILE`` simulates ~110 cases (phantom paths with random
tilts, offsets and options; random layered clouds with and without weights and point volume
at three cell sizes; the rods of ``bench_simulate.py``; the shared clinical CT and qim3d scans
when ``../shared/data`` is there) and pickles every result; ``compare FILE`` runs them again
and compares every array with ``numpy.array_equal`` and every other field with ``==``
(boundaries, layers, key forces, thresholds, levels, warnings, predicted switch positions),
printing the first difference of each case and, for a difference, the largest relative one
of the floats.
"""

from __future__ import annotations

import dataclasses
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np

from services.geometry import Drill, ScrewPath
from services.path import CloudIndex
from services.phantom import PhantomSpec, make_phantom
from services.recognizer import RecognizerSettings
from services.scan import PointCloud, load_scan, volume_to_cloud
from services.sweep import SimulationOptions, evaluate_path

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _rand_dir(rng: np.random.Generator, base: np.ndarray, max_deg: float) -> np.ndarray:
    tilt = np.radians(rng.uniform(0, max_deg))
    az = rng.uniform(0, 2 * np.pi)
    a = np.array([1.0, 0.0, 0.0]) if abs(base[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(base, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(base, e1)
    d = np.cos(tilt) * base + np.sin(tilt) * (np.cos(az) * e1 + np.sin(az) * e2)
    return d / np.linalg.norm(d)


def _layered_cloud(rng: np.random.Generator, weighted: bool, pv: bool) -> PointCloud:
    """A slab of cortex / cancellous / cortex along z with random points (0.1 mm spacing)."""
    n = 60_000
    z = np.concatenate(
        [
            rng.uniform(1.0, 2.5, n // 3),
            rng.uniform(2.5, 6.0, n // 6),
            rng.uniform(6.0, 7.2, n // 3),
        ]
    )
    xy = rng.uniform(0.0, 6.0, (z.size, 2))
    pts = np.column_stack([xy, z]).astype(np.float32)
    w = rng.uniform(0.1, 1.0, z.size).astype(np.float32) if weighted else None
    return PointCloud(pts, weights=w, point_volume_mm3=0.0045 if pv else None)


def cases() -> list[tuple[str, CloudIndex, ScrewPath, SimulationOptions]]:
    rng = np.random.default_rng(18)
    out: list[tuple[str, CloudIndex, ScrewPath, SimulationOptions]] = []
    ph = make_phantom(PhantomSpec())
    index = CloudIndex(volume_to_cloud(ph.volume))
    p = ph.default_path()
    variants = [
        SimulationOptions(),
        SimulationOptions(layer_rule="tip"),
        SimulationOptions(drill=Drill(diameter_mm=2.5)),
        SimulationOptions(step_mm=0.03),
        SimulationOptions(recognizer=RecognizerSettings(debounce_s=0.02)),
    ]
    for i in range(25):
        u = _rand_dir(rng, p.axis, 50.0) if i else p.axis
        off = np.r_[rng.uniform(-1.5, 1.5, 2), 0.0] if i else np.zeros(3)
        c = (p.entry + p.target) / 2 + off
        half = p.length_mm / 2 / max(abs(u[2]), 0.3)
        path = ScrewPath(tuple(c - half * u), tuple(c + half * u))
        out.append((f"phantom {i}", index, path, variants[i % len(variants)]))
    for cell in (0.3, 0.4, 0.7):
        for weighted in (False, True):
            for pv in (False, True):
                idx = CloudIndex(_layered_cloud(rng, weighted, pv), cell_mm=cell)
                for j in range(6):
                    u = _rand_dir(rng, np.array([0.0, 0.0, 1.0]), 30.0)
                    c = np.r_[rng.uniform(2.0, 4.0, 2), 4.0]
                    path = ScrewPath(tuple(c - 4.5 * u), tuple(c + 4.5 * u))
                    name = f"random {cell} w{weighted} pv{pv} {j}"
                    out.append((name, idx, path, variants[j % 5]))
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_simulate import rods  # the bench's rods: 5-120 mm, vertical and 45 deg

    cloud, paths = rods(0.2)
    idx = CloudIndex(cloud)
    for name, e, t in paths:
        out.append((f"rod {name} {e} {t}", idx, ScrewPath(tuple(e), tuple(t)), variants[0]))
    ct = SHARED / "bonelab_clinicalCT_lowerleg"
    if ct.exists():
        idx = CloudIndex(volume_to_cloud(load_scan(ct)))
        opts = SimulationOptions(drill=Drill(diameter_mm=3.0))
        plans = [((-150.0, 74.0, -1381.9), (1.0, 0.0, 0.0), 50.0)] * 8 + [
            ((-125.0, 45.0, -1381.9), (0.0, 1.0, 0.0), 50.0)
        ] * 8
        for k, (e, d, length) in enumerate(plans):
            u = _rand_dir(rng, np.asarray(d), 15.0)
            e0 = np.asarray(e) + np.r_[rng.uniform(-3, 3, 2), rng.uniform(-6, 6)]
            length = [30.0, 50.0, 80.0, 120.0][k % 4]
            path = ScrewPath(tuple(e0), tuple(e0 + length * u))
            out.append((f"clinical CT {k}", idx, path, opts))
    qim = SHARED / "qim3d_bone" / "bone_128x128x128.tif"
    if qim.exists():
        idx = CloudIndex(volume_to_cloud(load_scan(qim, spacing_mm=0.05)))
        for k in range(10):
            u = _rand_dir(rng, np.array([1.0, 0.0, 0.0]), 20.0)
            e0 = np.array([0.0, rng.uniform(2.0, 4.5), rng.uniform(2.0, 4.5)])
            path = ScrewPath(tuple(e0), tuple(e0 + 6.3 * u))
            out.append((f"qim3d {k}", idx, path, variants[k % 5]))
    return out


def run() -> dict[str, Any]:
    results: dict[str, Any] = {}
    for name, index, path, opts in cases():
        try:
            result, predicted = evaluate_path(index, path, opts)
        except Exception as exc:  # noqa: BLE001 - a refusal is a result too
            results[name] = repr(exc)
            continue
        d = {f.name: getattr(result, f.name) for f in dataclasses.fields(result)}
        d["predicted"] = predicted
        results[name] = d
    return results


def _floats(v: Any) -> list[float]:
    if isinstance(v, np.ndarray):
        return [float(x) for x in np.ravel(v)]
    if isinstance(v, float):
        return [v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return [x for f in dataclasses.fields(v) for x in _floats(getattr(v, f.name))]
    if isinstance(v, (tuple, list)):
        return [x for e in v for x in _floats(e)]
    if isinstance(v, dict):
        return [x for e in v.values() for x in _floats(e)]
    return []


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and np.array_equal(a, b)
        )
    return bool(a == b)


def compare(old: dict[str, Any], new: dict[str, Any]) -> int:
    bad = 0
    for name, a in old.items():
        b = new.get(name)
        if isinstance(a, str) or isinstance(b, str):
            if a != b:
                print(f"{name}: {a!r} != {b!r}")
                bad += 1
            continue
        diffs = [k for k in a if not _same(a[k], b[k])]
        if diffs:
            bad += 1
            worst = 0.0
            for k in diffs:
                fa, fb = _floats(a[k]), _floats(b[k])
                if len(fa) == len(fb):
                    for x, y in zip(fa, fb, strict=True):
                        if x != y:
                            worst = max(worst, abs(x - y) / max(abs(x), abs(y), 1e-300))
            print(f"{name}: differs in {diffs}, largest relative difference {worst:.3g}")
    print(f"{len(old)} cases, {bad} differ")
    return bad


def main() -> None:
    what, file = sys.argv[1], Path(sys.argv[2])
    results = run()
    if what == "dump":
        file.write_bytes(pickle.dumps(results))
        print(f"{len(results)} cases written")
    else:
        sys.exit(1 if compare(pickle.loads(file.read_bytes()), results) else 0)


if __name__ == "__main__":
    main()
