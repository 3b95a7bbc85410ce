"""One error type the CLI turns into a single line: what went wrong and where."""

from __future__ import annotations

import unicodedata
from pathlib import Path


class TritoolError(Exception):
    """A user-facing failure: bad input, a bad option, a corrupt file.

    `where` names the file (and row/record when known) so the one-line message is actionable.
    """

    def __init__(self, message: str, where: str | Path | None = None):
        self.message = message
        self.where = None if where is None else str(where)
        super().__init__(self.one_line())

    def __reduce__(self):  # pickled (pool processes, Ray tasks) with its message and where, not one_line()
        return type(self), (self.message, self.where)

    def one_line(self) -> str:
        text = " ".join(str(self.message).split())
        return f"{self.where}: {text}" if self.where else text


# Characters that reorder or break the text around them on a terminal or a page (Trojan Source):
# the Unicode bidirectional embeddings, overrides, isolates and marks.
_BIDI_CONTROLS = frozenset(map(chr, (0x061C, 0x200E, 0x200F, *range(0x202A, 0x202F), *range(0x2066, 0x206A))))


def printable(text) -> str:
    """User-controlled text (a name, a path, a message quoting them) as one printable line, shown
    literally: control characters (ESC, NUL, newline, tab, C1 codes), line/paragraph separators and bidi
    controls become \\xNN / \\uNNNN escapes; a lone surrogate from a non-UTF-8 file name (Python decodes
    such bytes with surrogateescape) becomes the \\xNN of its byte. Other text is unchanged."""
    s = str(text)
    if s.isprintable():  # the common case; False for everything escaped below (and for some spaces)
        return s
    out = []
    for ch in s:
        o = ord(ch)
        if 0xDC80 <= o <= 0xDCFF:
            out.append(f"\\x{o - 0xDC00:02x}")
        elif unicodedata.category(ch) in ("Cc", "Cs", "Zl", "Zp") or ch in _BIDI_CONTROLS:
            out.append(f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}")
        else:
            out.append(ch)
    return "".join(out)


def is_utf8(text: str) -> bool:
    """False for a str that cannot be written as UTF-8 (lone surrogates: a non-UTF-8 file name or argument)."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def require_utf8(text: str, what: str = "file name", where: str | Path | None = None) -> str:
    """`text` if it is valid UTF-8, else a TritoolError at `where` (default: the text itself, printed
    escaped): Arrow and JSON store names as UTF-8, and pyarrow cannot even open a path that is not."""
    if not is_utf8(text):
        raise TritoolError(f"{what} is not valid UTF-8 (tritool stores names and paths as UTF-8); rename it",
                           text if where is None else where)
    return text
