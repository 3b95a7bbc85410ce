"""The layers of tritool run one way (DEVELOPERS.md "Layout"; the order is tools/import_graph.LAYERS).

An AST check of the source rather than import-linter: it needs no extra dependency, counts the imports inside
functions (they run as soon as the function does, and were how the old loops hid), leaves out only those
under `if TYPE_CHECKING:`, and the same reading draws docs/architecture.svg (tools/import_graph.py). It also
checks the length of the orchestrating functions, which import-linter cannot.
"""

import ast

import pytest

from tools.import_graph import LAYER_OF, LAYERS, PACKAGE, imports, loops, modules, room, upward

MAX_FUNCTION_LINES = 80  # in the rooms that orchestrate: a longer function is doing more than one job
ORCHESTRATORS = ("engine", "bench", "jobs")


@pytest.fixture(scope="module")
def found():
    return imports()


def test_every_room_has_a_layer():
    rooms = {room(m) for m in modules()}
    assert sorted(rooms - set(LAYER_OF)) == []
    assert len(LAYER_OF) == sum(len(rs) for rs in LAYERS)  # a room is in one layer only


def test_no_import_runs_up_the_layers(found):
    bad = [f"{i.source} -> {i.target} (line {i.line})" for i in upward(found)]
    assert bad == [], "imports from a lower layer to a higher one (or store/ beyond atomic, errors):\n" + "\n".join(bad)


def test_store_is_a_leaf(found):
    beyond = sorted({i.target for i in found if room(i.source) == "store" and room(i.target) not in
                     ("store", "atomic", "errors")})
    assert beyond == []


def test_no_import_loops(found):
    assert loops(found) == []


def test_the_unit_runners_never_import_each_other(found):
    pairs = {(i.source, i.target) for i in found}
    assert ("tritool.jobs.units", "tritool.jobs.ray_units") not in pairs
    assert ("tritool.jobs.units", "tritool.jobs.runner") not in pairs


def test_the_checker_sees_loops_and_upward_imports():
    from tools.import_graph import Import

    fake = [Import("tritool.store.parts", "tritool.data.sources", 1, True),
            Import("tritool.data.sources", "tritool.store.parts", 2, False)]
    assert [i.source for i in upward(fake)] == ["tritool.store.parts"]
    assert loops(fake) == [["tritool.data.sources", "tritool.store.parts"]]


def _long_functions(folder):
    for path in sorted((PACKAGE / folder).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    yield f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {node.name} ({lines} lines)"


@pytest.mark.parametrize("folder", ORCHESTRATORS)
def test_orchestrating_functions_stay_short(folder):
    assert list(_long_functions(folder)) == []
