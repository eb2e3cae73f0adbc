"""The import graph has the layers of docs/ARCHITECTURE.md: no circle, and no import from a lower layer to a higher one.

The graph is read from the source (ast), not by importing it: every import counts, at module level, inside
functions and under ``TYPE_CHECKING``, so the graph the tests hold is the whole graph a reader sees. Every
module of ``xrl_core`` and ``dashboard`` is placed in exactly one layer of ``LAYERS``: a new module fails
here until it is placed.
"""

from __future__ import annotations

import ast
from collections import deque
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("xrl_core", "dashboard")

# The layers of docs/ARCHITECTURE.md, from the ground up. A module may import modules of its own layer and of the
# layers below it, never of a layer above. Every entry but the root's own file is a package (a folder): the folders
# are the layers, so a new module is placed by the folder it is written in.
LAYERS: dict[str, tuple[str, ...]] = {
    "foundations": ("xrl_core.__init__", "xrl_core.foundations"),
    "data": ("xrl_core.data", "xrl_core.envs", "xrl_core.agents"),
    "engines": ("xrl_core.engines", "xrl_core.render", "xrl_core.training"),
    "analysis": ("xrl_core.metrics", "xrl_core.counterfactuals"),
    "one path in": ("xrl_core.explain",),
    "front-ends": ("xrl_core.cli", "dashboard"),
}


def find_modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """Dotted name -> file, for every ``.py`` file under the packages (a package's own file is ``pkg.__init__``)."""
    return {".".join(p.relative_to(root).with_suffix("").parts): p
            for package in packages for p in sorted((root / package).rglob("*.py"))}


def _known(name: str, modules) -> str | None:
    """The module a dotted name imports, if it is one of ours: a module, or a package's own file."""
    if name in modules:
        return name
    if f"{name}.__init__" in modules:
        return f"{name}.__init__"
    return None


def _longest_known(name: str, modules) -> str | None:
    while name:
        found = _known(name, modules)
        if found:
            return found
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str, path: Path, modules) -> dict[str, int]:
    """The modules of ours that ``module`` imports, each with the first line that imports it."""
    package = module.rpartition(".")[0]  # a package's own file sits in its package, like its modules
    found: dict[str, int] = {}
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [_longest_known(a.name, modules) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - (node.level - 1)] + ([node.module] if node.module else []))
            else:
                base = node.module
            # ``from p import x``: the module p.x when x is one, else p itself.
            targets = [_known(f"{base}.{a.name}", modules) or _longest_known(base, modules) for a in node.names]
        elif (isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "lazy_import"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            targets = [_longest_known(node.args[0].value, modules)]  # an import that waits is still an arrow
        for target in targets:
            if target is not None and target != module:
                found.setdefault(target, node.lineno)
    return found


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[str, dict[str, int]]:
    modules = find_modules(root, packages)
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def cycles(graph: dict[str, dict[str, int]]) -> list[tuple[list[str], list[str]]]:
    """Each group of modules that import each other (strongly connected), with one shortest circle through it."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, {})):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    out = []
    for group in groups:
        start, members = group[0], set(group)
        came_from = {start: None}
        queue = deque([start])
        while queue:  # breadth first inside the group: the shortest way from start back to start
            v = queue.popleft()
            if start in graph[v]:  # v imports start: the circle closes
                path = [start]
                while v != start:
                    path.insert(1, v)
                    v = came_from[v]
                out.append((group, path + [start]))
                break
            for w in sorted(graph[v]):
                if w in members and w not in came_from:
                    came_from[w] = v
                    queue.append(w)
    return out


def _file(module: str) -> str:
    return module.replace(".", "/") + ".py"


def describe_cycle(path: list[str], graph) -> str:
    return " -> ".join(f"{a} ({_file(a)}:{graph[a][b]})" for a, b in zip(path, path[1:])) + f" -> {path[-1]}"


def layers_of(module: str) -> list[str]:
    return [layer for layer, entries in LAYERS.items() for e in entries if module == e or module.startswith(e + ".")]


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_the_reader_sees_every_kind_of_import(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    for name in ("__init__", "a", "b", "c", "d", "e", "sub/__init__", "sub/x", "sub/y"):
        (pkg / f"{name}.py").write_text("")
    (pkg / "a.py").write_text(
        "from typing import TYPE_CHECKING\nimport os\nimport pkg.b\nif TYPE_CHECKING:\n    from pkg.c import C\n"
        "def f():\n    from . import d\n    from .sub import x, not_a_module\n    import pkg.sub.y as y\n"
        "class K:\n    def g(self):\n        from pkg import e\n")
    (pkg / "sub" / "x.py").write_text("from .. import b\nfrom ..c import C\nfrom . import y\n")
    got = import_graph(tmp_path, ("pkg",))
    assert got["pkg.a"] == {"pkg.b": 3, "pkg.c": 5, "pkg.d": 7, "pkg.sub.x": 8, "pkg.sub.__init__": 8,
                            "pkg.sub.y": 9, "pkg.e": 12}
    assert got["pkg.sub.x"] == {"pkg.b": 1, "pkg.c": 2, "pkg.sub.y": 3}


def test_the_cycle_finder_names_the_circle():
    g = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3, "d": 4}, "d": {}, "e": {"e2": 5}, "e2": {"e": 6}}
    assert cycles(g) == [(["a", "b", "c"], ["a", "b", "c", "a"]), (["e", "e2"], ["e", "e2", "e"])]
    assert describe_cycle(["a", "b", "a"], {"a": {"b": 7}, "b": {"a": 9}}) == "a (a.py:7) -> b (b.py:9) -> a"


def test_the_graph_is_read_whole(graph):
    """Guards the reader against seeing nothing: imports at module level, in functions and for types only."""
    assert sum(len(t) for t in graph.values()) > 300
    assert "xrl_core.explain.ranking_store" in graph["dashboard.context"]  # at module level
    assert "xrl_core.agents.agent" in graph["dashboard.loaders"]  # inside a function
    assert "xrl_core.agents.agent" in graph["dashboard.context"]  # under TYPE_CHECKING


def test_no_import_circles(graph):
    found = cycles(graph)
    assert not found, "modules import each other in a circle (move the shared definition to a lower module):\n" + \
        "\n".join(f"{', '.join(group)}: {describe_cycle(path, graph)}" for group, path in found)


def test_every_module_is_in_exactly_one_layer(graph):
    misplaced = {m: layers_of(m) for m in graph if len(layers_of(m)) != 1}
    assert not misplaced, "place each module in exactly one layer of LAYERS (tests/test_import_layers.py):\n" + \
        "\n".join(f"{_file(m)}: {'in ' + ', '.join(ls) if ls else 'in no layer'}" for m, ls in sorted(misplaced.items()))
    stale = [e for entries in LAYERS.values() for e in entries
             if not any(m == e or m.startswith(e + ".") for m in graph)]
    assert not stale, f"LAYERS names modules that do not exist: {', '.join(stale)}"


def test_no_import_from_a_lower_layer_to_a_higher_one(graph):
    order = {layer: i for i, layer in enumerate(LAYERS)}
    placed = {m: ls[0] for m in graph if len(ls := layers_of(m)) == 1}  # the others fail the test above
    up = []
    for a, targets in sorted(graph.items()):
        for b, line in sorted(targets.items()):
            if a not in placed or b not in placed:
                continue
            la, lb = placed[a], placed[b]
            if order[la] < order[lb] or (a.startswith("xrl_core.") and b.startswith("dashboard.")):
                up.append(f"{_file(a)}:{line} imports {b} ({la} -> {lb})")
    assert not up, "imports that run up the layers (move the definition down, or the importer up):\n" + "\n".join(up)


def test_the_architecture_drawing_names_the_layers_in_order():
    drawing = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8").split("```")[1]
    rows = [line[1:].split("  ")[0] for line in drawing.splitlines() if line[:1] == " " and line[1:2].isalpha()]
    assert rows == list(reversed(LAYERS)), "docs/ARCHITECTURE.md's drawing (top down) and LAYERS (ground up) differ"


def drawing_rows() -> dict[str, str]:
    """Each layer of docs/ARCHITECTURE.md's drawing with the text of its rows (up to the next layer's)."""
    drawing = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8").split("```")[1]
    rows: dict[str, str] = {}
    layer = None
    for line in drawing.splitlines():
        if line[:1] == " " and line[1:2].isalpha():
            layer = line[1:].split("  ")[0]
            rows[layer] = ""
        if layer:
            rows[layer] += line + "\n"
    return rows


def test_the_folders_are_the_layers(graph):
    """No flat module beside the packages: every module of xrl_core lives in a package LAYERS places whole, and
    the drawing names each layer's folders in that layer's rows."""
    flat = sorted(m for m in graph if m.startswith("xrl_core.") and m.count(".") == 1 and m != "xrl_core.__init__")
    assert not flat, f"modules outside a layer's package (move each into the package of its layer): {', '.join(flat)}"
    not_folders = [e for entries in LAYERS.values() for e in entries
                   if e != "xrl_core.__init__" and not (ROOT / e.replace(".", "/") / "__init__.py").is_file()]
    assert not not_folders, f"LAYERS entries that are not packages: {', '.join(not_folders)}"
    rows = drawing_rows()
    unnamed = [f"{e} ({layer})" for layer, entries in LAYERS.items() for e in entries if e != "xrl_core.__init__"
               and e.removeprefix("xrl_core.") + "/" not in rows.get(layer, "")]
    assert not unnamed, f"docs/ARCHITECTURE.md's drawing does not name these folders in their layer: {', '.join(unnamed)}"


# The lean walker processes import what they need when they need it (their speed), and the dashboard's entry
# script imports after it has put the repository on sys.path and drawn its title; docs/ARCHITECTURE.md says so.
IMPORTS_WAIT_IN = {"xrl_core/engines/lean_env.py", "xrl_core/engines/lookahead_worker.py", "dashboard/app.py"}


def imports_inside_functions(path: Path) -> list[tuple[int, str]]:
    """Every import statement inside a function (or a lambda) of one file, with its line."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            for inner in ast.walk(node):
                if isinstance(inner, (ast.Import, ast.ImportFrom)):
                    found.append((inner.lineno, ast.unparse(inner)))
    return sorted(set(found))


def lazy_names(path: Path) -> list[tuple[int, str]]:
    """The names one file asks ``lazy_import`` for (a name that is not a string literal counts as '?')."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "lazy_import":
            arg = node.args[0] if node.args else None
            out.append((node.lineno, arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else "?"))
    return out


def test_the_finder_sees_imports_inside_functions_and_lazy_names(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\ndef f():\n    import json\n    g = lambda: __import__('x')\n    class K:\n"
                 "        def h(self):\n            from a import b\n    return lazy_import('torch'), lazy_import(x)\n")
    assert imports_inside_functions(f) == [(3, "import json"), (7, "from a import b")]
    assert lazy_names(f) == [(8, "torch"), (8, "?")]


def test_imports_sit_at_the_top_and_only_heavy_ones_wait():
    """Imports inside functions hide arrows of the graph: only the heavy and optional dependencies wait, through
    foundations.lazy.lazy_import and for the names its LAZY table lists."""
    from xrl_core.foundations.lazy import is_lazy

    inside, not_lazy = [], []
    for module, path in sorted(find_modules(ROOT).items()):
        rel = path.relative_to(ROOT).as_posix()
        if rel not in IMPORTS_WAIT_IN:
            inside += [f"{rel}:{line}: {stmt}" for line, stmt in imports_inside_functions(path)]
        not_lazy += [f"{rel}:{line}: lazy_import({name!r})" for line, name in lazy_names(path)
                     if not is_lazy(name)]
    assert not inside, ("imports inside functions (move them to the top of the module; a heavy or optional dependency "
                        "goes through xrl_core.foundations.lazy.lazy_import):\n" + "\n".join(inside))
    assert not not_lazy, "lazy_import of a name LAZY does not list:\n" + "\n".join(not_lazy)


def test_lazy_import_takes_only_the_listed_names():
    from xrl_core.foundations.lazy import is_lazy, lazy_import

    assert is_lazy("torch") and is_lazy("torch.nn") and is_lazy("gymnasium.envs.mujoco.mujoco_env")
    assert not is_lazy("gymnasium") and not is_lazy("torchvision") and not is_lazy("xrl_core.engines")
    assert lazy_import("scipy.special").__name__ == "scipy.special"
    with pytest.raises(ValueError, match="not a heavy or optional dependency"):
        lazy_import("json")
