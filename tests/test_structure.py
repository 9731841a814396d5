"""The package's structure: imports run one way (no cycle, counting imports inside functions), no private name
crosses a module, the CLI is imported by nothing.  Read from the source with ``ast``, so it fails on the
first import that breaks a rule."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "featloc"


def _module(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(imported featloc module, names) of every import in the file, at any depth."""
    me = _module(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names if a.name.split(".")[0] == "featloc"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "featloc":
                continue
            names = [a.name for a in node.names]
            # `from featloc.x import y` where y is a submodule imports that module
            subs = [n for n in names if (PKG.parent / (mod.replace(".", "/") + "/" + n + ".py")).exists()
                    or (PKG.parent / (mod.replace(".", "/") + "/" + n)).is_dir()]
            out += [(f"{mod}.{n}", []) for n in subs]
            rest = [n for n in names if n not in subs]
            if rest:
                out.append((mod, rest))
    return out


MODULES = {_module(p): p for p in sorted(PKG.rglob("*.py"))}


def _graph() -> dict[str, set[str]]:
    g = {}
    for m, p in MODULES.items():
        deps = set()
        for mod, _ in _imports(p):
            if mod in MODULES and mod != m:
                # a package's __init__ is run by any import of its modules, but the edge we care about is the module's
                deps.add(mod)
        g[m] = deps
    return g


def _cycles(g: dict[str, set[str]]) -> list[list[str]]:
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
            if w not in index:
                visit(w)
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

    for v in g:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_counting_function_local_imports():
    g = _graph()
    # the top-level package re-exports the API; only its own imports leave it
    assert _cycles({m: {d for d in deps if d != "featloc"} for m, deps in g.items()}) == []


def test_cli_is_imported_by_nothing_outside_it():
    users = [m for m, deps in _graph().items() if not m.startswith("featloc.cli")
             and any(d.startswith("featloc.cli") for d in deps)]
    assert users == []


def test_no_private_name_crosses_a_module():
    crossing = [(m, mod, n) for m, p in MODULES.items() for mod, names in _imports(p) for n in names
                if n.startswith("_") and not n.startswith("__") and mod != m]
    assert crossing == []


@pytest.mark.parametrize("module", sorted(m for m in MODULES if "mujoco" not in m))
def test_every_module_imports(module):
    importlib.import_module(module)
