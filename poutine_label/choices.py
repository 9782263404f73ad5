"""Closed choices that both the CLI and the library name, in a module that imports nothing of the
package (so the CLI's output helpers stay light: ``--help`` imports no pipeline)."""

from __future__ import annotations

from enum import StrEnum

__all__ = ["OutputFormat"]


class OutputFormat(StrEnum):
    """``--format`` of every command: a table for a person, JSON that always parses."""

    table = "table"
    json = "json"
