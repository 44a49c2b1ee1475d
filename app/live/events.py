"""Typed events of the live runs, and the bus that fans them out to subscribers.

The run manager publishes; the watch websockets, the viewer's live tip and the OpenIGTLink
publisher subscribe. Publishing is an append to a list (on the event loop, or thread-safe
through :meth:`EventBus.publish_threadsafe`); delivery happens on the watch tick, at the
watch rate: after a robot's answer has been sent while samples flow, on the run manager's
timer otherwise; never in front of a robot's answer. Subscribers are called on the event
loop and must not block: put the event in a queue, keep the newest, or write to a socket
without awaiting.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

log = logging.getLogger("bonedrill.live")

StopOrigin = Literal["recognizer", "watchdog", "lag", "manual", "storage", "takeover"]


@dataclass(frozen=True, slots=True)
class SamplesRecognized:
    """Samples of a run were recognized since the previous tick (one event per run a tick).

    ``message`` is the watchers' state message (JSON types: state, depth, thrust, switch
    positions, stop, ``n_samples``, ``stored_through``, decimated ``trace``), ``text`` the
    same as JSON (encoded once for all watchers); ``current`` says whether the run is its
    plan's connected (watched) run.
    """

    run_id: str
    plan_id: str
    n_samples: int
    stored_through: int
    current: bool
    message: dict[str, Any] = field(hash=False, compare=False)
    text: str = field(default="", compare=False)


@dataclass(frozen=True, slots=True)
class StateChanged:
    """The recognizer entered ``state`` at sample ``seq`` (switch position ``depth_mm``)."""

    run_id: str
    plan_id: str
    seq: int
    state: int
    state_name: str
    depth_mm: float


@dataclass(frozen=True, slots=True)
class StopIssued:
    """The run was stopped at sample ``seq`` (the first stop of a run only)."""

    run_id: str
    plan_id: str
    seq: int
    reason: str
    origin: StopOrigin


@dataclass(frozen=True, slots=True)
class RunEnded:
    """The run's connection (or demo feeder) ended; it may be resumed later."""

    run_id: str
    plan_id: str
    n_samples: int
    stored_through: int
    stop: bool
    reason: str | None


@dataclass(frozen=True, slots=True)
class RegistrationChanged:
    """The plan's ``bone_T_image`` changed (None: unregistered); consumers re-read it now."""

    plan_id: str
    bone_T_image: tuple[tuple[float, ...], ...] | None


RunEvent = SamplesRecognized | StateChanged | StopIssued | RunEnded | RegistrationChanged
Subscriber = Callable[[RunEvent], None]


class EventBus:
    """Queue events as they happen; hand them to every subscriber on :meth:`deliver`."""

    def __init__(self) -> None:
        self._pending: list[RunEvent] = []
        self._subscribers: list[Subscriber] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """The loop that delivers (set by the manager's start)."""
        self._loop = loop

    def subscribe(self, fn: Subscriber) -> Callable[[], None]:
        """Call ``fn(event)`` for every event from now on; returns the unsubscribe function."""
        self._subscribers.append(fn)

        def unsubscribe() -> None:
            with contextlib.suppress(ValueError):
                self._subscribers.remove(fn)

        return unsubscribe

    @property
    def n_subscribers(self) -> int:
        return len(self._subscribers)

    def publish(self, event: RunEvent) -> None:
        """Queue ``event`` (on the event loop; cheap: no subscriber runs here)."""
        self._pending.append(event)

    def publish_threadsafe(self, event: RunEvent) -> None:
        """Queue ``event`` from another thread (a route in the thread pool, say)."""
        loop = self._loop
        if loop is None or loop.is_closed():
            self._pending.append(event)  # nothing delivers yet; the first tick will
            return
        with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
            loop.call_soon_threadsafe(self._pending.append, event)

    def deliver(self, extra: list[RunEvent] | None = None) -> int:
        """Hand the queued events (then ``extra``) to every subscriber; how many events."""
        events, self._pending = self._pending, []
        if extra:
            events.extend(extra)
        for ev in events:
            for fn in list(self._subscribers):
                try:
                    fn(ev)
                except Exception:  # one broken subscriber never silences the others
                    log.exception("live event subscriber %r failed on %s", fn, type(ev).__name__)
        return len(events)
