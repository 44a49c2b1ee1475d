"""GET /api/meta (app/main.py's meta router): one table of the names, units and colours of
states and layers, as the recognizer, the viewer and the page use them. Moved from
test_plans.py."""

from __future__ import annotations

import pytest

from app.viewer import scene
from services import labels
from services.recognizer import DrillState


def test_meta_serves_the_names_and_colours_the_recognizer_and_viewer_use(client):
    r = client.get("/api/meta")
    assert r.status_code == 200
    m = r.json()
    states = {s["code"]: s for s in m["states"]}
    assert sorted(states) == [1, 2, 3, 4, 5]
    for code, s in states.items():
        assert s["name"] == DrillState(code).label  # the live messages' state_name
        assert labels.rgb(s["colour"]) == scene.STATE_COLOURS[code]
    layers = {la["code"]: la for la in m["layers"]}
    for code, la in layers.items():
        assert la["name"] == scene.LAYER_NAMES[code]
        assert labels.rgb(la["colour"]) == scene.LAYER_COLOURS[code]
    assert {k["key"] for k in m["layer_kinds"]} == {"cortical", "cancellous", "marrow"}
    assert labels.rgb(m["stop_colour"]) == scene.STOP_COLOUR
    assert "K_area" in m["units"]
    assert client.get("/api/meta", headers={"Authorization": ""}).status_code == 401


def test_rgb_refuses_a_malformed_colour():
    assert labels.rgb("#0a0B10") == (10, 11, 16)
    with pytest.raises(ValueError, match="rrggbb"):
        labels.rgb("#fff")


def test_health_needs_no_token(client):
    r = client.get("/api/health", headers={"Authorization": ""})
    assert r.status_code == 200
    assert r.json()["status"] == "ok"
