"""Demo drilling: the wrench simulator streaming into a run, on a wall-clock schedule.

A demo run obeys what a robot does: one connected run per plan (a running demo counts as
connected), the per-session rate limit, and a cap on concurrent demo runs.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import TYPE_CHECKING, Any

from app import schemas
from services import wrench_sim
from services.errors import DomainError

if TYPE_CHECKING:
    from app.live.runs import LiveRun, RunManager

log = logging.getLogger("bonedrill.live")


def prepare(
    manager: RunManager, plan_id: str, opts: schemas.DemoRunIn, *, takeover: bool = False
) -> tuple[LiveRun, Any]:
    """Open a demo run and its wrench stream (blocking work: call from a thread)."""
    from app.live.runs import Busy

    rate = opts.rate_hz * opts.speed
    if rate > manager.limits.rate_hz:
        raise Busy(
            f"a demo of {rate:g} samples/s (rate_hz x speed) is above the per-session limit "
            f"of {manager.limits.rate_hz:g} samples/s; lower rate_hz or speed"
        )
    plan = manager.store.plan(plan_id)
    params = manager.plans.of_row(plan).params
    true_material = schemas.MaterialIn(
        **{k: v * opts.material_scale for k, v in params.material.model_dump().items()}
    )
    truth = manager.plans.simulate_params(
        plan.scan_id, params.model_copy(update={"material": true_material})
    )
    ax = params.recognition.axis_sensor
    stream = wrench_sim.simulate_wrench(
        truth,
        rate_hz=opts.rate_hz,
        seed=opts.seed,
        noise_n=opts.noise_n,
        vibration_n=opts.vibration_n,
        bias_n=opts.bias_n,
        axis_sensor=(ax[0], ax[1], ax[2]),
    )
    return manager.open_run(plan_id, source="demo", takeover=takeover), stream


def launch(manager: RunManager, lr: LiveRun, stream: Any, opts: schemas.DemoRunIn) -> LiveRun:
    """Stream the prepared demo into its run in the background (call from the loop)."""
    lr.task = asyncio.create_task(_feed(manager, lr, stream, opts), name=f"demo-{lr.id}")
    return lr


async def _feed(manager: RunManager, lr: LiveRun, stream: Any, opts: schemas.DemoRunIn) -> None:
    """Send the stream on a wall-clock schedule (``speed`` x real time), as a robot would.

    Like a robot, the feeder never waits for commits: answers come first, storage alongside.
    """
    tick = 0.01
    rate = opts.rate_hz * opts.speed
    start, sent = time.monotonic(), 0
    try:
        while not lr.stopped and lr.evicted is None:
            n = int((time.monotonic() - start) * rate) - sent
            batch = [s for _, s in zip(range(n), stream, strict=False)]
            if batch:
                try:
                    manager.submit_samples(lr, batch)
                    manager.fan_out_due()
                except DomainError as exc:
                    log.error("demo run %s: samples refused: %s", lr.id, exc)
                    break
                sent += len(batch)
            if len(batch) < n:
                break
            await asyncio.sleep(tick)
    except asyncio.CancelledError:
        pass
    except Exception:
        log.exception("demo run %s failed", lr.id)
    finally:
        manager.release(lr)
