"""tritool's import graph, read from the source (ast, nothing imported), and its layers.

    python tools/import_graph.py [--out docs/architecture]   # writes docs/architecture.svg and .png

The layers run one way, lowest first: a module imports only modules of its own layer or a lower one
(`LAYERS`; tests/test_layers.py enforces it, with no import loop but type-only ones and `store/` a leaf).
Every import counts, also one inside a function: it runs as soon as that function does. Imports under
`if TYPE_CHECKING:` do not run and are left out.

The picture: one row per layer (lowest at the bottom), a box per room (top-level package or module), an
arrow per pair of rooms where one imports the other (thicker: more imports).
"""

from __future__ import annotations

import argparse
import ast
import collections
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "tritool"

# Lowest first. A room is a top-level package or module of tritool; rooms in one layer may import each other
# (no loops). `tritool` is the package's own __init__ (its __version__).
LAYERS: list[tuple[str, ...]] = [
    ("tritool", "errors", "atomic", "machine", "coerce"),  # one-line errors, temp + rename, this machine, typed values
    ("geometry",),  # se3, cameras, grids: pure
    ("store",),  # resumable output: shard writer, part records, output folders (a leaf)
    ("data", "shards"),  # frames: records, Arrow schema, shard reader, sources, decode; `tritool.shards` = its API
    ("model", "metrics"),  # the autoencoder; image metrics, scoring rows, tables, the report
    ("engine",),  # fit, eval-recon, checkpoints, time budget, thread count
    ("tokens",),  # token format, patchify, encode, reader, trajectories
    ("ray",),  # Ray Data readers
    ("jobs",),  # resumable jobs (ingest, export-tokens) and their unit runners
    ("policy", "synthetic", "view"),  # planning policies; synthetic data; Rerun / MCAP views
    ("bench",),  # benchmark drivers
    ("cli", "demo", "__main__"),  # the tritool command
]
LAYER_OF = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}
STORE_MAY_IMPORT = {"atomic", "errors"}  # store/ is a leaf


@dataclass(frozen=True)
class Import:
    source: str  # importing module, e.g. tritool.jobs.ingest
    target: str  # imported module, e.g. tritool.store.parts
    line: int
    in_function: bool


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def room(module: str) -> str:
    """tritool.jobs.ingest -> jobs; tritool -> tritool."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _type_checking_lines(tree: ast.AST) -> set[int]:
    """Line numbers inside `if TYPE_CHECKING:` blocks (imports there never run)."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else test.attr if isinstance(test, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                for child in node.body:
                    lines.update(range(child.lineno, child.end_lineno + 1))
    return lines


def _function_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            lines.update(range(node.lineno, node.end_lineno + 1))
    return lines


def imports(known: dict[str, Path] | None = None) -> list[Import]:
    """Every runtime import of a tritool module by a tritool module (`from pkg import submodule` names the
    submodule)."""
    known = modules() if known is None else known
    out = []
    for mod, path in known.items():
        tree = ast.parse(path.read_text(), str(path))
        typing_only, in_function = _type_checking_lines(tree), _function_lines(tree)
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)) or node.lineno in typing_only:
                continue
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
            for t in dict.fromkeys(targets):
                if t.split(".")[0] == "tritool" and t in known and t != mod:
                    out.append(Import(mod, t, node.lineno, node.lineno in in_function))
    return out


def upward(found: list[Import]) -> list[Import]:
    """Imports from a lower layer to a higher one, and store/ importing anything but atomic/errors."""
    bad = []
    for i in found:
        src, dst = room(i.source), room(i.target)
        if LAYER_OF[dst] > LAYER_OF[src] or (src == "store" and dst != "store" and dst not in STORE_MAY_IMPORT):
            bad.append(i)
    return bad


def loops(found: list[Import]) -> list[list[str]]:
    """The import loops: strongly connected groups of more than one module (Tarjan), each sorted."""
    graph = collections.defaultdict(set)
    for i in found:
        graph[i.source].add(i.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    groups = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(set(graph) | {t for ts in graph.values() for t in ts}):
        if v not in index:
            visit(v)
    return sorted(groups)


def room_edges(found: list[Import]) -> collections.Counter:
    return collections.Counter((room(i.source), room(i.target)) for i in found if room(i.source) != room(i.target))


def draw(found: list[Import], out: Path) -> list[Path]:
    """The layered picture (module docstring) as out.svg and out.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

    lines = _room_lines()
    pos = {}
    width = max(len(r) for r in LAYERS)
    for y, rooms in enumerate(LAYERS):
        shift = 0.0 if len(rooms) > 1 else (1.6 if y % 2 else -1.6)  # single rooms zigzag: arrows stay apart
        for k, r in enumerate(rooms):
            pos[r] = ((k + 0.5) * width / len(rooms) * 2.2 + shift, y * 1.6)
    fig, ax = plt.subplots(figsize=(11, 13))
    edges = room_edges(found)
    for (a, b), n in sorted(edges.items()):
        if a not in pos or b not in pos:
            continue
        (x0, y0), (x1, y1) = pos[a], pos[b]
        same = y0 == y1
        ax.add_patch(FancyArrowPatch((x0, y0 - 0.28), (x1, y1 + 0.28) if not same else (x1, y1 - 0.28),
                                     arrowstyle="-|>", mutation_scale=8, lw=0.3 + 0.2 * min(n, 12) ** 0.5,
                                     color="tab:red" if LAYER_OF[b] > LAYER_OF[a] else "0.4", alpha=0.45,
                                     connectionstyle="arc3,rad=0.35" if same else "arc3,rad=0.06",
                                     shrinkA=2, shrinkB=2))
    for r, (x, y) in pos.items():
        ax.add_patch(FancyBboxPatch((x - 1.0, y - 0.28), 2.0, 0.56, boxstyle="round,pad=0.02",
                                    fc="#e8f0fb" if r not in ("jobs", "store") else "#fdebd3", ec="0.3", lw=0.8))
        label = r if r in ("tritool", "__main__") else (f"{r}/" if (PACKAGE / r).is_dir() else f"{r}.py")
        ax.text(x, y + 0.06, label, ha="center", va="center", fontsize=10, family="monospace", weight="bold")
        ax.text(x, y - 0.15, f"{lines.get(r, 0):,} lines", ha="center", va="center", fontsize=7, color="0.35")
    for y, _ in enumerate(LAYERS):
        ax.text(-0.6, y * 1.6, f"{y}", ha="right", va="center", fontsize=9, color="0.5")
    ax.set_xlim(-1.2, width * 2.2 + 0.2)
    ax.set_ylim(-0.8, len(LAYERS) * 1.6 - 0.6)
    ax.axis("off")
    ax.set_title("tritool rooms by layer (lowest at the bottom); an arrow: imports (grey down or across, red up)",
                 fontsize=10)
    fig.tight_layout()
    written = []
    for ext in ("svg", "png"):
        path = out.with_suffix(f".{ext}")
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110, metadata={"Date": None} if ext == "svg" else None)
        written.append(path)
    plt.close(fig)
    return written


def _room_lines() -> collections.Counter:
    count: collections.Counter = collections.Counter()
    for m, p in modules().items():
        count[room(m)] += len(p.read_text().splitlines())
    return count


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "architecture", help="path without suffix")
    args = ap.parse_args(argv)
    found = imports()
    for i in upward(found):
        print(f"upward import: {i.source} -> {i.target} (line {i.line})")
    for group in loops(found):
        print(f"import loop: {' <-> '.join(group)}")
    for path in draw(found, args.out):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
