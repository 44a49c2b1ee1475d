"""Names, units and colours of the drilling states and layers: the one table everyone reads.

The recognizer's states (paper Fig. 6), the tip layers of a simulation
(``services.force.LAYER_*``) and the layer kinds of drilling-model.md section 11 are named and
coloured here once; the force plot, the 3D viewer and the web page (through ``GET /api/meta``)
take them from this module instead of keeping tables of their own.

Examples
--------
>>> STATES[4].name, STATES[4].colour
('cortical 2', '#7838c8')
>>> rgb(LAYERS[2].colour)
(40, 170, 90)
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "LAYERS",
    "LAYER_KINDS",
    "STATES",
    "STOP_COLOUR",
    "UNITS",
    "Label",
    "rgb",
]


@dataclass(frozen=True)
class Label:
    """One named code: ``code`` as the core uses it, ``key`` for machines, ``name`` for people."""

    code: int
    key: str
    name: str
    colour: str
    """``#rrggbb``."""


_CORTICAL1 = "#286edc"
_CANCELLOUS = "#28aa5a"
_CORTICAL2 = "#7838c8"
_MARROW = "#d9a441"

STATES: dict[int, Label] = {
    label.code: label
    for label in (
        Label(1, "non_contact", "non-contact", "#969696"),
        Label(2, "cortical_1", "cortical 1", _CORTICAL1),
        Label(3, "cancellous", "cancellous", _CANCELLOUS),
        Label(4, "cortical_2", "cortical 2", _CORTICAL2),
        Label(5, "penetrated", "penetrated", "#dc2828"),
    )
}
"""The recognizer's five states (``DrillState`` values 1..5)."""

LAYERS: dict[int, Label] = {
    label.code: label
    for label in (
        Label(0, "air", "air", "#aab0ba"),
        Label(1, "cortical_1", "cortical 1", _CORTICAL1),
        Label(2, "cancellous", "cancellous", _CANCELLOUS),
        Label(3, "cortical_2", "cortical 2", _CORTICAL2),
    )
}
"""The tip layers of a simulation (``services.force.LAYER_*`` codes 0..3)."""

LAYER_KINDS: dict[str, Label] = {
    label.key: label
    for label in (
        Label(1, "cortical", "cortical bone", _CORTICAL1),
        Label(2, "cancellous", "cancellous bone", _CANCELLOUS),
        Label(3, "marrow", "marrow canal", _MARROW),
    )
}
"""The kinds of ``Layer`` a path crosses (drilling-model.md section 11)."""

STOP_COLOUR = "#ff0000"
"""The drill's tip once the recognizer has sent STOP."""

UNITS: dict[str, str] = {
    "depth_mm": "mm of tip depth along the path, 0 at the entry",
    "force_N": "N",
    "bvtv": "bone volume / total volume swept by the drill, 0..1",
    "density": "mm^3 of bone removed per mm of feed (all layers together)",
    "K_area": "N per mm^2 of bone cross-section removed (resolution independent)",
    "E": "N per mm^2",
}
"""Units of the simulation's quantities, as the answers and the page state them."""


def rgb(colour: str) -> tuple[int, int, int]:
    """``#rrggbb`` as an (r, g, b) triple of 0..255 integers."""
    c = colour.lstrip("#")
    if len(c) != 6:
        raise ValueError(f"colour must be '#rrggbb', got {colour!r}")
    return (int(c[0:2], 16), int(c[2:4], 16), int(c[4:6], 16))
