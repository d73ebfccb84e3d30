"""The Foxglove layout in docs/foxglove names only channels, fields and frames the run log has."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from reflexd.daemon.runlog.scene import FRAMES, SCENE_TOPICS
from reflexd.daemon.runlog.schemas import CHANNELS

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "reflexd-layout.json"
_PATH = re.compile(r"^(/[a-z_/]+)\.([a-z_]+)(\[(\d+)\])?$")


def _panels():
    return json.loads(LAYOUT.read_text())["configById"]


def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_layout_places_every_panel_it_configures():
    layout = json.loads(LAYOUT.read_text())
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])


@pytest.mark.parametrize("panel", sorted(k for k in _panels() if k.startswith("Plot!")))
def test_every_plotted_path_is_a_logged_field(panel):
    paths = [p["value"] for p in _panels()[panel]["paths"]]
    assert paths
    for value in paths:
        m = _PATH.match(value)
        assert m, value
        topic, field, _, index = m.groups()
        assert topic in CHANNELS, value
        prop = CHANNELS[topic][1]["properties"].get(field)
        assert prop is not None, value
        if index is not None:
            assert prop["type"] == "array" and int(index) < prop["maxItems"], value
        else:
            assert prop["type"] in ("number", "integer"), value


def test_the_3d_panel_shows_the_scene_topics_in_the_board_frame():
    (cfg,) = (v for k, v in _panels().items() if k.startswith("3D!"))
    assert set(cfg["topics"]) == set(SCENE_TOPICS)
    assert cfg["followTf"] == FRAMES[0]
