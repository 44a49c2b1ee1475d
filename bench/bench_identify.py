"""Time of the material fit (paper eq. 4) on a 20 000-sample measured curve, one core.

Prints wall time (best of the repeats) for
- ``fit_material`` on one 20k-sample curve, point rule (one joint 5-parameter fit) and tip rule
  (three per-layer fits),
- ``fit_material`` on three such curves at once (60k rows),
- ``read_force_csv`` of the same curve as a 20k-row wrench log (8 columns),
and the recovered relative errors, so a speed-up that breaks the fit shows.

Usage: ``python bench/bench_identify.py [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.force import Material, simulate  # noqa: E402
from services.geometry import ScrewPath  # noqa: E402
from services.identify import fit_material, read_force_csv  # noqa: E402
from services.path import CloudIndex  # noqa: E402
from services.phantom import PhantomSpec, make_phantom  # noqa: E402
from services.scan import volume_to_cloud  # noqa: E402

N_SAMPLES = 20_000


def _best(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    ph = make_phantom(PhantomSpec())
    index = CloudIndex(volume_to_cloud(ph.volume))
    p0 = ph.default_path()
    paths = [
        ScrewPath(tuple(p0.entry + off), tuple(p0.target + off))
        for off in (np.zeros(3), np.array([2.0, 0, 0]), np.array([0, -2.0, 0]))
    ]
    true = Material(*(np.array(Material().as_tuple()) * [0.9, 1.1, 1.05, 0.8, 1.2]))
    rng = np.random.default_rng(0)

    def curves(rule: Literal["point", "tip"]) -> tuple[list, list]:
        plans, meas = [], []
        for p in paths:
            plans.append(simulate(index, p, layer_rule=rule))
            r = simulate(index, p, material=true, layer_rule=rule)
            x = np.linspace(r.depth_mm[0], r.depth_mm[-1], N_SAMPLES)
            f = np.interp(x, r.depth_mm, r.force_n) + rng.normal(0.0, 0.15, x.size)
            meas.append((x, f))
        return plans, meas

    print(f"curve: {N_SAMPLES} samples over {paths[0].length_mm + 3:.1f} mm, noise 0.15 N")
    rules: tuple[Literal["point", "tip"], ...] = ("point", "tip")
    for rule in rules:
        plans, meas = curves(rule)
        t1 = _best(lambda: fit_material(plans[0], meas[0]), args.repeat)  # noqa: B023
        t3 = _best(lambda: fit_material(plans, meas), args.repeat)  # noqa: B023
        fit = fit_material(plans[0], meas[0])
        rel = np.array(fit.material.as_tuple()) / np.array(true.as_tuple()) - 1
        errs = ", ".join(f"{100 * e:+.2f}" for e in rel)
        print(
            f"fit_material {rule:5s} rule: 1 curve {1e3 * t1:7.2f} ms, 3 curves {1e3 * t3:7.2f} ms"
        )
        print(f"  relative errors % (K_p1, K_s, K_p2, E_p1, E_p2): {errs}")

    x, f = curves("point")[1][0]
    t_s = (x - x[0]) / 0.5
    zeros = np.zeros_like(x)
    rows = np.column_stack([t_s, x, zeros, zeros, f, zeros, zeros, zeros])
    buf = "t_s,depth_mm,fx,fy,fz,tx,ty,tz\n" + "\n".join(
        ",".join(f"{v:.6g}" for v in r) for r in rows
    )
    t_csv = _best(lambda: read_force_csv(buf, tare_s=0.2), args.repeat)
    print(f"read_force_csv wrench layout, {N_SAMPLES} rows: {1e3 * t_csv:.1f} ms")


if __name__ == "__main__":
    main()
