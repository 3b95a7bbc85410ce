"""One error type the CLI turns into a single line: what went wrong and where."""

from __future__ import annotations

from pathlib import Path


class TritoolError(Exception):
    """A user-facing failure: bad input, a bad option, a corrupt file.

    `where` names the file (and row/record when known) so the one-line message is actionable.
    """

    def __init__(self, message: str, where: str | Path | None = None):
        self.message = message
        self.where = None if where is None else str(where)
        super().__init__(self.one_line())

    def one_line(self) -> str:
        text = " ".join(str(self.message).split())
        return f"{self.where}: {text}" if self.where else text
