"""Task catalogue: names, descriptions, user files and their errors."""

import pytest
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

from legion.errors import LegionError
from legion.tasks import builtin_catalogue, load_catalogue, paper_tasks

PAPER = (
    "reach",
    "push",
    "pick-place",
    "door-open",
    "faucet-open",
    "drawer-close",
    "button-press-topdown",
    "peg-unplug-side",
    "window-open",
    "window-close",
)


def test_every_metaworld_v3_task_is_in_the_catalogue():
    cat = builtin_catalogue()
    env_ids = {spec.env_id for spec in cat}
    assert env_ids == set(ALL_V3_ENVIRONMENTS)
    assert len(cat) == 50


def test_paper_tasks_in_easy_to_hard_order():
    assert paper_tasks() == PAPER


def test_each_task_has_three_distinct_descriptions():
    for spec in builtin_catalogue():
        assert len(spec.descriptions) >= 3, spec.name
        assert len(set(spec.descriptions)) == len(spec.descriptions), spec.name


def test_paper_faithful_descriptions_come_first():
    cat = builtin_catalogue()
    assert cat.get("reach").description == "Reach a goal position. Randomize the goal positions."
    assert cat.get("push").description.startswith("Push the puck to a goal.")
    assert cat.get("window-close").description == (
        "Push and close a window. Randomize window positions."
    )
    assert "Slide the window shut." in cat.get("window-close").descriptions


@pytest.mark.parametrize("name", ["reach", "reach-v3", "Reach-V3", " reach "])
def test_names_with_or_without_suffix(name):
    assert builtin_catalogue().get(name).env_id == "reach-v3"


def test_unknown_task_lists_closest_names():
    with pytest.raises(LegionError, match=r"unknown task 'drawer-clos'.*closest: drawer-close"):
        builtin_catalogue().get("drawer-clos")


def test_user_toml_adds_tasks_and_descriptions(tmp_path):
    f = tmp_path / "extra.toml"
    f.write_text(
        '[tasks.wipe-table]\nenv_id = "sweep-v3"\n'
        'descriptions = ["Wipe the table.", "Clear the puck away.", "Sweep the table clean."]\n'
        '[tasks.reach]\ndescriptions = ["Touch the target."]\n'
    )
    cat = load_catalogue(f)
    assert cat.get("wipe-table").env_id == "sweep-v3"
    assert cat.get("reach").descriptions[-1] == "Touch the target."
    assert cat.get("reach").descriptions[0] == builtin_catalogue().get("reach").description
    assert len(cat) == 51


def test_user_yaml_file(tmp_path):
    f = tmp_path / "extra.yaml"
    f.write_text(
        "tasks:\n  close-it:\n    env_id: window-close-v3\n    descriptions:\n"
        "      - Close it.\n      - Shut it.\n      - Push it closed.\n"
    )
    assert load_catalogue(f).get("close-it").env_id == "window-close-v3"


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (
            '[tasks.a]\nenv_id = "sweep-v3"\ndescriptions = "one"\n',
            r"extra.toml:3: field 'descriptions' of task 'a' must be a list",
        ),
        (
            '[tasks.a]\nenv_id = "sweep-v9"\ndescriptions = ["x", "y", "z"]\n',
            r"extra.toml:1: field 'env_id' of task 'a'.*closest: sweep-v3",
        ),
        (
            '# comment\n[tasks.a]\nenv_id = "sweep-v3"\ndescriptions = ["x"]\n',
            r"extra.toml:2: task 'a' has 1 description\(s\); at least 3",
        ),
        (
            '[tasks.a]\nenvid = "sweep-v3"\n',
            r"extra.toml:1: task 'a' has unknown field\(s\) \['envid'\]",
        ),
        ("[tasks.a\n", r"extra.toml: not valid TOML"),
        (
            '[tasks.a]\ndescriptions = ["x", "y", "z"]\n',
            r"extra.toml:1: task 'a' is not a Meta-World task; give it an 'env_id'",
        ),
    ],
)
def test_malformed_catalogue_names_file_line_and_field(tmp_path, text, pattern):
    f = tmp_path / "extra.toml"
    f.write_text(text)
    with pytest.raises(LegionError, match=pattern):
        load_catalogue(f)


def test_malformed_yaml_names_line(tmp_path):
    f = tmp_path / "extra.yaml"
    f.write_text("tasks:\n  a:\n    descriptions: [x, y\n")
    with pytest.raises(LegionError, match=r"extra.yaml:\d+: not valid YAML"):
        load_catalogue(f)


def test_missing_catalogue_file(tmp_path):
    with pytest.raises(LegionError, match="cannot read catalogue file"):
        load_catalogue(tmp_path / "nope.toml")
