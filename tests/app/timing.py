"""The client's own lateness, for tests that bound wall-clock times (marked ``timing``).

On a loaded 2-core machine a process may not run for tens of milliseconds. A bound such as
"the STOP comes at most 100 ms after the deadline" then fails for scheduling noise, not for a
fault of the server. :class:`LatenessProbe` measures that noise where the test runs: a task
that sleeps ``period_s`` again and again on the test's event loop and notes how much later than
asked it woke up. The test widens its bound by the lateness seen over the same window and
keeps a strict bound on a statistic that noise cannot move much (the median of trials, the
p50): a real fault (a watchdog that never fires, a session that blocks another) still fails.
"""

from __future__ import annotations

import asyncio
import time
from types import TracebackType


class LatenessProbe:
    """``async with LatenessProbe() as probe: ...``; then ``probe.max_late_s``: the longest
    this event loop was late waking up over the block (s); ``probe.late_s``: every wake-up's
    lateness."""

    def __init__(self, period_s: float = 0.005) -> None:
        self.period_s = period_s
        self.late_s: list[float] = []
        self._task: asyncio.Task[None] | None = None

    @property
    def max_late_s(self) -> float:
        return max(self.late_s, default=0.0)

    async def _tick(self) -> None:
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(self.period_s)
            self.late_s.append(max(0.0, time.perf_counter() - t0 - self.period_s))

    async def __aenter__(self) -> LatenessProbe:
        self._task = asyncio.create_task(self._tick())
        await asyncio.sleep(0)
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._task is not None
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
