"""Streams: named orderings, explicit lists, files, serialisation, errors."""

import json

import pytest

from legion.errors import LegionError
from legion.tasks import FEW_SHOT_TASKS, Stream, paper_tasks, parse_stream


def test_easy_to_hard_is_the_paper_order():
    s = parse_stream("easy-to-hard")
    assert s.tasks == paper_tasks()
    assert s.steps_per_task == 1_000_000 and s.loops == 1
    assert s.total_steps == 10_000_000


def test_reverse():
    assert parse_stream("reverse").tasks == paper_tasks()[::-1]


def test_random_is_seeded_permutation():
    a, b, c = (parse_stream("random", seed=s) for s in (1, 1, 2))
    assert a.tasks == b.tasks
    assert a.tasks != c.tasks
    assert sorted(a.tasks) == sorted(paper_tasks())


def test_few_shot_loops():
    s = parse_stream("few-shot")
    assert (
        s.tasks
        == FEW_SHOT_TASKS
        == (
            "reach",
            "push",
            "faucet-open",
            "button-press-topdown",
            "window-close",
        )
    )
    assert s.loops == 3
    assert len(s.schedule) == 15
    assert s.schedule[5] == (1, 0, "reach")
    assert parse_stream("few-shot", loops=2).loops == 2


def test_explicit_list_accepts_suffixes():
    s = parse_stream("reach-v3, drawer-close", steps_per_task=5000)
    assert s.tasks == ("reach", "drawer-close")
    assert s.steps_per_task == 5000


def test_round_trip_json():
    s = parse_stream("random", steps_per_task=123, seed=7)
    back = Stream.from_dict(json.loads(s.to_json()))
    assert back == s


def test_describe_is_printable():
    assert "reach → push" in parse_stream("easy-to-hard").describe()


@pytest.mark.parametrize(
    ("spec", "pattern"),
    [
        ("reach,,push", r"item 2 is empty"),
        ("reach,psh", r"item 2: unknown task 'psh'; closest: push"),
        ("easy-to-hrad", r"neither a named stream"),
        ("", r"empty stream spec"),
    ],
)
def test_malformed_stream_spec(spec, pattern):
    with pytest.raises(LegionError, match=pattern):
        parse_stream(spec)


def test_stream_file(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('tasks = ["reach", "push"]\nsteps_per_task = 100\nloops = 2\n')
    s = parse_stream(str(f))
    assert (s.tasks, s.steps_per_task, s.loops, s.name) == (("reach", "push"), 100, 2, "mine")


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ('tasks = ["reach"]\nsteps = 100\n', r"mine.toml:2: unknown field 'steps'"),
        ('tasks = ["reach", "pusj"]\n', r"mine.toml:1: field 'tasks': unknown task 'pusj'"),
        ('tasks = ["reach"]\n\nloops = "two"\n', r"mine.toml:3: field 'loops' must be an integer"),
    ],
)
def test_malformed_stream_file(tmp_path, text, pattern):
    f = tmp_path / "mine.toml"
    f.write_text(text)
    with pytest.raises(LegionError, match=pattern):
        parse_stream(str(f))


def test_invalid_stream_values():
    with pytest.raises(LegionError, match="steps_per_task must be >= 1"):
        Stream(tasks=("reach",), steps_per_task=0)
