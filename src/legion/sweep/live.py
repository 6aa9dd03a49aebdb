"""The sweep's status table kept in place on a terminal.

On a TTY the table is a footer: each event line is printed above it and the table is
redrawn below (ANSI: move the cursor up over the old table and clear to the end of the
screen). Elsewhere (a log file, a pipe, a Slurm job's output) every line and every table is
printed in turn, as plain text.
"""

from __future__ import annotations

import sys
from typing import TextIO

#: Cursor up N lines to the start of the line, then clear to the end of the screen.
_UP, _CLEAR = "\x1b[{n}F", "\x1b[J"


class LiveLog:
    """``line(text)`` for events, ``table(text)`` for the status table."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._table = ""
        self._shown = 0

    def _erase(self) -> None:
        if self._shown:
            self.stream.write(_UP.format(n=self._shown) + _CLEAR)
            self._shown = 0

    def _draw(self) -> None:
        if self._table:
            self.stream.write(self._table + "\n")
            self._shown = self._table.count("\n") + 1

    def line(self, text: str) -> None:
        if self.tty:
            self._erase()
            self.stream.write(text + "\n")
            self._draw()
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def table(self, text: str) -> None:
        if self.tty:
            self._erase()
            self._table = text
            self._draw()
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
