"""The late-samples rule of ``RunManager.check_lag``, message by message, without a server.

Each message gives its last sample time ``t`` (the robot's clock) and the time its handler read
it (the server's monotonic clock); their difference is the robot's clock offset plus the wait.
A robot on time keeps that difference constant; a server falling behind (or a robot sending
late) makes it grow. Expected: no stop while the run is not drilling, whatever the wait; once
drilling, a stop exactly when the difference is ``max_lag_s`` (or the plan's stall timeout, if
longer) above the least one seen, never before; an earlier arrival lowers the reference. The
stop on a real server, with its reason stored: tests/app/test_live_watchdog.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import pytest

from app.live.runs import LiveLimits, RunManager


@dataclass
class _Run:
    """The parts of a LiveRun the rule reads."""

    drilling: bool = False
    stall_timeout_s: float = 0.1
    lag_base_s: float | None = None
    stopped: bool = False
    rec: Any = None

    def __post_init__(self) -> None:
        self.rec = SimpleNamespace(settings=SimpleNamespace(stall_timeout_s=self.stall_timeout_s))


@dataclass
class _Manager:
    """The parts of a RunManager the rule uses; its halts recorded."""

    limits: LiveLimits = field(default_factory=LiveLimits)
    halts: list[tuple[str, str]] = field(default_factory=list)

    def halt(self, lr: _Run, reason: str, *, origin: str) -> None:
        self.halts.append((origin, reason))
        lr.stopped = True

    def check(self, lr: _Run, t_s: float, arrived_s: float) -> float:
        return RunManager.check_lag(self, lr, t_s, arrived_s)  # type: ignore[arg-type]


def test_a_robot_on_time_is_never_stopped_whatever_its_clock_offset() -> None:
    m, lr = _Manager(), _Run(drilling=True)
    for k in range(5000):  # 5 s of 1 kHz messages, the robot's clock 1,000 s behind the server's
        t = k * 1e-3
        assert m.check(lr, t, 1000.0 + t + (k % 7) * 1e-3) < 0.01  # jitter of up to 6 ms
    assert m.halts == []


def test_no_stop_before_drilling_however_late_the_samples_are() -> None:
    m, lr = _Manager(), _Run(drilling=False)
    for k in range(100):  # each message 1 s later than the one before: not drilling
        assert m.check(lr, k * 1e-3, 5.0 + k * 1.0) == 0.0
    assert m.halts == []
    assert lr.lag_base_s == pytest.approx(5.0 + 99 - 0.099)  # the reference followed


def test_while_drilling_the_stop_comes_at_the_limit_and_not_before() -> None:
    m, lr = _Manager(), _Run(drilling=True)
    m.check(lr, 0.0, 10.0)  # the reference: offset 10 s
    assert m.check(lr, 1.0, 11.499) == pytest.approx(0.499)
    assert m.halts == []
    assert m.check(lr, 2.0, 12.5) == pytest.approx(0.5)
    ((origin, reason),) = m.halts
    assert origin == "lag"
    assert reason.startswith("the samples arrive late: they reach the recognizer 500 ms later")
    assert "(limit 500 ms)" in reason
    m.check(lr, 3.0, 14.0)  # later, later still: one stop
    assert len(m.halts) == 1


def test_an_earlier_arrival_lowers_the_reference() -> None:
    m, lr = _Manager(), _Run(drilling=True)
    m.check(lr, 0.0, 10.3)  # this first message waited 0.3 s
    assert m.check(lr, 1.0, 11.0) == 0.0  # on time: the new reference (offset 10 s)
    assert m.check(lr, 2.0, 12.45) == pytest.approx(0.45)
    assert m.halts == []  # 0.75 s above the first message, 0.45 s above the least
    m.check(lr, 3.0, 13.5)
    assert len(m.halts) == 1


def test_a_longer_stall_timeout_is_the_limit() -> None:
    m, lr = _Manager(), _Run(drilling=True, stall_timeout_s=0.8)
    m.check(lr, 0.0, 10.0)
    m.check(lr, 1.0, 11.7)
    assert m.halts == []
    m.check(lr, 2.0, 12.9)
    ((_, reason),) = m.halts
    assert "(limit 800 ms)" in reason


def test_the_setting_is_the_limit_and_a_stopped_run_is_not_stopped_again() -> None:
    m, lr = _Manager(limits=LiveLimits(max_lag_s=0.2)), _Run(drilling=True)
    m.check(lr, 0.0, 10.0)
    m.check(lr, 1.0, 11.3)
    assert [o for o, _ in m.halts] == ["lag"]
    lr2 = _Run(drilling=True, stopped=True)  # stopped already (the recognizer, a manual STOP)
    m.check(lr2, 0.0, 10.0)
    assert m.check(lr2, 1.0, 12.0) == pytest.approx(1.0)
    assert len(m.halts) == 1
