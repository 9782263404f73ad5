"""Output helpers: data goes to stdout (a table or JSON that always parses), everything else to stderr."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Sequence
from enum import StrEnum
from typing import Any

from rich.console import Console
from rich.table import Table


class OutputFormat(StrEnum):
    table = "table"
    json = "json"


def stdout() -> Console:
    return Console(file=sys.stdout, soft_wrap=True)


def stderr() -> Console:
    return Console(file=sys.stderr, soft_wrap=True)


def emit_json(data: Any) -> None:
    sys.stdout.write(json.dumps(data, indent=2, ensure_ascii=False, default=str) + "\n")


def emit_json_line(data: Any) -> None:
    sys.stdout.write(json.dumps(data, ensure_ascii=False, default=str) + "\n")


def table(title: str | None, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> Table:
    t = Table(title=title, show_lines=False, highlight=False)
    for col in columns:
        t.add_column(col, overflow="fold")
    for row in rows:
        # markup=False semantics: dataset and model strings are shown literally.
        t.add_row(*[_cell(v) for v in row])
    return t


def _cell(value: Any) -> Any:
    from rich.text import Text

    if isinstance(value, float):
        return Text(f"{value:.3f}")
    return Text("" if value is None else str(value))


def emit_plugins(
    group: str, title: str, columns: Sequence[str], fmt: OutputFormat, *attrs: str, options: bool = False
) -> None:
    """List a plugin group (name, origin and the class attributes ``attrs``) as a table or JSON.

    A plugin that fails to load is listed with the reason instead of hiding the others. With
    ``options``, each plugin's declared options follow (in JSON: its ``options`` list, None when
    it declares none).
    """
    from poutine_label.errors import PluginError
    from poutine_label.plugins import iter_plugins

    rows = []
    for info in iter_plugins(group):
        row: dict[str, Any] = {"name": info.name}
        try:
            cls = info.load()
            row.update({a: getattr(cls, a, "") for a in attrs})
            if options:
                row["options"] = plugin_options(cls)
        except PluginError as exc:
            row.update({a: "" for a in attrs} | {"description": f"failed to load: {exc}"})
            if options:
                row["options"] = None
        row.update({"distribution": info.distribution, "version": info.version, "object": info.value})
        rows.append(row)
    if fmt is OutputFormat.json:
        emit_json(rows)
        return
    out = stdout()
    out.print(table(title, columns, [[r.get(c, "") for c in columns] for r in rows]))
    for r in rows if options else []:
        if r["options"] is None:
            out.print(f"{r['name']}: (options not declared)", markup=False, highlight=False)
        elif not r["options"]:
            out.print(f"{r['name']}: (no options)", markup=False, highlight=False)
        else:
            cells = [[o["name"], o["type"], default_text(o), o["description"]] for o in r["options"]]
            out.print(table(f"{r['name']} options", ["option", "type", "default", "description"], cells))


def plugin_options(cls: Any) -> list[dict[str, Any]] | None:
    """The options a plugin class declares (name, type, default, required, description), or None."""
    from poutine_label.plugins.options import PluginOptions, describe_options

    model = getattr(cls, "Options", None)
    if not (isinstance(model, type) and issubclass(model, PluginOptions)):
        return None
    return [doc.to_json() for doc in describe_options(model)]


def default_text(option: dict[str, Any]) -> str:
    """An option's default as the user would write it: ``true``, ``8``, ``a,b``; ``(unset)`` for
    None (the library's own default), ``(required)``."""
    default = option["default"]
    if option["required"]:
        return "(required)"
    if default is None:
        return "(unset)"
    if isinstance(default, bool):
        return str(default).lower()
    if isinstance(default, list):
        return ",".join(map(str, default)) or "(none)"
    if isinstance(default, dict):
        return json.dumps(default)
    return str(default)
