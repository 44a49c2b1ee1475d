"""How uvicorn serves the app: timeouts and limits so that slow clients cannot starve it.

uvicorn holds a connection that sends half a request for ever (it has no timeout on the request
line and headers, only on an idle keep-alive connection), so a few thousand half-sent requests
(slowloris) use up the file descriptors and the health check fails. :func:`guarded_protocol`
is uvicorn's httptools protocol with two additions:

- **a header deadline**: a request's line and headers must be complete ``header_timeout_s``
  after its first byte (or after the connection opened); else the connection is closed;
- **a bound on connections still sending headers** (``max_pending``): past it, the oldest of
  them is closed. A real client sends its headers in one packet, so it is never the oldest.

Slow request bodies, TLS, per-client limits and many other abuses are a reverse proxy's work in
production (README, "Reverse proxy"); these limits keep a directly exposed server answering.
"""

from __future__ import annotations

import asyncio
import logging
import resource
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = [
    "GuardedHttpToolsProtocol",
    "ServerLimits",
    "guarded_protocol",
    "raise_fd_limit",
    "uvicorn_options",
]

log = logging.getLogger("bonedrill")


@dataclass(frozen=True)
class ServerLimits:
    """uvicorn's limits (the defaults are those of ``bonedrill serve``).

    Attributes
    ----------
    header_timeout_s : float
        A request line and its headers must arrive within this (s).
    max_pending : int
        Connections still sending their headers; past it the oldest is closed.
    limit_concurrency : int
        Connections plus running tasks; past it uvicorn answers 503 (the live websockets and
        watchers count).
    timeout_keep_alive_s : int
        An idle keep-alive connection is closed after this (s).
    backlog : int
        The listening socket's queue of connections not yet accepted.
    timeout_graceful_shutdown_s : int
        At shutdown, how long running requests may finish (s).
    """

    header_timeout_s: float = 10.0
    max_pending: int = 256
    limit_concurrency: int = 2000
    timeout_keep_alive_s: int = 5
    backlog: int = 2048
    timeout_graceful_shutdown_s: int = 10


_PENDING: weakref.WeakKeyDictionary[Any, OrderedDict[Any, None]] = weakref.WeakKeyDictionary()
"""Per server (its uvicorn ``ServerState``): the connections still sending headers, oldest first."""


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a header deadline; see :func:`guarded_protocol`."""

    header_timeout_s: float = ServerLimits.header_timeout_s
    max_pending: int = ServerLimits.max_pending
    _header_deadline: asyncio.TimerHandle | None = None

    def _pending(self) -> OrderedDict[Any, None]:
        return _PENDING.setdefault(self.server_state, OrderedDict())

    def _arm(self) -> None:
        if self._header_deadline is not None:
            return
        self._header_deadline = self.loop.call_later(self.header_timeout_s, self._too_slow)
        pending = self._pending()
        pending[self] = None
        while len(pending) > self.max_pending:
            oldest, _ = pending.popitem(last=False)
            oldest._close_waiting("more connections than allowed are sending headers")

    def _disarm(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None
        self._pending().pop(self, None)

    def _close_waiting(self, why: str) -> None:
        self._disarm()
        if not self.transport.is_closing():
            log.debug("closing %s: %s", self.client, why)
            self.transport.close()

    def _too_slow(self) -> None:
        self._header_deadline = None
        self._close_waiting(f"no complete request headers within {self.header_timeout_s:g} s")

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def data_received(self, data: bytes) -> None:
        if data and (self.cycle is None or self.cycle.response_complete):
            self._arm()  # a new request on a kept-alive connection
        super().data_received(data)

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def guarded_protocol(header_timeout_s: float, max_pending: int) -> type[asyncio.Protocol]:
    """:class:`GuardedHttpToolsProtocol` with these limits (uvicorn's ``http=`` option)."""
    if header_timeout_s <= 0 or max_pending < 1:
        raise ValueError("header_timeout_s must be > 0 and max_pending >= 1")
    return type(
        "GuardedHttpToolsProtocol",
        (GuardedHttpToolsProtocol,),
        {"header_timeout_s": float(header_timeout_s), "max_pending": int(max_pending)},
    )


def uvicorn_options(limits: ServerLimits | None = None) -> dict[str, Any]:
    """Keyword arguments of ``uvicorn.run`` / ``uvicorn.Config`` for these limits."""
    lim = limits or ServerLimits()
    return {
        "http": guarded_protocol(lim.header_timeout_s, lim.max_pending),
        "limit_concurrency": lim.limit_concurrency,
        "timeout_keep_alive": lim.timeout_keep_alive_s,
        "backlog": lim.backlog,
        "timeout_graceful_shutdown": lim.timeout_graceful_shutdown_s,
        "ws_max_size": 16 * 1024 * 1024,
        # permessage-deflate compresses on the event loop: the 3D viewer's cloud (15 MB for
        # 1 M points) held the loop, and every live run, for up to 1.5 s per browser opening
        "ws_per_message_deflate": False,
        # a robot whose link dies without a close frees its run for a resume within ~10 s
        "ws_ping_interval": 5.0,
        "ws_ping_timeout": 5.0,
    }


def raise_fd_limit(want: int = 65536) -> int:
    """Raise this process's soft open-file limit towards ``want`` (capped by the hard limit)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = want if hard == resource.RLIM_INFINITY else min(want, hard)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        except (ValueError, OSError):
            return soft
        return target
    return soft
