"""The layout's promises (docs/architecture.md): small modules, no import cycles, no
private name used outside its module. Read from the source with ``ast``; nothing is
imported."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"avrcl": ROOT / "avrcl", "avrcl.service": ROOT / "service"}
MAX_LINES = 650  # "no module over about 600 lines"


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is package) for every module of the distribution."""
    mods = {}
    for prefix, top in PACKAGES.items():
        for path in sorted(top.rglob("*.py")):
            rel = path.relative_to(top).with_suffix("").parts
            is_pkg = rel[-1] == "__init__"
            parts = rel[:-1] if is_pkg else rel
            mods[".".join((prefix, *parts)) if parts else prefix] = (path, is_pkg)
    return mods


MODULES = _modules()


def _resolve(node: ast.ImportFrom, name: str, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _type_checking_lines(tree: ast.Module) -> set[int]:
    lines: set[int] = set()
    for node in tree.body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in ast.walk(node):
                if hasattr(sub, "lineno"):
                    lines.add(sub.lineno)
    return lines


def _imports(name: str, top_level_only: bool) -> set[str]:
    """The distribution's modules that ``name`` imports (at import time only, or
    anywhere in its body)."""
    path, is_pkg = MODULES[name]
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: set[str] = set()
    for node in nodes:
        if getattr(node, "lineno", 0) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = _resolve(node, name, is_pkg)
            subs = [f"{mod}.{a.name}" for a in node.names]
            # ``from pkg import submodule`` needs the submodule, not the package's names.
            targets = subs if all(s in MODULES for s in subs) else [mod, *subs]
        else:
            continue
        for t in targets:
            if t.startswith("service."):
                t = "avrcl." + t
            while t and t not in MODULES:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _cycles(top_level_only: bool) -> list[list[str]]:
    return _strongly_connected({m: _imports(m, top_level_only) for m in MODULES})


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph`` (module -> modules it imports): Tarjan's strongly
    connected components of more than one module."""
    # A package's __init__ importing its own submodules is how a package re-exports;
    # the submodule importing a sibling through the package is the cycle that bites.
    index, low, stack, on, out = {}, {}, [], set(), []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for m in graph:
        if m not in index:
            connect(m)
    return out


def test_no_module_is_over_about_600_lines():
    sizes = {m: len(p.read_text().splitlines()) for m, (p, _) in MODULES.items()}
    big = {m: n for m, n in sizes.items() if n > MAX_LINES}
    assert not big, f"modules over {MAX_LINES} lines: {big}"


def test_no_import_cycle_at_import_time():
    assert _cycles(top_level_only=True) == []


def test_no_import_cycle_through_deferred_imports():
    # An import inside a function still makes two modules depend on each other;
    # a deferred import is allowed for cost (numpy-free CLI start), not to hide a cycle.
    assert _cycles(top_level_only=False) == []


#: The floors of the house, lowest first (docs/architecture.md): a module may import its
#: own floor and those below. ``avrcl`` itself (the version, lazy public names) is
#: everyone's; the CLI and the service are one floor (each calls the other's commands).
FLOORS = [{"core"}, {"io"}, {"ocl"}, {"partition"}, {"store"}, {"voxelize"}, {"render"}, {"export"}, {"jobs"},
          {"analysis"}, {"api"}, {"cli", "service", "view", "__main__"}]


def _floor(module: str) -> int | None:
    part = module.split(".")[1] if "." in module else None
    for i, names in enumerate(FLOORS):
        if part in names:
            return i
    return None


def test_no_floor_imports_a_higher_one():
    up = []
    for m in MODULES:
        mine = _floor(m)
        for t in _imports(m, top_level_only=False):
            theirs = _floor(t)
            if mine is not None and theirs is not None and theirs > mine:
                up.append(f"{m} -> {t}")
    assert not up, "imports reaching up a floor:\n" + "\n".join(sorted(up))


def test_every_module_has_a_floor():
    assert sorted(m for m in MODULES if m != "avrcl" and _floor(m) is None) == []


def _private_uses(path: Path) -> list[str]:
    """``from avrcl.x import _name`` and ``x._name`` for an imported avrcl module x."""
    tree = ast.parse(path.read_text())
    here = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else path.name
    own = None
    for name, (p, _) in MODULES.items():
        if p == path:
            own = name
    is_pkg = path.name == "__init__.py"
    aliases: dict[str, str] = {}
    bad = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = _resolve(node, own, is_pkg) if node.level and own else (node.module or "")
            if mod.startswith("service"):
                mod = "avrcl." + mod
            if mod not in MODULES:
                continue
            for a in node.names:
                full = f"{mod}.{a.name}"
                if full in MODULES:
                    aliases[a.asname or a.name] = full
                elif a.name.startswith("_") and not a.name.startswith("__") and mod != own:
                    bad.append(f"{here}:{node.lineno}: from {mod} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name in MODULES and a.asname:
                    aliases[a.asname] = a.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                and not node.attr.startswith("__")):
            base = ast.unparse(node.value)
            mod = aliases.get(base, base if base in MODULES else None)
            if mod is not None and mod != own:
                bad.append(f"{here}:{node.lineno}: {base}.{node.attr}")
    return bad


@pytest.mark.parametrize("tree", ["avrcl", "service", "tests", "benchmarks", "tools"])
def test_no_private_name_is_used_outside_its_module(tree):
    bad = []
    for path in sorted((ROOT / tree).rglob("*.py")):
        bad += _private_uses(path)
    assert not bad, "private names used across modules:\n" + "\n".join(bad)


def test_the_checks_see_what_they_check(tmp_path):
    # The walkers must find real edges and real private uses, or the tests above
    # would pass on nothing.
    assert len(MODULES) > 60
    assert "avrcl.store" in _imports("avrcl.api", top_level_only=False)
    assert _floor("avrcl.core.grid") < _floor("avrcl.voxelize.clip") < _floor("avrcl.cli.render")
    sample = tmp_path / "sample.py"
    sample.write_text("from avrcl.api import _x\nimport avrcl.api as a\na._y()\n"
                      "from avrcl import api\napi._z\n")
    assert len(_private_uses(sample)) == 3, _private_uses(sample)
    # A cycle is found, through a third module too; a chain is not a cycle.
    assert _strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _strongly_connected({"a": {"b"}, "b": {"c"}, "c": set()}) == []
