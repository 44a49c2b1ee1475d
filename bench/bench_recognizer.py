"""Throughput of the live path: the wrench simulator and the recognizer, one process, one core.

Prints samples per second for
- ``simulate_wrench`` (generating the stream),
- ``Recognizer.update`` on ready samples (the state machine alone),
- ``Sample.from_dict`` + ``update`` (what the websocket handler does per sample),
- ``to_state`` -> JSON -> ``from_state`` (a resume), per call.

Usage: ``python bench/bench_recognizer.py [--repeat 5]``; the best of the repeats is printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services import force  # noqa: E402
from services.path import CloudIndex  # noqa: E402
from services.phantom import PhantomSpec, make_phantom  # noqa: E402
from services.recognizer import Recognizer, RecognizerSettings, Sample  # noqa: E402
from services.scan import volume_to_cloud  # noqa: E402
from services.wrench_sim import simulate_wrench  # noqa: E402


def _best(fn: object, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    ph = make_phantom(PhantomSpec(lateral_mm=6.0))
    index = CloudIndex(volume_to_cloud(ph.volume))
    path = ph.default_path()
    plan = force.simulate(index, path)
    if plan.thresholds is None or plan.key.f_peak2 is None:
        raise SystemExit(f"the phantom path has no thresholds: {plan.boundaries}")
    thresholds, f_peak2 = plan.thresholds, plan.key.f_peak2
    tilted = (0.17, 0.0, 0.985)
    settings = RecognizerSettings(axis_sensor=tilted, stop_at=None)

    def make_recognizer() -> Recognizer:
        return Recognizer(
            thresholds,
            f_peak2_n=f_peak2,
            plan_end_mm=path.length_mm,
            settings=settings,
        )

    samples = list(simulate_wrench(plan, axis_sensor=tilted))
    n = len(samples)
    messages = [{"t": s.t_s, "depth_mm": s.depth_mm, "wrench": list(s.wrench)} for s in samples]

    t_sim = _best(lambda: sum(1 for _ in simulate_wrench(plan, axis_sensor=tilted)), args.repeat)

    def run_update() -> None:
        update = make_recognizer().update
        for s in samples:
            update(s)

    def run_parse_update() -> None:
        update = make_recognizer().update
        from_dict = Sample.from_dict
        for m in messages:
            update(from_dict(m))

    t_upd = _best(run_update, args.repeat)
    t_parse = _best(run_parse_update, args.repeat)

    r = make_recognizer()
    for s in samples[: n // 2]:
        r.update(s)
    rounds = 2000

    def resume() -> None:
        for _ in range(rounds):
            Recognizer.from_state(json.loads(json.dumps(r.to_state())))

    t_resume = _best(resume, max(1, args.repeat // 2))
    state_bytes = len(json.dumps(r.to_state()))
    final = make_recognizer()
    for s in samples:
        final.update(s)

    print(f"stream: {n} samples at 1 kHz ({n / 1000:.1f} s), path {path.length_mm:.2f} mm")
    print(f"switch positions: {final.switch_positions}")
    print(f"simulate_wrench:               {n / t_sim:12,.0f} samples/s")
    print(f"Recognizer.update:             {n / t_upd:12,.0f} samples/s")
    print(f"Sample.from_dict + update:     {n / t_parse:12,.0f} samples/s")
    print(
        f"to_state -> JSON -> from_state: {t_resume / rounds * 1e6:11,.0f} us per resume "
        f"({state_bytes} bytes of JSON at 1 kHz, default settings)"
    )


if __name__ == "__main__":
    main()
