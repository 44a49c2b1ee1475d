"""Screw path geometry, points near the path, density profile and layer boundaries.

Spec sections 3 and 4 of ``drilling-model.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Boundaries"]


@dataclass(frozen=True)
class Boundaries:
    """Layer boundaries along a path (mm of depth): B1 start of cortical 1, B2 start of
    cancellous, B3 start of cortical 2, B4 far surface. A boundary not found is None."""

    B1: float | None
    B2: float | None
    B3: float | None
    B4: float | None

    @property
    def found(self) -> tuple[str, ...]:
        return tuple(n for n in ("B1", "B2", "B3", "B4") if getattr(self, n) is not None)
