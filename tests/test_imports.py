"""Imports point one way among mjdrift.primitives and mjdrift.datadriven (issue 14 item 4):
no cycle, counting imports inside functions too, and the library's I/O module imports neither
the optimiser, the calibration, the build nor the planner's data-driven package."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "mjdrift"
PACKAGES = ("primitives", "datadriven")


def _modules() -> dict[str, Path]:
    """{dotted name: file} of every module of the two packages (``__init__`` as the package)."""
    out = {}
    for package in PACKAGES:
        for path in sorted((PACKAGE / package).glob("*.py")):
            stem = "" if path.stem == "__init__" else f".{path.stem}"
            out[f"mjdrift.{package}{stem}"] = path
    return out


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """The modules of ``known`` that ``path`` imports anywhere (module level, in functions,
    under TYPE_CHECKING): ``import a.b``, ``from a import b`` (a.b if that is a module, else
    a) and relative imports."""
    package = name if path.stem == "__init__" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = ".".join(parts[:len(parts) - node.level + 1])
                base = f"{parent}.{base}" if base else parent
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base)
    return {m for m in found if m in known and m != name}


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, name, set(modules)) for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (as a path back to its start), or None."""
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_graph_sees_function_level_imports(graph):
    # calibration.py imports trajopt only inside functions and under TYPE_CHECKING.
    assert "mjdrift.primitives.trajopt" in graph["mjdrift.primitives.calibration"]
    assert "mjdrift.primitives.library" in graph["mjdrift.datadriven.table"]
    assert _cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"]


def test_no_import_cycle(graph):
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_library_io_module_imports_only_downwards(graph):
    forbidden = {"mjdrift.primitives.calibration", "mjdrift.primitives.trajopt",
                 "mjdrift.primitives.build", "mjdrift.primitives.check"}
    imported = graph["mjdrift.primitives.library"]
    assert not imported & forbidden, imported & forbidden
    assert not {m for m in imported if m.startswith("mjdrift.datadriven")}
    assert imported <= {"mjdrift.primitives.primitive"}


def test_one_orchestrator(graph):
    assert not (PACKAGE / "primitives" / "pipeline.py").exists()
    importers = {name for name, deps in graph.items() if "mjdrift.primitives.build" in deps}
    assert importers <= {"mjdrift.primitives.check"}, importers
    build = graph["mjdrift.primitives.build"]
    assert {"mjdrift.primitives.trajopt", "mjdrift.primitives.calibration",
            "mjdrift.primitives.library", "mjdrift.datadriven.table"} <= build


def test_the_simulation_imports_only_the_core():
    """mjdrift.sim (anywhere in a module, functions included) imports nothing of the layers
    above it: the control layer reaches the task through the interfaces sim defines."""
    above = ("control", "design", "primitives", "datadriven", "rl", "analysis", "cli")
    for path in sorted((PACKAGE / "sim").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                parts = name.split(".")
                assert not (parts[0] == "mjdrift" and len(parts) > 1 and parts[1] in above), \
                    f"{path.name} imports {name}"


# The layers, lowest first (docs/architecture.md); a module may import its own layer or lower.
LAYERS = {"core": 0, "sim": 1, "design": 1, "control": 2, "primitives": 2, "datadriven": 2,
          "rl": 2, "analysis": 3, "cli": 4}


def _layer(dotted: str) -> int:
    """The layer of a module ``mjdrift.X...``; the package's top (its public API) is above all,
    the top-level modules (params, tasks, geometry, ...) are the core."""
    parts = dotted.split(".")
    if len(parts) == 1:
        return len(LAYERS)
    return LAYERS.get(parts[1], LAYERS["core"])


def _mjdrift_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "mjdrift")
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "mjdrift":
            found.update(f"mjdrift.{a.name}" if node.module == "mjdrift" else node.module
                         for a in node.names)
    return found


def test_every_import_points_down_the_layers():
    """Across the package (imports inside functions too): cli -> analysis -> control,
    primitives, datadriven, rl -> sim, design -> core; sim never imports design."""
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        me = ".".join(rel.parts).removesuffix(".__init__")
        if me == "mjdrift":
            continue  # the public API names what lies below it
        for name in _mjdrift_imports(path):
            if _layer(name) > _layer(me) or (me.startswith("mjdrift.sim")
                                               and name.startswith("mjdrift.design")):
                wrong.append(f"{me} imports {name}")
    assert not wrong, wrong


def test_the_layer_rule_catches_an_upward_import(tmp_path):
    bad = tmp_path / "x.py"
    bad.write_text("def f():\n    from mjdrift.analysis.runner import run\n")
    assert _layer("mjdrift.analysis.runner") > _layer("mjdrift.sim.env")
    assert "mjdrift.analysis.runner" in _mjdrift_imports(bad)
