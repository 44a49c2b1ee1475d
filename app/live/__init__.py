"""The real-time path: live runs fed by a websocket (or the demo simulator), stored as they go.

- :mod:`app.live.messages`: parse a client's samples, shape the JSON of answers.
- :mod:`app.live.runs`: ``LiveRun`` and ``RunManager`` (answer first, store alongside; one
  connected run per plan; stops from the recognizer, the watchdog, the monitor, storage).
- :mod:`app.live.writer`: the writer thread, group commit, sinks.
- :mod:`app.live.events`: typed run events and the bus that fans them out.
- :mod:`app.live.demo`: the wrench simulator streaming into a run.
"""

from app.live.events import (
    EventBus,
    RegistrationChanged,
    RunEnded,
    RunEvent,
    SamplesRecognized,
    StateChanged,
    StopIssued,
)
from app.live.messages import MAX_BATCH, parse_samples
from app.live.runs import MAX_IDLE_RUNS, Busy, LiveLimits, LiveRun, RateLimit, RunManager
from app.live.writer import RunWriter, StorageFailed, WriteJob

__all__ = [
    "MAX_BATCH",
    "MAX_IDLE_RUNS",
    "Busy",
    "EventBus",
    "LiveLimits",
    "LiveRun",
    "RateLimit",
    "RegistrationChanged",
    "RunEnded",
    "RunEvent",
    "RunManager",
    "RunWriter",
    "SamplesRecognized",
    "StateChanged",
    "StopIssued",
    "StorageFailed",
    "WriteJob",
    "parse_samples",
]
