"""Reading and writing the CSV files of the metrics, with errors that name file, line and field.

Two layouts:

- success matrix (Table 1 layout): a header row whose first cell labels the task column
  (any text, e.g. ``task``) followed by the task names in stream order ("after training
  on …"), then one row per evaluated task, in the same order: its name and one success
  value in [0, 1] per column;
- loop curves (few-shot recall): a ``step`` column with the steps within the task and one
  success column per loop named ``loop1``, ``loop2``, …

Blank lines and lines whose first cell starts with ``#`` are skipped.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from legion.errors import LegionError
from legion.metrics._validate import FloatArray
from legion.metrics.lifelong import SuccessMatrix

__all__ = ["LoopCurves", "read_curves", "read_success_matrix", "write_success_matrix"]

_LOOP = re.compile(r"loop(\d+)", re.IGNORECASE)


@dataclass(frozen=True, eq=False)
class LoopCurves:
    """Success curves of one task over the loops of a repeated stream.

    ``steps`` (``n_points``,) are the steps within the task; ``success`` has shape
    ``(n_loops, n_points)``, rows in loop order, named by ``loops``.
    """

    steps: FloatArray
    loops: tuple[str, ...]
    success: FloatArray
    source: str


def _rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    """``(line number, cells)`` of the data rows of a CSV file (comments and blanks skipped)."""
    try:
        handle = path.open(newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise LegionError(f"{path}: no such file") from None
    except OSError as err:
        raise LegionError(f"{path}: cannot read ({err.strerror})") from None
    with handle:
        reader = csv.reader(handle)
        try:
            for cells in reader:
                cells = [cell.strip() for cell in cells]
                if not any(cells) or cells[0].startswith("#"):
                    continue
                yield reader.line_num, cells
        except UnicodeDecodeError:
            raise LegionError(f"{path}: not a UTF-8 text file") from None
        except csv.Error as err:
            raise LegionError(f"{path}: line {reader.line_num}: {err}") from None


def _header(path: Path, line: int, cells: list[str]) -> list[str]:
    """Header cells without trailing empty ones; a hint when the file is not comma-separated."""
    cells = list(cells)
    while cells and not cells[-1]:
        cells.pop()
    if len(cells) == 1 and any(mark in cells[0] for mark in ";\t"):
        raise LegionError(
            f"{path}: line {line}: expected comma-separated values, the header looks "
            "separated by semicolons or tabs"
        )
    return cells


def _number(text: str, where: str, low: float | None = None, high: float | None = None) -> float:
    try:
        value = float(text)
    except ValueError:
        shown = f"'{text}'" if text else "an empty cell"
        raise LegionError(f"{where}: {shown} is not a number") from None
    if not math.isfinite(value):
        raise LegionError(f"{where}: '{text}' is not a finite number")
    if high is None:
        if low is not None and value < low:
            raise LegionError(f"{where}: value {text} is below {low:g}")
    elif (low is not None and value < low) or value > high:
        raise LegionError(f"{where}: value {text} is outside [{low:g}, {high:g}]")
    return value


def read_success_matrix(path: str | Path) -> SuccessMatrix:
    """Read a success matrix in the Table 1 layout (see the module docstring).

    Raises :class:`~legion.errors.LegionError` naming the file, line and field when the
    matrix is not square in tasks, the row and column names differ, a cell is not a
    number or a value lies outside [0, 1].
    """
    path = Path(path)
    rows = list(_rows(path))
    if not rows:
        raise LegionError(f"{path}: empty file, expected a header row and one row per task")
    header_line, header = rows[0]
    header = _header(path, header_line, header)
    columns = header[1:]
    if not columns:
        raise LegionError(
            f"{path}: line {header_line}: the header names no 'after task' columns "
            "(expected: task, <task 1>, <task 2>, …)"
        )
    for index, name in enumerate(columns, start=2):
        if not name:
            raise LegionError(f"{path}: line {header_line}, column {index}: empty task name")
    body = rows[1:]
    if len(body) != len(columns):
        raise LegionError(
            f"{path}: {len(body)} task row(s) but {len(columns)} 'after task' column(s) in the "
            f"header (line {header_line}): the matrix must be square in tasks"
        )
    tasks: list[str] = []
    values = np.empty((len(body), len(columns)))
    for row_index, (line, cells) in enumerate(body):
        name = cells[0]
        if not name:
            raise LegionError(f"{path}: line {line}, column 1: empty task name")
        expected = columns[row_index]
        if name != expected:
            raise LegionError(
                f"{path}: line {line}, column 1: task '{name}' in row {row_index + 1} but the "
                f"header's column {row_index + 1} is '{expected}'; rows and columns must "
                "list the same tasks in the same order"
            )
        cells = cells[1:]
        while len(cells) > len(columns) and not cells[-1]:
            cells.pop()
        if len(cells) != len(columns):
            raise LegionError(
                f"{path}: line {line} (task '{name}'): {len(cells)} value(s), expected "
                f"{len(columns)}, one per column of the header"
            )
        for column_index, text in enumerate(cells):
            where = f"{path}: line {line}, column '{columns[column_index]}' (task '{name}')"
            values[row_index, column_index] = _number(text, where, 0.0, 1.0)
        tasks.append(name)
    return SuccessMatrix(tuple(tasks), values, source=str(path))


#: The one column of a multi-task run's success matrix (every task trained at once).
MULTITASK_COLUMN = "all-tasks"


def is_multitask_matrix(path: str | Path) -> bool:
    """Whether the file's header is ``task, all-tasks`` (a multi-task run's matrix)."""
    rows = list(_rows(Path(path)))
    return bool(rows) and _header(Path(path), *rows[0])[1:] == [MULTITASK_COLUMN]


def read_multitask_matrix(path: str | Path) -> tuple[tuple[str, ...], FloatArray]:
    """Read a multi-task run's success matrix: one row per task, one ``all-tasks`` column
    (success after training on every task at once). Returns ``(tasks, success)``."""
    path = Path(path)
    rows = list(_rows(path))
    if not rows or _header(path, *rows[0])[1:] != [MULTITASK_COLUMN]:
        raise LegionError(f"{path}: expected the header 'task,{MULTITASK_COLUMN}'")
    tasks, values = [], []
    for line, cells in rows[1:]:
        if not cells[0]:
            raise LegionError(f"{path}: line {line}, column 1: empty task name")
        if len([c for c in cells[1:] if c]) != 1:
            raise LegionError(f"{path}: line {line} (task '{cells[0]}'): expected one value")
        where = f"{path}: line {line}, column '{MULTITASK_COLUMN}' (task '{cells[0]}')"
        values.append(_number(cells[1], where, 0.0, 1.0))
        tasks.append(cells[0])
    if not tasks:
        raise LegionError(f"{path}: no task rows")
    return tuple(tasks), np.array(values)


def write_success_matrix(
    matrix: SuccessMatrix, path: str | Path, label: str = "task", digits: int | None = None
) -> None:
    """Write ``matrix`` in the layout :func:`read_success_matrix` reads.

    ``digits`` rounds the values (full precision by default).
    """
    path = Path(path)
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow([label, *matrix.tasks])
        for name, row in zip(matrix.tasks, matrix.values, strict=True):
            cells = [f"{v:.{digits}f}" if digits is not None else repr(float(v)) for v in row]
            writer.writerow([name, *cells])


def read_curves(path: str | Path) -> LoopCurves:
    """Read the success curves of one task over loops (``step``, ``loop1``, ``loop2``, …).

    Steps must be finite, non-negative and strictly increasing, success values in [0, 1],
    and there must be at least two loops and two rows. Errors name the file, line and
    column.
    """
    path = Path(path)
    rows = list(_rows(path))
    if not rows:
        raise LegionError(f"{path}: empty file, expected a header: step, loop1, loop2, …")
    header_line, header = rows[0]
    header = _header(path, header_line, header)
    step_column: int | None = None
    loops: list[tuple[int, int, str]] = []
    for index, name in enumerate(header):
        if name.lower() == "step":
            if step_column is not None:
                raise LegionError(f"{path}: line {header_line}: column 'step' appears twice")
            step_column = index
            continue
        match = _LOOP.fullmatch(name)
        if not match:
            shown = f"'{name}'" if name else "an empty name"
            raise LegionError(
                f"{path}: line {header_line}, column {index + 1}: unexpected column {shown}; "
                "expected 'step' and one success column per loop: 'loop1', 'loop2', …"
            )
        loops.append((int(match.group(1)), index, name))
    if step_column is None:
        raise LegionError(
            f"{path}: line {header_line}: no 'step' column (the steps within the task); "
            f"the header has: {', '.join(header)}"
        )
    numbers = [number for number, _, _ in loops]
    if len(set(numbers)) != len(numbers):
        duplicate = next(n for n in numbers if numbers.count(n) > 1)
        raise LegionError(f"{path}: line {header_line}: loop {duplicate} appears twice")
    if len(loops) < 2:
        raise LegionError(
            f"{path}: line {header_line}: {len(loops)} loop column(s); the improvement "
            "compares at least two (loop1, loop2, …)"
        )
    loops.sort()
    body = rows[1:]
    if len(body) < 2:
        raise LegionError(f"{path}: {len(body)} data row(s); at least two are needed")
    steps = np.empty(len(body))
    success = np.empty((len(loops), len(body)))
    for row_index, (line, cells) in enumerate(body):
        while len(cells) > len(header) and not cells[-1]:
            cells = cells[:-1]
        if len(cells) != len(header):
            raise LegionError(
                f"{path}: line {line}: {len(cells)} cell(s), the header has {len(header)}"
            )
        step = _number(cells[step_column], f"{path}: line {line}, column 'step'", 0.0)
        if row_index and step <= steps[row_index - 1]:
            raise LegionError(
                f"{path}: line {line}, column 'step': step {cells[step_column]} does not "
                f"follow the previous step {steps[row_index - 1]:g}; steps must increase"
            )
        steps[row_index] = step
        for loop_index, (_, column, name) in enumerate(loops):
            where = f"{path}: line {line}, column '{name}'"
            success[loop_index, row_index] = _number(cells[column], where, 0.0, 1.0)
    return LoopCurves(
        steps=steps,
        loops=tuple(name for _, _, name in loops),
        success=success,
        source=str(path),
    )
