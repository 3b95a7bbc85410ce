"""Numbers and Markdown tables as every report writes them (eval-recon's tables, the benchmarks' .md files)."""

from __future__ import annotations

import math


def number(v, digits: int = 2) -> str:
    """v with `digits` decimals; "-" for none (None or nan), "inf" / "-inf" for an infinite one (an exact
    reconstruction's PSNR)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:.{digits}f}"


def interval(m: dict, scale: float = 1.0, digits: int = 2, signed: bool = False) -> str:
    """A mean with its interval, m = {"mean", "lo", "hi"}: "1.23 [1.01, 1.45]" (signed: "+1.23 [...]")."""
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    return f"{f.format(scale * m['mean'])} [{f.format(scale * m['lo'])}, {f.format(scale * m['hi'])}]"


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub Markdown table (no trailing newline); cells are written as given."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
