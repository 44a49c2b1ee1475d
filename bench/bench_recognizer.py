"""Throughput of the live path: the wrench simulator and the recognizer, one process, one core.

Prints samples per second for
- ``simulate_wrench`` (generating the stream),
- ``Recognizer.update`` on ready samples (the state machine alone),
- ``Sample.from_dict`` + ``update`` (what the websocket handler does per sample),
- ``to_state`` -> JSON -> ``from_state`` (a resume), per call,
- the prediction (``services.prediction``, array form) against the same recognizer fed the
  noise-free samples one by one, at feeds of 0.5 and 0.05 mm/s (identical switch positions).

Usage: ``python bench/bench_recognizer.py [--repeat 5]``; the best of the repeats is printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services import force  # noqa: E402
from services.path import CloudIndex  # noqa: E402
from services.phantom import PhantomSpec, make_phantom  # noqa: E402
from services.prediction import predict_switch_positions  # noqa: E402
from services.recognizer import Recognizer, RecognizerSettings, Sample, tip_schedule  # noqa: E402
from services.scan import volume_to_cloud  # noqa: E402
from services.wrench_sim import simulate_wrench  # noqa: E402


def _best(fn: object, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t0)
    return best


def loop_prediction(result: force.SimulationResult) -> dict[str, float | None]:
    """The prediction as it was: the recognizer over every sample in Python."""
    if result.thresholds is None or result.key.f_peak2 is None:
        raise SystemExit("the phantom path has no thresholds")
    r = Recognizer(
        result.thresholds,
        f_peak2_n=result.key.f_peak2,
        plan_end_mm=result.path.length_mm,
        settings=RecognizerSettings(stop_at=None, depth_margin_mm=1e9),
    )
    d0, feed = float(result.depth_mm[0]), result.drill.feed_mm_s
    k = tip_schedule(d0, float(result.depth_mm[-1]), feed_mm_s=feed, rate_hz=1000.0)
    t = np.arange(k) / 1000.0
    depth = d0 + feed * t
    f = np.interp(depth, result.depth_mm, result.force_n)
    for ti, di, fi in zip(t.tolist(), depth.tolist(), f.tolist(), strict=True):
        r.update(Sample(ti, di, (0.0, 0.0, fi, 0.0, 0.0, 0.0)))
        if r.state == 5:
            break
    return r.switch_positions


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

    pred_rows = []
    for feed in (0.5, 0.05):
        res = dataclasses.replace(plan, drill=dataclasses.replace(plan.drill, feed_mm_s=feed))
        fast = predict_switch_positions(res, settings=RecognizerSettings(stop_at=None))
        assert fast == loop_prediction(res), "array form and loop disagree"
        t_fast = _best(lambda res=res: predict_switch_positions(res), args.repeat)
        t_loop = _best(lambda res=res: loop_prediction(res), max(1, args.repeat // 2))
        pred_rows.append((feed, t_fast, t_loop))

    print(f"stream: {n} samples at 1 kHz ({n / 1000:.1f} s), path {path.length_mm:.2f} mm")
    print(f"switch positions: {final.switch_positions}")
    print(f"simulate_wrench:               {n / t_sim:12,.0f} samples/s")
    print(f"Recognizer.update:             {n / t_upd:12,.0f} samples/s")
    print(f"Sample.from_dict + update:     {n / t_parse:12,.0f} samples/s")
    print(
        f"to_state -> JSON -> from_state: {t_resume / rounds * 1e6:11,.0f} us per resume "
        f"({state_bytes} bytes of JSON at 1 kHz, default settings)"
    )
    for feed, t_fast, t_loop in pred_rows:
        print(
            f"prediction at {feed} mm/s: array form {t_fast * 1e3:7.2f} ms, "
            f"per-sample loop {t_loop * 1e3:8.1f} ms (same switch positions)"
        )


if __name__ == "__main__":
    main()
