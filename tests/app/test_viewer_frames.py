"""Viewer orientation (issue 13): R/L/A/P/S/I letters and Slicer's axial camera, per frame."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.viewer.scene import PlannerScene, orientation_labels, patient_camera

LO, HI = np.array([0.0, 0.0, 0.0]), np.array([40.0, 30.0, 20.0])


def _frame(cols: list[list[float]]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.array(cols, dtype=float).T  # columns: image x, y, z in LPS
    return m


AXIAL = np.eye(4)
PRONE = _frame([[-1, 0, 0], [0, -1, 0], [0, 0, 1]])
CORONAL = _frame([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # rows L, columns down, slices to P
SAGITTAL = _frame([[0, 1, 0], [0, 0, -1], [-1, 0, 0]])


@pytest.mark.parametrize(
    ("frame", "letters"),
    [
        (AXIAL, ["L", "R", "P", "A", "S", "I"]),
        (PRONE, ["R", "L", "A", "P", "S", "I"]),
        (CORONAL, ["L", "R", "I", "S", "P", "A"]),
        (SAGITTAL, ["P", "A", "I", "S", "R", "L"]),
    ],
    ids=["axial", "prone", "coronal", "sagittal"],
)
def test_letters_name_the_patient_direction_of_each_face(
    frame: np.ndarray, letters: list[str]
) -> None:
    labels = orientation_labels(frame, LO, HI)
    assert [t for t, _ in labels] == letters
    centre = (LO + HI) / 2
    for k, (_, pos) in enumerate(labels):  # +x, -x, +y, -y, +z, -z, outside the box
        axis, sign = k // 2, 1 if k % 2 == 0 else -1
        assert sign * (pos[axis] - centre[axis]) > (HI - LO)[axis] / 2


def test_an_oblique_axis_gets_two_letters() -> None:
    c, s = np.cos(np.radians(40)), np.sin(np.radians(40))
    labels = orientation_labels(_frame([[c, -s, 0], [s, c, 0], [0, 0, 1]]), LO, HI)
    assert labels[0][0] == "LA"  # +x: mostly left, partly anterior


@pytest.mark.parametrize(
    "frame", [AXIAL, PRONE, CORONAL, SAGITTAL], ids=["axial", "prone", "coronal", "sagittal"]
)
def test_camera_looks_from_the_feet_with_anterior_up(frame: np.ndarray) -> None:
    pos, look, up = patient_camera(frame, LO, HI)
    r = frame[:3, :3]
    view = (look - pos) / np.linalg.norm(look - pos)
    np.testing.assert_allclose(r @ view, [0, 0, 1], atol=1e-12)  # towards the head
    np.testing.assert_allclose(r @ up, [0, -1, 0], atol=1e-12)  # anterior up
    right = np.cross(view, up)  # screen right: the patient's left (radiological)
    np.testing.assert_allclose(r @ right, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(look, (LO + HI) / 2)


class _Handle:
    def remove(self) -> None:
        pass


class _Scene:
    def __init__(self) -> None:
        self.labels: dict[str, str] = {}

    def add_label(self, name: str, text: str, **_: Any) -> _Handle:
        self.labels[name] = text
        return _Handle()


def test_assumed_frames_are_marked_on_the_view() -> None:
    fake = _Scene()
    PlannerScene(fake).show_orientation(AXIAL, LO, HI, assumed=True)  # type: ignore[arg-type]
    texts = set(fake.labels.values())
    assert {"L?", "R?", "A?", "P?", "S?", "I?"} <= texts
    assert any("not verified" in t for t in texts)
    fake = _Scene()
    PlannerScene(fake).show_orientation(PRONE, LO, HI, assumed=False)  # type: ignore[arg-type]
    assert set(fake.labels.values()) == {"L", "R", "A", "P", "S", "I"}
