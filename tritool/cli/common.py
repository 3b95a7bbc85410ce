"""What every verb shares: the console, one-line errors, progress bars, and how user-controlled text (scene,
camera and file names, paths, messages quoting them) reaches the terminal. Option values: cli/values.py."""

from __future__ import annotations

import contextlib
import sys
from typing import Iterator

import typer
from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)
from rich.text import Text

from tritool.errors import TritoolError, is_utf8, printable

# Wide enough for the tables when output goes to a file or CI log (rich assumes 80 columns there).
console = Console(stderr=True, width=None if sys.stderr.isatty() else 140)
out = Console(width=None if sys.stdout.isatty() else 140)


def shown(*parts) -> Text:
    """A line (or table cell) for the console. Every part is printed literally, never read as rich markup
    (a scene named "[/bold]oops" would crash rich) or emoji codes, with control characters, bidi controls
    and non-UTF-8 bytes escaped (`tritool.errors.printable`: an ESC in a name must not reach the terminal).
    A part is a value (str() of it) or a (text, style) pair for our own labels, e.g.
    `console.print(shown(("error:", "bold red"), " ", message))`."""
    return Text.assemble(*((printable(p[0]), p[1]) if isinstance(p, tuple) else printable(p) for p in parts))


@contextlib.contextmanager
def user_errors() -> Iterator[None]:
    """Turn TritoolError (and Ctrl-C) into one line on stderr and a non-zero exit."""
    try:
        yield
    except TritoolError as e:
        console.print(shown(("error:", "bold red"), " ", e.one_line()), highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/]")
        raise typer.Exit(130) from None


def refuse_non_utf8_args(argv: list[str]) -> None:
    """One line and exit 2 for a command-line argument that is not valid UTF-8 (a non-UTF-8 path for --out
    or an input, decoded by Python with surrogateescape): pyarrow cannot open such a path and Arrow/JSON
    cannot store such a name, so it would fail later with a UnicodeEncodeError traceback, after creating
    output. Checked before any verb runs."""
    for arg in argv:
        if not is_utf8(arg):
            console.print(shown(("error:", "bold red"), " ", arg, ": command-line argument is not valid UTF-8 "
                                "(tritool stores names and paths as UTF-8); rename the file or folder"),
                          highlight=False, soft_wrap=True)
            raise SystemExit(2)


class _InfoColumn(ProgressColumn):
    """The progress bar's free-text field (a unit or scene name, user-controlled), shown literally."""

    def render(self, task) -> Text:
        return shown(task.fields.get("info", ""))


def progress(transient: bool = False) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        _InfoColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=transient,
    )
