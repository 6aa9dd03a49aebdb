"""CSV input of the metrics: the layouts, and errors that name file, line and field."""

from pathlib import Path

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import SuccessMatrix, read_curves, read_success_matrix, write_success_matrix

DATA = Path(__file__).parent / "data"

GOOD_MATRIX = """\
task,reach,push,pick-place
reach,1.0,0.8,0.6
push,0.0,1.0,0.9
pick-place,0.2,0.4,1.0
"""


def write(tmp_path: Path, text: str, name: str = "input.csv") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_reads_matrix_with_comments_and_blank_lines(tmp_path):
    path = write(tmp_path, "# a comment\n\n" + GOOD_MATRIX + "\n")
    matrix = read_success_matrix(path)
    assert matrix.tasks == ("reach", "push", "pick-place")
    np.testing.assert_allclose(matrix.values[2], [0.2, 0.4, 1.0])
    assert matrix.source == str(path)


def test_matrix_round_trip(tmp_path):
    original = SuccessMatrix.from_array(np.random.default_rng(0).uniform(size=(4, 4)))
    path = tmp_path / "out.csv"
    original.to_csv(path)
    again = SuccessMatrix.from_csv(path)
    assert again.tasks == original.tasks
    np.testing.assert_array_equal(again.values, original.values)
    write_success_matrix(original, path, digits=2)
    np.testing.assert_allclose(read_success_matrix(path).values, original.values, atol=0.005)


def test_matrix_not_square_in_tasks(tmp_path):
    path = write(tmp_path, GOOD_MATRIX.rsplit("\n", 2)[0] + "\n")  # drop the last row
    with pytest.raises(LegionError) as err:
        read_success_matrix(path)
    message = str(err.value)
    assert str(path) in message
    assert "2 task row(s) but 3 'after task' column(s)" in message
    assert "square in tasks" in message


def test_matrix_value_outside_unit_interval(tmp_path):
    path = write(tmp_path, GOOD_MATRIX.replace("push,0.0,1.0,0.9", "push,0.0,1.2,0.9"))
    with pytest.raises(LegionError) as err:
        read_success_matrix(path)
    message = str(err.value)
    assert message.startswith(f"{path}: line 3, column 'push' (task 'push')")
    assert "value 1.2 is outside [0, 1]" in message


@pytest.mark.parametrize(
    ("replace", "by", "expected"),
    [
        ("push,0.0,1.0,0.9", "push,0.0,x,0.9", "line 3, column 'push' (task 'push'): 'x' is not"),
        ("push,0.0,1.0,0.9", "push,0.0,,0.9", "an empty cell is not a number"),
        ("push,0.0,1.0,0.9", "push,0.0,nan,0.9", "'nan' is not a finite number"),
        ("push,0.0,1.0,0.9", "push,0.0,-0.1,0.9", "value -0.1 is outside [0, 1]"),
        ("push,0.0,1.0,0.9", "push,0.0,1.0", "line 3 (task 'push'): 2 value(s), expected 3"),
        ("push,0.0,1.0,0.9", "pull,0.0,1.0,0.9", "task 'pull' in row 2 but the header's"),
        ("task,reach,push,", "task,reach,,", "column 3: empty task name"),
    ],
)
def test_matrix_bad_cells(tmp_path, replace, by, expected):
    path = write(tmp_path, GOOD_MATRIX.replace(replace, by))
    with pytest.raises(LegionError) as err:
        read_success_matrix(path)
    assert str(path) in str(err.value)
    assert expected in str(err.value)


def test_matrix_trailing_commas_and_other_separators(tmp_path):
    trailing = GOOD_MATRIX.replace("\n", ",\n")
    assert read_success_matrix(write(tmp_path, trailing)).tasks == ("reach", "push", "pick-place")
    with pytest.raises(LegionError, match="semicolons or tabs"):
        read_success_matrix(write(tmp_path, GOOD_MATRIX.replace(",", ";")))


def test_matrix_missing_and_empty_files(tmp_path):
    with pytest.raises(LegionError, match="no such file"):
        read_success_matrix(tmp_path / "missing.csv")
    with pytest.raises(LegionError, match="empty file"):
        read_success_matrix(write(tmp_path, "# only a comment\n"))
    with pytest.raises(LegionError, match="names no 'after task' columns"):
        read_success_matrix(write(tmp_path, "task\n"))
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81task")
    with pytest.raises(LegionError, match="not a UTF-8"):
        read_success_matrix(binary)


GOOD_CURVES = """\
step,loop2,loop1
0,0.0,0.0
500,0.5,0.25
1000,1.0,0.5
"""


def test_reads_curves_in_loop_order(tmp_path):
    curves = read_curves(write(tmp_path, GOOD_CURVES))
    assert curves.loops == ("loop1", "loop2")
    np.testing.assert_allclose(curves.steps, [0, 500, 1000])
    np.testing.assert_allclose(curves.success[0], [0.0, 0.25, 0.5])
    np.testing.assert_allclose(curves.success[1], [0.0, 0.5, 1.0])


def test_shipped_curves_example():
    curves = read_curves(DATA / "fewshot_curves_example.csv")
    assert curves.loops == ("loop1", "loop2", "loop3")
    assert curves.steps[-1] == 1_000_000


def test_curves_without_step_column(tmp_path):
    path = write(tmp_path, GOOD_CURVES.replace("step,", "steps,"))
    with pytest.raises(LegionError) as err:
        read_curves(path)
    message = str(err.value)
    assert str(path) in message and "line 1" in message
    assert "'steps'" in message and "'step'" in message


def test_curves_without_any_step(tmp_path):
    text = "loop1,loop2\n0.0,0.1\n0.2,0.3\n"
    with pytest.raises(LegionError, match=r"line 1: no 'step' column"):
        read_curves(write(tmp_path, text))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("step,loop1\n0,0\n1,1\n", "1 loop column(s)"),
        ("step,loop1,loop1\n0,0,0\n1,1,1\n", "loop 1 appears twice"),
        ("step,loop1,loop2\n0,0,0\n", "1 data row(s)"),
        ("step,loop1,loop2\n0,0,0\n0,1,1\n", "line 3, column 'step': step 0 does not follow"),
        ("step,loop1,loop2\n0,0,0\n-5,1,1\n", "line 3, column 'step': value -5 is below 0"),
        ("step,loop1,loop2\n0,0,0\n10,1,1.5\n", "line 3, column 'loop2': value 1.5 is outside"),
        ("step,loop1,loop2\n0,0,0\n10,1\n", "line 3: 2 cell(s), the header has 3"),
        ("step,loop1,loop2\n0,0,0\n10,1,one\n", "line 3, column 'loop2': 'one' is not a number"),
        ("step,loop1,run2\n0,0,0\n10,1,1\n", "column 3: unexpected column 'run2'"),
    ],
)
def test_curves_bad_input(tmp_path, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(LegionError) as err:
        read_curves(path)
    assert str(err.value).startswith(str(path))
    assert expected in str(err.value)
