"""Commands whose module is imported only when the command runs: ``--help`` costs no model stack.

The root command lists each command by a :class:`LazyCommand` row (a name, where its Typer app or
function lives as ``"module:attribute"``, and the one line ``--help`` shows for it). Its module is
imported on first use: when the command (or its own ``--help``) runs, or when a caller reads the
group's ``commands`` mapping. The root ``--help`` lists the rows without importing anything;
``tests/test_cli_startup.py`` checks that each row's line is its command's own first help line.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, MutableMapping, Sequence
from dataclasses import dataclass
from typing import Any

import typer
from typer.core import TyperCommand


@dataclass(frozen=True)
class LazyCommand:
    """One command of the root: ``target`` is ``"module:attribute"``, a ``typer.Typer`` (a command
    group) or a command function; ``help`` is the line the root's ``--help`` shows for it."""

    name: str
    target: str
    help: str

    def load(self) -> Any:
        """The click command Typer makes of the target (importing its module)."""
        module, _, attribute = self.target.partition(":")
        obj = getattr(importlib.import_module(module), attribute)
        holder = typer.Typer()
        if isinstance(obj, typer.Typer):
            holder.add_typer(obj, name=self.name)
        else:
            holder.command(self.name)(obj)
        return typer.main.get_group(holder).commands[self.name]

    def placeholder(self) -> TyperCommand:
        """A stand-in carrying only the name and help line, for listing the root's commands."""
        return TyperCommand(name=self.name, help=self.help)


class LazyCommands(MutableMapping[str, Any]):
    """A group's ``commands``: eager ones as given, then the lazy rows, each loaded on first read."""

    def __init__(self, eager: MutableMapping[str, Any], lazy: Sequence[LazyCommand]) -> None:
        self._loaded: dict[str, Any] = dict(eager)
        self._lazy = {row.name: row for row in lazy if row.name not in self._loaded}
        self._order = [*self._loaded, *self._lazy]

    def __getitem__(self, name: str) -> Any:
        if name not in self._loaded:
            self._loaded[name] = self._lazy[name].load()  # KeyError for an unknown name
        return self._loaded[name]

    def __setitem__(self, name: str, command: Any) -> None:
        if name not in self._order:
            self._order.append(name)
        self._loaded[name] = command

    def __delitem__(self, name: str) -> None:
        self._order.remove(name)
        self._loaded.pop(name, None)
        self._lazy.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._order))

    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, name: object) -> bool:
        return name in self._order

    def listed(self, name: str) -> Any:
        """The command if loaded, else its placeholder (for ``--help``: imports nothing)."""
        if name in self._loaded:
            return self._loaded[name]
        row = self._lazy.get(name)
        return row.placeholder() if row else None
