"""Scenes as data: parsing, the generated MJCF, and the physics sanity checks."""

import json
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from legion.compose import physics
from legion.compose.physics import check_scene
from legion.compose.scenes import (
    OBJECT_KINDS,
    builtin_scenes,
    get_scene,
    parse_scenes,
)
from legion.errors import LegionError


@pytest.mark.parametrize("name", sorted(builtin_scenes()))
def test_every_builtin_scene_compiles_and_passes_its_physics_checks(name):
    scene = get_scene(name)
    model, data = scene.compile()
    assert model.nmocap == 1 and model.nu == 2, "the arm once: one mocap body, two fingers"
    assert model.neq == 1, "one mocap weld"
    for obj in scene.objects:
        kind = obj.object_kind
        for body in kind.bodies:
            assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, kind.scene_name(body)) >= 0
    report = check_scene(scene)
    assert report.ok, report.problems
    assert report.layouts >= 5  # nominal, two corners, seeded draws
    assert report.states[0] == "start"


def test_table_scene_has_the_six_objects_and_its_start_states():
    table = get_scene("table")
    assert set(table.kinds) == {"puck", "drawer", "window", "buttonbox", "faucet", "plug"}
    starts = {o.kind: o.start_state for o in table.objects}
    assert starts["window"] == "open" and starts["drawer"] == "closed"
    assert starts["plug"] == "plugged"


def test_generated_model_is_self_contained_and_renames_clashing_names(tmp_path, monkeypatch):
    monkeypatch.setenv("LEGION_CACHE", str(tmp_path))
    table = get_scene("table")
    path = table.model_path(checked=False)
    assert path.parent == tmp_path / "scenes" and path.name.startswith("scene-table-")
    root = ET.fromstring(path.read_text())
    files = [e.attrib["file"] for e in root.iter() if "file" in e.attrib]
    assert files and all(f.startswith("/") for f in files), "asset paths must be absolute"
    assert not list(root.iter("include"))
    names = [e.attrib.get("name") for e in root.iter("body")]
    assert "box" in names and "plug_box" in names  # button box keeps it, the plug wall is renamed
    geoms = [e.attrib.get("name") for e in root.iter("geom")]
    assert geoms.count("objGeom") == 1 and "drawer_objGeom" in geoms
    sites = [e.attrib.get("name") for e in root.iter("site")]
    assert sites.count("goal") == 1, "one shared goal site"
    # the same text gives the same file; loading it from elsewhere works
    assert table.model_path(checked=False) == path
    mujoco.MjModel.from_xml_path(str(path))


def test_place_puts_objects_at_the_layout_in_the_requested_state():
    table = get_scene("table")
    model, data = table.compile()
    layout = table.layout_bounds()[1]  # the high corner
    table.place(model, data, layout, {"drawer": "open"})
    mujoco.mj_forward(model, data)
    parts = table.split_layout(layout)
    np.testing.assert_allclose(model.body("drawer").pos, parts["drawer"])
    j = model.joint("objjoint")
    np.testing.assert_allclose(data.qpos[j.qposadr[0] : j.qposadr[0] + 3], parts["puck"])
    assert data.qpos[model.joint("goal_slidey").qposadr[0]] == pytest.approx(-0.15)
    assert data.qpos[model.joint("window_slide").qposadr[0]] == pytest.approx(0.2)  # open
    plug = model.joint("plug1_joint").qposadr[0]
    np.testing.assert_allclose(data.qpos[plug : plug + 3], parts["plug"] + [0.044, 0, 0.131])


def test_layout_vector_order_and_bounds():
    table = get_scene("table")
    low, high = table.layout_bounds()
    assert low.shape == (3 * len(table.layout_keys),)
    assert np.all(low <= high)
    assert table.layout_keys[: len(table.objects)] == table.kinds
    assert "goal:push" in table.layout_keys
    with pytest.raises(LegionError, match="a layout has"):
        table.split_layout(np.zeros(4))


def test_physics_check_finds_interpenetration_and_overlap():
    bad = parse_scenes(
        """
bad:
  objects:
    puck: {pos: [0.0, 0.85, 0.05]}
    buttonbox: {pos: [0.0, 0.85, 0.115]}
    window: {pos: [0.1, 0.85, 0.2]}
"""
    )["bad"]
    report = check_scene(bad)
    assert not report.ok
    text = " ".join(report.problems)
    assert "interpenetrate" in text and "overlap" in text
    assert "moved" in text, "the puck inside the button box does not stay put"


def test_physics_checks_cover_every_start_state_of_a_subtask():
    assert [label for label, _ in physics.start_states(get_scene("table"))] == [
        "start",
        "drawer open",
        "window closed",
    ]
    # The closed drawer leaves room for the puck; the drawer open for drawer-close hits it.
    scene = parse_scenes(
        "s:\n  objects:\n    drawer: {pos: [0.0, 0.9, 0.0]}\n    puck: {pos: [0.0, 0.72, 0.02]}\n"
    )["s"]
    report = check_scene(scene)
    assert report.states == ["start", "drawer open"]
    assert report.problems and all("drawer open" in p for p in report.problems)
    assert any("drawer and puck interpenetrate" in p for p in report.problems)


def test_a_scene_edited_only_in_its_jitter_is_checked_again(tmp_path, monkeypatch):
    monkeypatch.setenv("LEGION_CACHE", str(tmp_path))
    calls = []
    real = physics.check_scene
    monkeypatch.setattr(physics, "check_scene", lambda s: calls.append(s.name) or real(s))
    text = "s:\n  objects:\n    puck: {{pos: [0.0, 0.6, 0.02], jitter: [{j}, {j}, 0.0]}}\n"
    still, jittered = (parse_scenes(text.format(j=j))["s"] for j in (0.0, 0.02))
    assert still.model_xml() == jittered.model_xml(), "jitter is not part of the model"
    still.model_path()
    still.model_path()
    assert calls == ["s"], "a passing check is remembered"
    jittered.model_path()
    assert calls == ["s", "s"], "the same model with another jitter is checked again"
    assert len(list((tmp_path / "scenes").glob("*.checked"))) == 2


@pytest.mark.parametrize(
    "text, message",
    [
        ("t:\n  objects:\n    sofa: {pos: [0, 0.6, 0]}\n", "unknown object kind"),
        ("t:\n  objects:\n    drawr: {pos: [0, 0.6, 0]}\n", "closest: drawer"),
        ("t:\n  objects:\n    puck: {pos: [0, 0.6]}\n", "three numbers"),
        ("t:\n  objects:\n    puck: {jitter: [0, 0, 0]}\n", "'pos' is required"),
        ("t:\n  objects:\n    drawer: {pos: [0, 0.9, 0], state: ajar}\n", "unknown state"),
        ("t:\n  objects:\n    puck: {pos: [0, 0.6, 0], colour: red}\n", "unknown field"),
        ("T!:\n  objects:\n    puck: {pos: [0, 0.6, 0]}\n", "scene name"),
        ("t:\n  home: [0, 0.6, 0.2]\n", "field 'objects'"),
        ("- a list\n", "top level"),
    ],
)
def test_scene_file_errors_name_the_problem(text, message):
    with pytest.raises(LegionError, match=message):
        parse_scenes(text, "my.yaml")


def test_unknown_scene_lists_the_closest():
    with pytest.raises(LegionError, match="closest: table"):
        get_scene("tabel")


def test_every_object_kind_builds_alone():
    for kind in OBJECT_KINDS:
        scene = parse_scenes(f"solo:\n  objects:\n    {kind}: {{pos: [0.0, 0.8, 0.0]}}\n")["solo"]
        model, _ = scene.compile(checked=False)
        assert model.nbody > 30, kind


def test_cli_check_scenes_reports_layouts_and_start_states(capsys):
    from legion.cli import main

    assert main(["compose", "--check-scenes", "--format", "json"]) == 0
    reports = {r["scene"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(reports) == set(builtin_scenes())
    table = reports["table"]
    assert table["problems"] == [] and table["layouts"] == 6
    assert table["states"] == ["start", "drawer open", "window closed"]
