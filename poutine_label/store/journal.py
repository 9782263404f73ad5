"""Compaction journals ``compaction-<id>.json``: what a compaction under way replaces, and which
side of it the readers see.

A journal names the new parts (with each one's row count and ids hash) and the old parts they
replace, and its ``phase``: ``prepared`` while the new parts are being renamed into place (the old
parts are complete and the truth), ``committed`` once every new part is in place and verified (the
new parts are the truth, the old ones are being deleted). Readers use exactly one side of each
journal (:func:`hidden_parts`), so a crash at any step never shows a row twice or loses one.

A journal written before phases existed has none: its compaction deleted old parts right after
renaming the new ones, so while every old part is present they are the truth, and once one is
gone the new parts are.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from poutine_label.errors import StoreError
from poutine_label.store.layout import JOURNAL_GLOB, TMP_SUFFIX

PREPARED = "prepared"
COMMITTED = "committed"


@dataclass(frozen=True)
class NewPart:
    path: str  # relative to the store
    rows: int | None  # None in a journal written before verification existed
    ids_hash: str | None


@dataclass(frozen=True)
class Journal:
    path: Path
    id: str
    table: str
    phase: str | None  # None: a journal of an older version (see the module docstring)
    new: list[NewPart]
    old: list[str]
    rows: int | None
    ids_hash: str | None

    def committed(self, root: Path) -> bool:
        """Whether the new parts are the truth (the old ones may be partly deleted)."""
        if self.phase is not None:
            return self.phase == COMMITTED
        return not all((root / rel).exists() for rel in self.old)

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "table": self.table,
            "phase": self.phase,
            "rows": self.rows,
            "ids_hash": self.ids_hash,
            "new": [{"path": n.path, "rows": n.rows, "ids_hash": n.ids_hash} for n in self.new],
            "old": self.old,
        }


def _new_part(entry: Any) -> NewPart:
    if isinstance(entry, str):
        return NewPart(entry, None, None)
    if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
        raise ValueError("a new part is not named")
    rows, ids_hash = entry.get("rows"), entry.get("ids_hash")
    if type(rows) is not int or not isinstance(ids_hash, str):
        raise ValueError(f"new part {entry['path']} has no row count or ids hash")
    return NewPart(entry["path"], rows, ids_hash)


def load_journal(path: Path) -> Journal:
    """The journal at ``path``, or a StoreError naming it (a journal is written atomically: a
    broken one was damaged from outside, and nobody can tell which side is the truth)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
        phase = data.get("phase")
        if phase not in (None, PREPARED, COMMITTED):
            raise ValueError(f"unknown phase {str(phase)[:40]!r}")
        old = data["old"]
        if not isinstance(old, list) or not all(isinstance(p, str) for p in old):
            raise ValueError("the old parts are not a list of paths")
        if not isinstance(data["new"], list):
            raise ValueError("the new parts are not a list")
        rows = data.get("rows")
        return Journal(
            path=path,
            id=str(data["id"]),
            table=str(data["table"]),
            phase=phase,
            new=[_new_part(e) for e in data["new"]],
            old=old,
            rows=rows if type(rows) is int else None,
            ids_hash=data.get("ids_hash") if isinstance(data.get("ids_hash"), str) else None,
        )
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise StoreError(
            f"{path}: unreadable compaction journal ({exc})",
            hint="nobody can tell which parts it replaced: move it aside by hand after checking that "
            "no caption is in both its compact-<id> folder and the other parts",
        ) from exc


def journals(root: Path) -> list[Journal]:
    return [load_journal(path) for path in sorted(root.glob(JOURNAL_GLOB))]


def hidden_parts(root: Path) -> dict[Path, str]:
    """The parts readers leave out while a compaction is pending, with why: the old parts of a
    committed journal, the new parts of one that is not."""
    hidden: dict[Path, str] = {}
    for journal in journals(root):
        if journal.committed(root):
            for rel in journal.old:
                hidden[root / rel] = f"replaced by compaction {journal.id} (pending: store check --repair)"
        else:
            for part in journal.new:
                hidden[root / part.path] = f"written by compaction {journal.id}, not yet committed"
    return hidden


def temporary_of(path: Path) -> Path:
    return path.with_name(path.name + TMP_SUFFIX)
