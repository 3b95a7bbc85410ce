"""The command line's kinds of values, one parser each, and the options every verb shares, defined once.

Parsers (each a one-line TritoolError naming the option): HxW sizes (`parse_hw`, `parse_hw_list`), fixed
counts of integers (`parse_ints`: --patch p_x,p_y,p_z, --grid S_x,S_y,S_z), integer lists (`parse_int_list`:
--cams 4,7, --seeds 0,1), names (`split_list`), and --part K/N (`parse_part`).
Options: `no_verify_option` (--no-verify) and `max_image_pixels_option` (--max-image-pixels, default
tritool.data.images.DEFAULT_MAX_IMAGE_PIXELS).
"""

from __future__ import annotations

import typer

from tritool.data.images import DEFAULT_MAX_IMAGE_PIXELS
from tritool.errors import TritoolError


def split_list(text: str | None) -> list[str] | None:
    """'a, b,,c' -> ['a', 'b', 'c']; None or nothing but commas -> None."""
    if text is None:
        return None
    items = [s.strip() for s in text.split(",") if s.strip()]
    return items or None


def parse_hw(text: str, option: str = "resolution") -> tuple[int, int]:
    """'320x512' -> (320, 512), with a clear error for '0x10' or 'abc'."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise TritoolError(f"{option} {text!r} must look like HxW, e.g. 320x512") from None
    if h <= 0 or w <= 0:
        raise TritoolError(f"{option} {text!r}: height and width must be positive")
    return h, w


def parse_hw_list(text: str | None, option: str = "resolution") -> list[tuple[int, int]] | None:
    """'320x512,576x1024' -> [(320, 512), (576, 1024)]; None -> None."""
    return [parse_hw(t, option) for t in split_list(text)] if text else None


_COUNT = {2: "two", 3: "three", 4: "four"}


def parse_ints(text: str, n: int, option: str, names: str) -> tuple[int, ...]:
    """Exactly n comma-separated integers, e.g. parse_ints("8,8,4", 3, "--patch", "p_x,p_y,p_z")."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != n:
        raise TritoolError(f"{option} takes {_COUNT.get(n, n)} integers {names}, got {text!r}")
    return values


def parse_int_list(text: str, option: str) -> tuple[int, ...]:
    """Comma-separated integers, at least one: '4,7' -> (4, 7)."""
    try:
        values = tuple(int(v) for v in split_list(text) or ())
    except ValueError:
        values = ()
    if not values:
        raise TritoolError(f"{option} takes comma-separated integers, got {text!r}")
    return values


def parse_part(text: str) -> tuple[int, int]:
    """--part K/N: the K-th of N slices (1 <= K <= N)."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise TritoolError(f"--part must look like K/N (e.g. 2/8), got {text!r}") from None
    if not (n >= 1 and 1 <= k <= n):
        raise TritoolError(f"--part {text}: need 1 <= K <= N")
    return k, n


def no_verify_option():
    return typer.Option(False, "--no-verify", help="Skip checking each shard against the sha256 its manifest records "
                        "(done once per shard before its first read).")


def max_image_pixels_option(help: str = "Refuse images whose header claims more pixels."):
    return typer.Option(DEFAULT_MAX_IMAGE_PIXELS, "--max-image-pixels", help=help)
