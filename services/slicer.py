"""3D Slicer markups (``.mrk.json``): a screw path as a Line markup, and back.

The file follows Slicer's markups schema v1.0.3 (:data:`SCHEMA_URL`), as Slicer 5 writes it:
``{"@schema": ..., "markups": [{"type": "Line", "coordinateSystem": "LPS", "coordinateUnits":
"mm", "controlPoints": [{"id", "label", "position", "orientation", ...}, ...], "measurements":
[{"name": "length", ...}], "display": {...}}]}``.

Choices fixed here:

- **Frames.** A markup is in the patient frame (LPS, the DICOM convention, or RAS, as
  Slicer's scene is), never in bonedrill's image frame: export maps the image-frame path
  through the scan's ``patient_T_image`` (see :mod:`services.scan`) to LPS, and negates x and
  y for ``"RAS"``; import reads either system, maps RAS to LPS by negating x and y, then
  brings the points back to the image frame with the inverse of ``patient_T_image``. Units
  ``mm`` and ``um`` are read (``um`` divided by 1000), also in the DICOM code form
  ``["mm", "UCUM", "millimeter"]``.
- **Line.** ``markups[0]`` is a Line with two control points: the entry (label ``entry``,
  id ``"1"``) and the target (label ``target``, id ``"2"``). Import takes the first Line
  markup of the file and its first two *defined* control points, in file order, as entry and
  target (Slicer keeps the order in which they were placed).
- **Boundaries.** The found layer boundaries B1..B4 go into a second markup, a Fiducial
  (point list) with one control point per boundary at its depth along the path, labelled
  ``B1``.. and described ``"depth 1.234 mm"``. It is for display: import ignores it (the
  boundaries are recomputed from the scan).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from services.errors import InvalidPath
from services.geometry import ScrewPath, as_xyz

__all__ = [
    "SCHEMA_URL",
    "SlicerLine",
    "image_to_patient",
    "path_from_markups",
    "path_to_markups",
    "patient_to_image",
]

SCHEMA_URL = (
    "https://raw.githubusercontent.com/slicer/slicer/main/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)

_RAS_FROM_LPS = np.array([-1.0, -1.0, 1.0])
# Slicer's identity orientation in LPS files (its internal RAS identity seen from LPS).
_ORIENTATION_LPS = [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0]
_ORIENTATION_RAS = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
_BOUNDARY_NAMES = ("B1", "B2", "B3", "B4")
MAX_ABS_MM = 1e6
"""Largest accepted coordinate as written (a kilometre in mm): far beyond any scan."""


@dataclass(frozen=True)
class SlicerLine:
    """A screw path read from a Slicer Line markup.

    Attributes
    ----------
    path : ScrewPath
        Entry and target in the image frame, mm.
    entry_lps_mm, target_lps_mm : ndarray, shape (3,)
        The same points as the file has them, in patient LPS (mm).
    name : str
        The markup's name ("" when the file has none).
    """

    path: ScrewPath
    name: str
    entry_lps_mm: np.ndarray
    target_lps_mm: np.ndarray


def _transform(patient_T_image: np.ndarray | None) -> np.ndarray:
    if patient_T_image is None:
        return np.eye(4)
    m = np.asarray(patient_T_image, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InvalidPath("patient_T_image must be a finite 4x4 matrix")
    if not np.allclose(m[3], (0, 0, 0, 1)) or abs(float(np.linalg.det(m[:3, :3]))) < 1e-9:
        raise InvalidPath("patient_T_image must be an invertible affine (last row 0 0 0 1)")
    return m


def image_to_patient(points_mm: np.ndarray, patient_T_image: np.ndarray | None) -> np.ndarray:
    """Image-frame points ``(..., 3)`` in mm -> patient LPS (mm)."""
    m = _transform(patient_T_image)
    p = np.asarray(points_mm, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def patient_to_image(points_lps_mm: np.ndarray, patient_T_image: np.ndarray | None) -> np.ndarray:
    """Patient LPS points ``(..., 3)`` in mm -> the image frame (mm)."""
    m = _transform(patient_T_image)
    p = np.asarray(points_lps_mm, dtype=np.float64)
    return np.linalg.solve(m[:3, :3], (p - m[:3, 3]).T).T


def _control_point(
    point_id: str, label: str, p: np.ndarray, orientation: list[float], description: str = ""
) -> dict[str, Any]:
    return {
        "id": point_id,
        "label": label,
        "description": description,
        "associatedNodeID": "",
        "position": [float(v) for v in p],
        "orientation": list(orientation),
        "selected": True,
        "locked": False,
        "visibility": True,
        "positionStatus": "defined",
    }


def _display(color: tuple[float, float, float]) -> dict[str, Any]:
    return {
        "visibility": True,
        "opacity": 1.0,
        "color": list(color),
        "selectedColor": list(color),
        "propertiesLabelVisibility": True,
        "pointLabelsVisibility": True,
        "textScale": 3.0,
        "glyphType": "Sphere3D",
        "glyphScale": 1.0,
        "glyphSize": 5.0,
        "useGlyphScale": True,
    }


def path_to_markups(
    path: ScrewPath,
    *,
    name: str = "screw path",
    boundaries_mm: Mapping[str, float | None] | None = None,
    coordinate_system: Literal["LPS", "RAS"] = "LPS",
    patient_T_image: np.ndarray | None = None,
) -> dict[str, Any]:
    """The path as a Slicer markups document (a JSON-ready dict, schema v1.0.3).

    Parameters
    ----------
    path : ScrewPath
        Entry and target in the image frame (mm).
    name : str
        Name of the Line markup as Slicer shows it.
    boundaries_mm : mapping of "B1".."B4" to depth (mm) or None, optional
        Layer boundaries along the path; the found ones (finite) become a second, Fiducial
        markup named ``"<name> boundaries"``. None or no finite value: no second markup.
    coordinate_system : {"LPS", "RAS"}
        System of the written positions (LPS unchanged, RAS with x and y negated).
    patient_T_image : ndarray, shape (4, 4), optional
        The scan's image -> patient LPS transform; None means identity (a scan whose frame
        is assumed).

    Returns
    -------
    dict
        ``{"@schema": SCHEMA_URL, "markups": [line, (boundaries)]}``.

    Raises
    ------
    InvalidPath
        An unknown coordinate system or boundary name, or a non-finite depth.
    """
    if coordinate_system not in ("LPS", "RAS"):
        raise InvalidPath(f"coordinate_system must be 'LPS' or 'RAS', got {coordinate_system!r}")
    flip = _RAS_FROM_LPS if coordinate_system == "RAS" else np.ones(3)
    orientation = _ORIENTATION_RAS if coordinate_system == "RAS" else _ORIENTATION_LPS
    m = _transform(patient_T_image)

    def written(p_image: np.ndarray) -> np.ndarray:
        return image_to_patient(p_image, m) * flip

    line = {
        "type": "Line",
        "name": name,
        "coordinateSystem": coordinate_system,
        "coordinateUnits": "mm",
        "locked": False,
        "fixedNumberOfControlPoints": False,
        "labelFormat": "%N-%d",
        "lastUsedControlPointNumber": 2,
        "controlPoints": [
            _control_point("1", "entry", written(path.entry), orientation, "screw path entry E"),
            _control_point("2", "target", written(path.target), orientation, "screw path target T"),
        ],
        "measurements": [
            {
                "name": "length",
                "enabled": True,
                "value": path.length_mm,
                "units": "mm",
                "printFormat": "%-#4.4g%s",
            }
        ],
        "display": _display((0.4, 1.0, 1.0)),
    }
    markups: list[dict[str, Any]] = [line]
    points: list[dict[str, Any]] = []
    for key, depth in (boundaries_mm or {}).items():
        if key not in _BOUNDARY_NAMES:
            raise InvalidPath(f"boundary names are B1..B4, got {key!r}")
        if depth is None:
            continue
        if not math.isfinite(depth):
            raise InvalidPath(f"boundary {key} depth must be finite, got {depth!r}")
        p = written(path.point_at(float(depth)))
        points.append(
            _control_point(
                str(len(points) + 1), key, p, orientation, f"depth {float(depth):.3f} mm"
            )
        )
    if points:
        markups.append(
            {
                "type": "Fiducial",
                "name": f"{name} boundaries",
                "coordinateSystem": coordinate_system,
                "coordinateUnits": "mm",
                "locked": True,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(points),
                "controlPoints": points,
                "measurements": [],
                "display": _display((1.0, 0.5, 0.0)),
            }
        )
    return {"@schema": SCHEMA_URL, "markups": markups}


def _unit_scale(units: object) -> float:
    is_code = isinstance(units, Sequence) and not isinstance(units, str) and len(units) > 0
    code = units[0] if is_code else units  # type: ignore[index]
    if units is None or code == "mm":
        return 1.0
    if code == "um":
        return 1e-3
    raise InvalidPath(f"markups coordinateUnits must be 'mm' or 'um', got {units!r}")


def _position(cp: Mapping[str, Any], k: int) -> np.ndarray:
    pos = cp.get("position")
    if not isinstance(pos, Sequence) or isinstance(pos, str) or len(pos) != 3:
        raise InvalidPath(f"Line control point {k}: position must be three numbers, got {pos!r}")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in pos):
        raise InvalidPath(f"Line control point {k}: position must be numbers, got {pos!r}")
    p = np.asarray(pos, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise InvalidPath(f"Line control point {k}: position must be finite, got {pos!r}")
    if np.max(np.abs(p)) > MAX_ABS_MM:
        raise InvalidPath(
            f"Line control point {k}: position {pos!r} is outside +-{MAX_ABS_MM:g} mm"
        )
    return p


def path_from_markups(
    doc: Mapping[str, Any], *, patient_T_image: np.ndarray | None = None
) -> SlicerLine:
    """The screw path of a Slicer markups document's first Line markup.

    Parameters
    ----------
    doc : mapping
        A parsed ``.mrk.json`` (schema v1.0.x).
    patient_T_image : ndarray, shape (4, 4), optional
        The scan's image -> patient LPS transform (None: identity); the file's patient
        points are brought into the image frame with its inverse.

    Returns
    -------
    SlicerLine
        Entry = the Line's first defined control point, target = the second, in the image
        frame and mm (and as read, in LPS).

    Raises
    ------
    InvalidPath
        No ``markups`` list, no Line markup, fewer than two defined control points, a position
        that is not three finite numbers within :data:`MAX_ABS_MM`, an unknown coordinate
        system or unit, or entry and target at the same place.
    """
    if not isinstance(doc, Mapping) or not isinstance(doc.get("markups"), list):
        raise InvalidPath("a Slicer markups file needs a 'markups' list")
    lines = [m for m in doc["markups"] if isinstance(m, Mapping) and m.get("type") == "Line"]
    if not lines:
        kinds = [m.get("type") for m in doc["markups"] if isinstance(m, Mapping)]
        raise InvalidPath(f"the markups file has no Line markup (it has {kinds})")
    line = lines[0]
    system = line.get("coordinateSystem", "LPS")
    if system not in ("LPS", "RAS"):
        raise InvalidPath(f"markups coordinateSystem must be 'LPS' or 'RAS', got {system!r}")
    scale = _unit_scale(line.get("coordinateUnits", "mm"))
    cps = line.get("controlPoints")
    if not isinstance(cps, list):
        raise InvalidPath("the Line markup has no 'controlPoints' list")
    defined = [
        (k, cp)
        for k, cp in enumerate(cps)
        if isinstance(cp, Mapping) and cp.get("positionStatus", "defined") == "defined"
    ]
    if len(defined) < 2:
        raise InvalidPath(
            f"the Line markup needs two defined control points (entry, target), has {len(defined)}"
        )
    flip = _RAS_FROM_LPS if system == "RAS" else np.ones(3)
    entry_lps, target_lps = (_position(cp, k) * scale * flip for k, cp in defined[:2])
    m = _transform(patient_T_image)
    entry, target = patient_to_image(np.stack([entry_lps, target_lps]), m)
    name = line.get("name", "")
    return SlicerLine(
        path=ScrewPath(as_xyz(entry), as_xyz(target)),
        name=str(name or ""),
        entry_lps_mm=entry_lps,
        target_lps_mm=target_lps,
    )
