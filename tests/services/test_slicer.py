"""Slicer markups: a plan's path to a Line markup (.mrk.json) and back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.errors import InvalidPath
from services.geometry import ScrewPath
from services.slicer import SCHEMA_URL, path_from_markups, path_to_markups

PATH = ScrewPath((1.5, -2.25, 10.0), (4.0, 3.0, 22.5))


def _slicer_written_line(positions: list[list[float]], **line_fields: object) -> dict:
    """A Line markup laid out as Slicer 5 saves one (fields and order of a saved file)."""
    return {
        "@schema": SCHEMA_URL,
        "markups": [
            {
                "type": "Line",
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(positions),
                "controlPoints": [
                    {
                        "id": str(k + 1),
                        "label": f"L-{k + 1}",
                        "description": "",
                        "associatedNodeID": "vtkMRMLScalarVolumeNode1",
                        "position": p,
                        "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                        "selected": True,
                        "locked": False,
                        "visibility": True,
                        "positionStatus": "defined",
                    }
                    for k, p in enumerate(positions)
                ],
                "measurements": [
                    {"name": "length", "enabled": True, "units": "mm", "printFormat": "%-#4.4g%s"}
                ],
                "display": {"visibility": True, "opacity": 1.0, "color": [0.4, 1.0, 1.0]},
                **line_fields,
            }
        ],
    }


def test_export_is_a_schema_shaped_line_with_entry_and_target() -> None:
    doc = path_to_markups(PATH, name="plan A")
    assert doc["@schema"] == SCHEMA_URL
    assert len(doc["markups"]) == 1
    line = doc["markups"][0]
    assert line["type"] == "Line"
    assert line["coordinateSystem"] == "LPS"
    assert line["coordinateUnits"] == "mm"
    assert line["name"] == "plan A"
    labels = [cp["label"] for cp in line["controlPoints"]]
    assert labels == ["entry", "target"]
    for cp in line["controlPoints"]:
        assert set(cp) >= {"id", "label", "position", "orientation", "positionStatus"}
        assert len(cp["orientation"]) == 9
        assert cp["positionStatus"] == "defined"
    np.testing.assert_allclose(line["controlPoints"][0]["position"], PATH.entry_mm, atol=0)
    np.testing.assert_allclose(line["controlPoints"][1]["position"], PATH.target_mm, atol=0)
    length = line["measurements"][0]
    assert length["name"] == "length"
    assert length["value"] == pytest.approx(PATH.length_mm, abs=1e-12)
    json.dumps(doc, allow_nan=False)  # plain JSON


def test_boundaries_become_a_second_fiducial_markup_at_their_depths() -> None:
    doc = path_to_markups(PATH, boundaries_mm={"B1": 0.5, "B2": 2.0, "B3": None, "B4": 9.75})
    assert [m["type"] for m in doc["markups"]] == ["Line", "Fiducial"]
    pts = doc["markups"][1]["controlPoints"]
    assert [p["label"] for p in pts] == ["B1", "B2", "B4"]
    for p, depth in zip(pts, (0.5, 2.0, 9.75), strict=True):
        np.testing.assert_allclose(p["position"], PATH.point_at(depth), atol=1e-12)
        assert p["description"] == f"depth {depth:.3f} mm"
        # the point lies on the line at that distance from the entry
        assert np.linalg.norm(np.asarray(p["position"]) - PATH.entry) == pytest.approx(depth)


@pytest.mark.parametrize("system", ["LPS", "RAS"])
def test_round_trip_through_json_keeps_the_path(system: str) -> None:
    text = json.dumps(path_to_markups(PATH, name="rt", coordinate_system=system))  # type: ignore[arg-type]
    back = path_from_markups(json.loads(text))
    np.testing.assert_allclose(back.path.entry_mm, PATH.entry_mm, atol=1e-12)
    np.testing.assert_allclose(back.path.target_mm, PATH.target_mm, atol=1e-12)
    assert back.name == "rt"


def test_ras_positions_are_written_with_x_and_y_negated() -> None:
    line = path_to_markups(PATH, coordinate_system="RAS")["markups"][0]
    assert line["coordinateSystem"] == "RAS"
    np.testing.assert_allclose(line["controlPoints"][0]["position"], [-1.5, 2.25, 10.0])


def test_import_of_a_slicer_saved_line() -> None:
    doc = _slicer_written_line([[-12.5, 30.0, 7.25], [-2.5, 35.0, 27.25]], name="L")
    got = path_from_markups(doc)
    assert got.path.entry_mm == (-12.5, 30.0, 7.25)
    assert got.path.target_mm == (-2.5, 35.0, 27.25)
    assert got.path.length_mm == pytest.approx(np.sqrt(100 + 25 + 400))
    assert got.name == "L"


def test_import_reads_ras_files_and_micrometres() -> None:
    ras = _slicer_written_line([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], coordinateSystem="RAS")
    got = path_from_markups(ras)
    assert got.path.entry_mm == (-1.0, -2.0, 3.0)
    assert got.path.target_mm == (-4.0, -5.0, 6.0)
    um = _slicer_written_line(
        [[1000.0, 0.0, 0.0], [1000.0, 0.0, 2500.0]],
        coordinateUnits=["um", "UCUM", "micrometer"],
    )
    got = path_from_markups(um)
    assert got.path.entry_mm == (1.0, 0.0, 0.0)
    assert got.path.length_mm == pytest.approx(2.5)


def test_import_skips_undefined_points_and_takes_the_first_line() -> None:
    doc = _slicer_written_line([[0.0, 0.0, 0.0], [9.0, 9.0, 9.0], [0.0, 0.0, 5.0]])
    doc["markups"][0]["controlPoints"][1]["positionStatus"] = "undefined"
    doc["markups"].insert(0, {"type": "Fiducial", "controlPoints": []})
    doc["markups"].append(_slicer_written_line([[7.0, 7.0, 7.0], [8.0, 8.0, 8.0]])["markups"][0])
    got = path_from_markups(doc)
    assert got.path.target_mm == (0.0, 0.0, 5.0)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({}, "'markups' list"),
        ({"markups": [{"type": "Fiducial"}]}, "no Line markup"),
        (_slicer_written_line([[0.0, 0.0, 0.0]]), "two defined control points"),
        (_slicer_written_line([[0.0, 0.0], [1.0, 1.0, 1.0]]), "three numbers"),
        (_slicer_written_line([[0.0, 0.0, "a"], [1.0, 1.0, 1.0]]), "must be numbers"),
        (_slicer_written_line([[0.0, 0.0, 1e400], [1.0, 1.0, 1.0]]), "finite"),
        (_slicer_written_line([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]), "coincide"),
        (_slicer_written_line([[0.0, 0.0, 0.0], [1e308, 1.0, 1.0]]), "outside"),
        (_slicer_written_line([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], coordinateUnits=[]), "'mm'"),
        (_slicer_written_line([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], coordinateSystem="IJK"), "LPS"),
        (_slicer_written_line([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], coordinateUnits="in"), "'mm'"),
    ],
)
def test_bad_files_are_refused_with_a_message_naming_the_problem(doc: dict, message: str) -> None:
    with pytest.raises(InvalidPath, match=message):
        path_from_markups(doc)


def test_export_refuses_unknown_boundaries_and_systems() -> None:
    with pytest.raises(InvalidPath, match="B1..B4"):
        path_to_markups(PATH, boundaries_mm={"B7": 1.0})
    with pytest.raises(InvalidPath, match="finite"):
        path_to_markups(PATH, boundaries_mm={"B1": float("nan")})
    with pytest.raises(InvalidPath, match="coordinate_system"):
        path_to_markups(PATH, coordinate_system="XYZ")  # type: ignore[arg-type]
