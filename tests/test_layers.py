"""The package's layers point one way: no import cycle, and the store imports nothing above it.

Module-level imports only (what runs at import time); imports under ``TYPE_CHECKING`` and inside
functions are deliberate late bindings and are left out.
"""

from __future__ import annotations

import ast
from pathlib import Path

import poutine_label

ROOT = Path(poutine_label.__file__).parent
ABOVE_THE_STORE = (
    "poutine_label.pipeline",
    "poutine_label.answers",
    "poutine_label.prompts",
    "poutine_label.plugins",
)


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = ("poutine_label", *path.relative_to(ROOT).with_suffix("").parts)
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports(path: Path, known: dict[str, Path]) -> set[str]:
    found: set[str] = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        for sub in ast.walk(node):
            if (
                isinstance(sub, ast.ImportFrom)
                and sub.level == 0
                and (sub.module or "").startswith("poutine_label")
            ):
                for alias in sub.names:
                    target = f"{sub.module}.{alias.name}"
                    found.add(target if target in known else str(sub.module))
            elif isinstance(sub, ast.Import):
                found.update(a.name for a in sub.names if a.name.startswith("poutine_label"))
    return {m for m in found if m in known}


def _graph() -> dict[str, set[str]]:
    known = _modules()
    return {name: _imports(path, known) - {name} for name, path in known.items()}


def test_the_store_imports_nothing_above_it():
    graph = _graph()
    offending = {
        (module, dep)
        for module, deps in graph.items()
        if module.startswith("poutine_label.store")
        for dep in deps
        if dep.startswith(ABOVE_THE_STORE)
    }
    assert not offending


def test_no_import_cycle_in_the_package():
    graph = _graph()
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = 1
        path.append(module)
        for dep in sorted(graph[module]):
            if state.get(dep) == 1:
                return [*path[path.index(dep) :], dep]
            if dep not in state and (cycle := visit(dep)):
                return cycle
        path.pop()
        state[module] = 2
        return None

    for module in sorted(graph):
        if module not in state:
            cycle = visit(module)
            assert cycle is None, " -> ".join(cycle)


# The core's public modules that a reader plugin may import (docs/plugins.md); everything else
# (the pipeline, the store, the CLI, the exports) is the core's own business.
PLUGIN_CONTRACT = (
    "poutine_label.plugins",
    "poutine_label.frames",
    "poutine_label.images",
    "poutine_label.geometry",
    "poutine_label.errors",
    "poutine_label.synthetic.scene",
    "poutine_label.synthetic.motion",
)
PLUGIN_PACKAGES = sorted((ROOT.parent / "plugins").glob("*/poutine_label_*"))


def _core_imports_anywhere(path: Path) -> set[str]:
    """Every ``poutine_label...`` module a file imports, at any depth (late imports included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found |= {n for n in names if n == "poutine_label" or n.startswith("poutine_label.")}
    return found


def test_the_first_party_plugins_use_only_the_public_contract():
    assert [p.parent.name for p in PLUGIN_PACKAGES] == ["covla", "wod-e2e"]
    for package in PLUGIN_PACKAGES:
        for path in package.rglob("*.py"):
            for name in _core_imports_anywhere(path):
                assert name.startswith(PLUGIN_CONTRACT), f"{path.relative_to(ROOT.parent)} imports {name}"


def test_the_core_imports_no_plugin_package():
    plugin_names = tuple(p.name for p in PLUGIN_PACKAGES)
    for path in ROOT.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ImportFrom | ast.Import):
                names = (
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
                )
                assert not any(n.split(".")[0] in plugin_names for n in names), f"{path} imports {names}"
