"""The live protocol's messages (spec section 10): parse a client's samples, shape answers.

Pure functions over JSON values; no storage, no event loop.
"""

from __future__ import annotations

import json
from typing import Any

from services.errors import InvalidSample
from services.recognizer import Sample

MAX_BATCH = 2_000
"""Most samples accepted in one message (2 s at 1 kHz). A message is recognized in one go on
the event loop, 10-15 us a sample, and stored in one job: beside messages of 20 000 another
session's answers took 0.8 s (p99), beside 2000 0.2 s; the stall timeout is 0.1 s."""
MAX_ABS_WRENCH = 1e6
"""Largest accepted force (N) or torque (N m) component: far beyond any drilling sensor, and
small enough that the recognizer's sums of them stay finite and exact to 1e-9 N."""
MAX_ABS_T_S = 1e9
"""Largest accepted |t| (s)."""
MAX_ABS_DEPTH_MM = 1e6
"""Largest accepted |depth_mm| (mm)."""


MAX_MESSAGE_BYTES = 1024 * 1024
"""Largest message read: twice a batch of MAX_BATCH samples at full float precision (about
0.5 MB); a larger one is refused before it is parsed, which would hold up every session."""

_encoder = json.JSONEncoder(allow_nan=False, default=float)


def dumps(msg: dict[str, Any]) -> str:
    """An answer or watcher message as JSON text (non-finite floats refused)."""
    return _encoder.encode(msg)


def loads(data: str | bytes) -> Any:
    """A message's JSON (a text frame, or a binary frame of UTF-8 JSON)."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise InvalidSample(
            f"a message of {len(data) / 2**20:.1f} MB is larger than the "
            f"{MAX_MESSAGE_BYTES / 2**20:.0f} MB accepted; send smaller batches"
        )
    try:
        return json.loads(data if isinstance(data, str) else data.decode())
    except UnicodeDecodeError:
        raise InvalidSample("a binary message must be UTF-8 encoded JSON") from None
    except json.JSONDecodeError as exc:
        raise InvalidSample(f"message is not JSON: {exc.msg} at position {exc.pos}") from None
    except (ValueError, RecursionError) as exc:  # too many digits, too deeply nested
        raise InvalidSample(f"message is not usable JSON: {exc}") from None


def parse_samples(message: Any) -> list[Sample]:
    """Samples of one client message (spec section 10): one sample or ``{"samples": [...]}``."""
    if not isinstance(message, dict):
        raise InvalidSample('a message must be a JSON object: a sample or {"samples": [...]}')
    if "samples" in message:
        raw = message["samples"]
        if not isinstance(raw, list) or not raw:
            raise InvalidSample("'samples' must be a non-empty list of samples")
        if len(raw) > MAX_BATCH:
            raise InvalidSample(f"a batch holds at most {MAX_BATCH} samples, got {len(raw)}")
    else:
        raw = [message]
    out = []
    for i, item in enumerate(raw):
        if not isinstance(item, dict):
            raise InvalidSample(f"sample {i}: must be an object with t, depth_mm and wrench")
        try:
            s = Sample.from_dict(item)
        except InvalidSample as exc:
            raise InvalidSample(f"sample {i}: {exc}") from None
        except (TypeError, ValueError, OverflowError) as exc:  # e.g. an integer beyond float
            raise InvalidSample(f"sample {i}: not usable as numbers ({exc})") from None
        _check_range(i, s)
        out.append(s)
    return out


def _check_range(i: int, s: Sample) -> None:
    """Refuse finite but absurd values: their sums would overflow or swamp the filter."""
    if not -MAX_ABS_T_S <= s.t_s <= MAX_ABS_T_S:
        raise InvalidSample(f"sample {i}: t {s.t_s!r} s is outside +-{MAX_ABS_T_S:g} s")
    d = s.depth_mm
    if d is not None and not -MAX_ABS_DEPTH_MM <= d <= MAX_ABS_DEPTH_MM:
        raise InvalidSample(f"sample {i}: depth_mm {d!r} is outside +-{MAX_ABS_DEPTH_MM:g} mm")
    w = s.wrench
    if max(w) > MAX_ABS_WRENCH or min(w) < -MAX_ABS_WRENCH:
        raise InvalidSample(
            f"sample {i}: wrench {list(w)!r} has a component outside +-{MAX_ABS_WRENCH:g} "
            "(N or N m)"
        )
