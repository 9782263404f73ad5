"""The package's layers point one way: no import cycle, and the store imports nothing above it.

Every import counts, wherever it is written: at module level, inside a function or a method,
under ``if TYPE_CHECKING:``, relative (``from .x import y``) or of a submodule through its package
(``from pkg import module``). A late or type-only import is still a dependency of the module (an
import inside a function still makes a cycle), so the graph spans the core and the first-party
plugin packages with all of them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import poutine_label

ROOT = Path(poutine_label.__file__).parent
PLUGIN_PACKAGES = sorted((ROOT.parent / "plugins").glob("*/poutine_label_*"))
ABOVE_THE_STORE = (
    "poutine_label.pipeline",
    "poutine_label.answers",
    "poutine_label.prompts",
    "poutine_label.plugins",
)


def package_modules(package: Path) -> dict[str, Path]:
    """The modules of the package in folder ``package``, by dotted name (a package by its own)."""
    out = {}
    for path in package.rglob("*.py"):
        parts = (package.name, *path.relative_to(package).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _absolute(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The module an ``ImportFrom`` names, with a relative one resolved against ``module``."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _known(name: str, known: dict[str, Path]) -> str | None:
    """``name`` or the nearest enclosing module of it that is one of ``known`` (a class imported
    from a module is that module)."""
    parts = name.split(".")
    while parts and ".".join(parts) not in known:
        parts.pop()
    return ".".join(parts) if parts else None


def imports_of(module: str, path: Path, known: dict[str, Path]) -> set[str]:
    """Every module of ``known`` that ``module`` imports, anywhere in its file."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(module, path.name == "__init__.py", node)
            # ``from pkg import sub`` imports the submodule ``pkg.sub``; ``from mod import name``, ``mod``.
            names.update(
                f"{source}.{alias.name}" if f"{source}.{alias.name}" in known else source
                for alias in node.names
            )
    return {dep for name in names if (dep := _known(name, known)) is not None} - {module}


def import_graph(packages: list[Path]) -> dict[str, set[str]]:
    known: dict[str, Path] = {}
    for package in packages:
        known.update(package_modules(package))
    return {name: imports_of(name, path, known) for name, path in known.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as ``[a, b, ..., a]``, or ``None`` when there is none."""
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
        if module not in state and (cycle := visit(module)):
            return cycle
    return None


def _graph() -> dict[str, set[str]]:
    return import_graph([ROOT, *PLUGIN_PACKAGES])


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


def test_no_import_cycle_in_the_core_and_the_first_party_plugins():
    graph = _graph()
    assert "poutine_label_wod_e2e.reader" in graph and "poutine_label_covla" in graph
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_columns_are_the_lowest_floor():
    """``columns`` (the frame-value models, the key pattern, the intents) imports nothing of the
    package: ``frames``, ``images`` and the store build on it."""
    assert _graph()["poutine_label.columns"] == set()


def _write_package(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return root / next(iter(files)).split("/")[0]


@pytest.mark.parametrize(
    ("files", "cycle"),
    [
        pytest.param(
            {
                "pkg/__init__.py": "",
                "pkg/a.py": "from pkg.b import B\n",
                "pkg/b.py": "def late():\n    from pkg.a import A\n",
            },
            ["pkg.a", "pkg.b", "pkg.a"],
            id="import-inside-a-function",
        ),
        pytest.param(
            {
                "pkg/__init__.py": "",
                "pkg/a.py": "import pkg.b\n",
                "pkg/b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import A\n",
            },
            ["pkg.a", "pkg.b", "pkg.a"],
            id="type-checking-import",
        ),
        pytest.param(
            {
                "pkg/__init__.py": "",
                "pkg/sub/__init__.py": "from .x import X\n",
                "pkg/sub/x.py": "class C:\n    def m(self):\n        from ..sub import X\n",
            },
            ["pkg.sub", "pkg.sub.x", "pkg.sub"],
            id="relative-imports",
        ),
        pytest.param(
            {
                "pkg/__init__.py": "",
                "pkg/a.py": "from pkg import b\n",
                "pkg/b.py": "from . import a\n",
            },
            ["pkg.a", "pkg.b", "pkg.a"],
            id="submodule-through-its-package",
        ),
    ],
)
def test_the_graph_sees_every_kind_of_import(tmp_path, files, cycle):
    graph = import_graph([_write_package(tmp_path, files)])
    assert find_cycle(graph) == cycle


def test_the_graph_spans_packages_and_ignores_what_is_outside(tmp_path):
    core = _write_package(tmp_path, {"core/__init__.py": "", "core/low.py": "import os\nimport numpy\n"})
    plugin = _write_package(
        tmp_path,
        {"plug/__init__.py": "", "plug/reader.py": "from core.low import thing\nfrom plug import missing\n"},
    )
    graph = import_graph([core, plugin])
    assert graph["plug.reader"] == {"core.low", "plug"}
    assert graph["core.low"] == set()
    assert find_cycle(graph) is None
    # The core reaching back into the plugin closes a cycle across the two packages.
    (core / "low.py").write_text("def hint():\n    import plug.reader\n", encoding="utf-8")
    assert find_cycle(import_graph([core, plugin])) == ["core.low", "plug.reader", "core.low"]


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


MAX_FUNCTION_LINES = 100


def long_functions(paths: list[Path], limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``file:line name (N lines)`` for each function or method of ``paths`` longer than ``limit``
    lines (its decorators excluded, its docstring included)."""
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > limit:
                    found.append(f"{path}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_the_length_check_sees_a_long_function(tmp_path):
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "long.py").write_text(f"def short():\n    pass\n\n\nclass C:\n    def long(self):\n{body}\n")
    assert [line.split(" ", 1)[1] for line in long_functions([tmp_path / "long.py"])] == [
        f"long ({MAX_FUNCTION_LINES + 1} lines)"
    ]


def test_no_function_of_the_core_or_the_plugins_exceeds_100_lines():
    paths = [*ROOT.rglob("*.py"), *(p for package in PLUGIN_PACKAGES for p in package.rglob("*.py"))]
    assert long_functions(paths) == []
