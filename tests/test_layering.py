"""The package's dependency direction: the library never imports the CLI, and its packages form no cycle.

Imports are read with ``ast`` from the source (module level and inside functions alike), so a lazy
import that would only fail at run time still counts.
"""

from __future__ import annotations

import ast
import itertools
from collections import defaultdict
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "sofdata"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    path = PKG.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _imports(path: Path) -> set[str]:
    """Every ``sofdata...`` module named by an import statement anywhere in ``path``."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            # ``from sofdata.store import layout`` names the module sofdata.store.layout
            found |= {f"{target}.{a.name}" for a in node.names if _is_module(f"{target}.{a.name}")}
    return {m for m in found if m == "sofdata" or m.startswith("sofdata.")}


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(PKG.rglob("*.py"))}


def _room(module: str) -> str:
    """The package a module belongs to: ``sofdata.flow.neuflow.model`` -> ``sofdata.flow``; root modules
    (``sofdata.errors``) are rooms of their own, and so is the ``sofdata`` facade."""
    parts = module.split(".")
    if len(parts) == 1:
        return module
    if (PKG / parts[1]).is_dir():
        return ".".join(parts[:2])
    return module


def test_only_the_cli_imports_the_cli():
    offenders = sorted(
        f"{mod} imports {dep}"
        for mod, deps in _graph().items()
        if not mod.startswith("sofdata.cli") and mod != "sofdata.__main__"
        for dep in deps
        if dep == "sofdata.cli" or dep.startswith("sofdata.cli.")
    )
    assert offenders == [], "the library must not import the CLI:\n" + "\n".join(offenders)


def _cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the directed graph ``edges`` as a path [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(edges):
        if start not in state and (found := visit(start)):
            return found
    return None


def test_no_import_cycle_among_packages():
    rooms: dict[str, set[str]] = defaultdict(set)
    witness: dict[tuple[str, str], str] = {}
    for mod, deps in _graph().items():
        for dep in deps:
            a, b = _room(mod), _room(dep)
            if a != b:
                rooms[a].add(b)
                witness.setdefault((a, b), f"{mod} -> {dep}")
    cycle = _cycle(rooms)
    assert cycle is None, "import cycle among sofdata packages: " + " -> ".join(cycle) + "\n" + "\n".join(
        witness[(a, b)] for a, b in itertools.pairwise(cycle))


def test_the_cycle_finder_finds_cycles():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_store_and_writer_do_not_import_each_other():
    graph = _graph()
    assert "sofdata.store.store" not in graph["sofdata.store.writer"]


# Top to bottom, as drawn in sofdata/__init__.py: a room may import only rooms after it in this list.
LAYERS = ["cli", "pipeline", "bench", "view", "export", "eval", "policy", "skills", "flow", "ingest", "sources", "sim",
          "media", "parallel", "train", "store", "errors"]


def test_rooms_import_only_downward():
    rank = {f"sofdata.{name}": i for i, name in enumerate(LAYERS)}
    upward = sorted(
        f"{mod} imports {dep}"
        for mod, deps in _graph().items()
        for dep in deps
        if _room(mod) in rank and _room(dep) in rank and rank[_room(dep)] < rank[_room(mod)]
    )
    assert upward == [], "imports against the layer order (see sofdata/__init__.py):\n" + "\n".join(upward)
