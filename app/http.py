"""Small HTTP helpers shared by the routes: header values built safely."""

from __future__ import annotations

import re
from urllib.parse import quote

_UNSAFE_ASCII = re.compile(r"[^A-Za-z0-9._-]")


def content_disposition(filename: str, *, disposition: str = "attachment") -> str:
    """A ``Content-Disposition`` value for ``filename`` that no name can break (RFC 6266).

    ``filename=`` carries an ASCII fallback with every character outside ``[A-Za-z0-9._-]``
    replaced by ``_`` (no quote, backslash, semicolon, CR/LF or NUL survives, so no second
    parameter or header can be injected); ``filename*=`` carries the exact name, UTF-8 and
    percent-encoded (RFC 8187), which browsers prefer.
    """
    fallback = _UNSAFE_ASCII.sub("_", filename)[:200] or "download"
    exact = quote(filename, safe="")
    return f"{disposition}; filename=\"{fallback}\"; filename*=UTF-8''{exact}"
