"""The import direction of mocaptools/: every module on its floor (docs/architecture.md), no cycle.

The imports are read from the source (``ast``), function-level imports
included: a lazy import is still an arrow. Importing ``a.b.c`` also runs
``a/__init__.py`` and ``a/b/__init__.py``, so those packages count as
imported too (except the importer's own packages, already running).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "mocaptools"

#: Floors, lowest first: a module may import its own floor or a lower one (the longest matching prefix decides).
FLOORS: dict[int, tuple[str, ...]] = {
    0: ("mocaptools.errors", "mocaptools.params", "mocaptools.linalg", "mocaptools.registry", "mocaptools.untrusted",
        "mocaptools.files", "mocaptools.sklearn_api"),
    1: ("mocaptools", "mocaptools.rig", "mocaptools.curves", "mocaptools.markers", "mocaptools.names", "mocaptools.pose"),
    2: ("mocaptools.io", "mocaptools.sample", "mocaptools.synth", "mocaptools.landmarks"),
    3: ("mocaptools.layout",),
    4: ("mocaptools.capture", "mocaptools.simulate"),
    5: ("mocaptools.solve",),
    6: ("mocaptools.session",),
    7: ("mocaptools.evaluate", "mocaptools.review"),
    8: ("mocaptools.study", "mocaptools.paper", "mocaptools.pipeline"),
    9: ("mocaptools.cli", "mocaptools.__main__"),
}

#: Known arrows that other steps of issue 11 remove; the integrator deletes each entry with its fix.
KNOWN_UPWARD: dict[tuple[str, str], str] = {}
KNOWN_CYCLES: dict[frozenset[str], str] = {}


def _modules() -> dict[str, tuple[Path, bool]]:
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = list(p.relative_to(ROOT.parent).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


MODULES = _modules()


def imports(name: str) -> set[str]:
    """The mocaptools modules ``name`` imports (a ``from pkg import sub`` names the submodule)."""
    path, is_pkg = MODULES[name]
    package = name.split(".") if is_pkg else name.split(".")[:-1]
    out: set[str] = set()
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for block in [n for n in ast.walk(tree) if isinstance(n, ast.If) and _type_checking(n.test)]:
        block.body = []  # imports for type checkers only: never run, so not an arrow
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "mocaptools"}
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            if mod.split(".")[0] != "mocaptools":
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.add(sub if sub in MODULES else mod)
    return {m for m in out if m != name}


def _type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


GRAPH = {name: imports(name) for name in MODULES}


def floor(name: str) -> int:
    """The floor of the longest prefix of ``name`` in :data:`FLOORS` (``mocaptools`` itself: the package only)."""
    best = max(((len(p), level) for level, prefixes in FLOORS.items() for p in prefixes
                if name == p or (p != "mocaptools" and name.startswith(p + "."))), default=None)
    if best is None:
        raise AssertionError(f"{name} is on no floor: add it to FLOORS and docs/architecture.md")
    return best[1]


def _with_packages(importer: str, target: str) -> list[str]:
    """``target`` and the packages importing it runs that ``importer`` is not already inside."""
    parts = target.split(".")
    chain = [".".join(parts[:k]) for k in range(1, len(parts))] + [target]
    return [m for m in chain if m in MODULES and not (importer == m or importer.startswith(m + "."))]


def upward() -> dict[tuple[str, str], tuple[int, int]]:
    out = {}
    for a, targets in GRAPH.items():
        for t in targets:
            for b in _with_packages(a, t):
                if floor(b) > floor(a):
                    out[(a, b)] = (floor(a), floor(b))
    return out


def cycles() -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    comps: list[set[str]] = []
    counter = 0
    for root in GRAPH:
        if root in index:
            continue
        work = [(root, iter(sorted(GRAPH[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.add(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        comps.append(comp)
            elif w not in GRAPH:
                continue
            elif w not in index:
                index[w] = low[w] = counter
                counter += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(GRAPH[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return comps


def test_every_module_has_a_floor():
    assert len(MODULES) > 50
    for name in MODULES:
        floor(name)


def test_the_parser_sees_relative_lazy_and_package_imports():
    assert "mocaptools.errors" in GRAPH["mocaptools.names"]
    assert "mocaptools.registry" in GRAPH["mocaptools.io"]  # from .. import registry
    assert "mocaptools.io.obj" in GRAPH["mocaptools.io"]  # a function-level import
    assert _with_packages("mocaptools.io.bvh", "mocaptools.simulate.noise") == ["mocaptools.simulate", "mocaptools.simulate.noise"]
    assert _with_packages("mocaptools.simulate.take", "mocaptools.simulate.noise") == ["mocaptools.simulate.noise"]


def test_no_module_imports_a_higher_floor():
    found = upward()
    unexpected = {k: v for k, v in found.items() if k not in KNOWN_UPWARD}
    assert not unexpected, "\n".join(f"{a} (floor {fa}) imports {b} (floor {fb})" for (a, b), (fa, fb) in unexpected.items())
    stale = set(KNOWN_UPWARD) - set(found)
    assert not stale, f"fixed: remove from KNOWN_UPWARD: {sorted(stale)}"


def test_no_import_cycle():
    found = [frozenset(c) for c in cycles()]
    unexpected = [sorted(c) for c in found if c not in KNOWN_CYCLES]
    assert not unexpected, f"import cycles: {unexpected}"
    stale = set(KNOWN_CYCLES) - set(found)
    assert not stale, f"fixed: remove from KNOWN_CYCLES: {[sorted(c) for c in stale]}"


@pytest.mark.parametrize("a,b", [("mocaptools.names", "mocaptools.io"), ("mocaptools.layout.robust", "mocaptools.simulate.noise"),
                                 ("mocaptools.simulate.noise", "mocaptools.layout.robust"),
                                 ("mocaptools.io.bvh", "mocaptools.capture")])
def test_the_arrows_fixed_in_step_2_stay_fixed(a, b):
    assert b not in GRAPH[a]


def test_cleaning_tracks_neither_makes_takes_nor_converts_them():
    """capture/ (labels, gaps, stabilisation) imports neither simulate/ (making takes) nor session/ (converting)."""
    cleaning = [m for m in MODULES if m.startswith("mocaptools.capture")]
    assert cleaning
    for m in cleaning:
        assert not {i for i in GRAPH[m] if i.startswith(("mocaptools.simulate", "mocaptools.session"))}, m


def test_the_checks_catch_an_arrow_up_and_a_cycle(monkeypatch):
    monkeypatch.setitem(GRAPH, "mocaptools.errors", GRAPH["mocaptools.errors"] | {"mocaptools.rig"})
    assert ("mocaptools.errors", "mocaptools.rig") in upward()
    assert {"mocaptools.errors", "mocaptools.rig"} in cycles()


def test_the_docs_state_the_floors():
    text = (ROOT.parent / "docs" / "architecture.md").read_text(encoding="utf-8")
    assert "```mermaid" in text
    for prefixes in FLOORS.values():
        for p in prefixes[1:] if prefixes[0] == "mocaptools" else prefixes:
            if any(m == p or m.startswith(p + ".") for m in MODULES):
                assert f"`{p.removeprefix('mocaptools.')}" in text, p
