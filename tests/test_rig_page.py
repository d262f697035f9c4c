"""The measured pages of the mocap rig are their JSON's: docs/px4-rig.md and README's block
are what the generator makes of docs/px4-rig.json and designs/drone.sets.toml."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

from firmware_bridge.tools.rig import README_BEGIN, README_END, readme_block, render_page

ROOT = Path(__file__).resolve().parents[1]


def _inputs():
    results = json.loads((ROOT / "docs" / "px4-rig.json").read_text())
    sets = tomllib.loads((ROOT / "designs" / "drone.sets.toml").read_text())
    return results, sets


def test_the_rig_page_is_generated_from_its_json():
    results, sets = _inputs()
    assert (ROOT / "docs" / "px4-rig.md").read_text() == render_page(results, sets)


def test_the_readme_table_of_the_rig_is_generated_from_its_json():
    results, _ = _inputs()
    text = (ROOT / "README.md").read_text()
    block = text[text.index(README_BEGIN):text.index(README_END) + len(README_END)]
    assert block == readme_block(results)


def test_the_rig_json_holds_every_flight_the_page_names():
    results, _ = _inputs()
    names = [f["name"] for f in results["flights"]]
    assert len(names) == len(set(names)) and "wind-test-1" in names
    for f in results["flights"]:
        assert f["holds"] and all("truth" in h and "estimate" in h for h in f["holds"])
