"""Output helpers: data goes to stdout (a table or JSON that always parses), everything else to stderr.

Text from outside (dataset records, model answers, file names, store rows) is shown to a person
only through :func:`safe_text`, which writes the characters a terminal would act on as escapes
(``\\x1b``, ``\\u202e``): an answer cannot clear the screen, retitle the window, reorder what is
shown with bidi overrides, or crash the output with a lone surrogate. Rich never reads markup or
emoji codes from such text: :func:`table` builds :class:`~rich.text.Text` cells, and the consoles
(:class:`SafeConsole`) render every string they are given that way, whoever prints it. JSON
output stays JSON: :func:`json_text` writes the same characters as ``\\uXXXX`` escapes, so it
parses to the same values.
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Iterable, Sequence
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from poutine_label.choices import OutputFormat  # the --format of every command

# C0 controls but tab and newline, DEL and C1 (ESC, CSI 0x9b and OSC 0x9d start terminal sequences),
# the bidi embeddings, overrides, isolates and marks ("Trojan Source"), the line and paragraph
# separators, and lone surrogates (not encodable: printing one raises UnicodeEncodeError).
_UNSAFE = "\x00-\x08\x0b-\x1f\x7f-\x9f\u061c\u200e\u200f\u2028-\u202e\u2066-\u2069\ud800-\udfff"
_UNSAFE_LINE = re.compile(f"[{_UNSAFE}\n]")
_UNSAFE_MULTILINE = re.compile(f"[{_UNSAFE}]")
# in JSON text the C0 controls are escaped by json.dumps already
_UNSAFE_JSON = re.compile("[\x7f-\x9f\u061c\u200e\u200f\u2028-\u202e\u2066-\u2069\ud800-\udfff]")


def _escape(match: re.Match[str]) -> str:
    code = ord(match.group())
    return f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}"


def safe_text(value: object, *, multiline: bool = False) -> str:
    """``value`` as text a terminal shows literally: control characters, bidi controls and lone
    surrogates as ``\\x1b`` / ``\\u202e`` escapes. Tabs stay; newlines stay with ``multiline``
    (a table cell, a prompt), else they are escaped too (a one-line message)."""
    text = value if isinstance(value, str) else str(value)
    return (_UNSAFE_MULTILINE if multiline else _UNSAFE_LINE).sub(_escape, text)


def json_text(data: Any, *, indent: int | None = None) -> str:
    """JSON of ``data`` (non-ASCII kept readable) with the characters :func:`safe_text` escapes as
    ``\\uXXXX`` escapes: the same values once parsed, nothing a terminal acts on, always encodable."""
    text = json.dumps(data, indent=indent, ensure_ascii=False, default=str)
    return _UNSAFE_JSON.sub(lambda m: f"\\u{ord(m.group()):04x}", text)


class SafeConsole(Console):
    """A console that shows every string literally: no markup, emoji codes or highlighting, and
    the characters a terminal acts on escaped (:func:`safe_text`, newlines kept). Rich turns every
    string it prints (a message, a table title or cell, a rule's title) into text here; a
    :class:`~rich.text.Text` is taken as it is, so build those from :func:`safe_text` too."""

    def render_str(self, text: str, **kwargs: Any) -> Text:
        kwargs.update(markup=False, emoji=False, highlight=False)
        return super().render_str(safe_text(text, multiline=True), **kwargs)


def stdout() -> Console:
    return SafeConsole(file=sys.stdout, soft_wrap=True, markup=False, emoji=False, highlight=False)


def stderr() -> Console:
    return SafeConsole(file=sys.stderr, soft_wrap=True, markup=False, emoji=False, highlight=False)


def emit_json(data: Any) -> None:
    sys.stdout.write(json_text(data, indent=2) + "\n")


def emit_json_line(data: Any) -> None:
    sys.stdout.write(json_text(data) + "\n")


def table(title: str | None, columns: Sequence[str], rows: Iterable[Sequence[Any]]) -> Table:
    """A Rich table whose title, headers and cells are shown literally (:func:`safe_text`)."""
    t = Table(title=None if title is None else Text(safe_text(title)), show_lines=False, highlight=False)
    for col in columns:
        t.add_column(Text(safe_text(col)), overflow="fold")
    for row in rows:
        t.add_row(*[_cell(v) for v in row])
    return t


def _cell(value: Any) -> Text:
    if isinstance(value, float):
        return Text(f"{value:.3f}")
    return Text("" if value is None else safe_text(value, multiline=True))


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
            out.print(safe_text(f"{r['name']}: (options not declared)"))
        elif not r["options"]:
            out.print(safe_text(f"{r['name']}: (no options)"))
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
