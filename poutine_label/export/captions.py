"""The captions an export uses: one per frame, looked up by frame key.

A store can hold several captions of one frame (a new prompt, model or sampling setting gives new
caption ids beside the old ones). When the store defines a ``current_captions`` view (the current
caption of each frame and configuration after the audit: of a caption and its re-labels, the
newest without flags), it is the source; otherwise the ``captions`` view is. Either way one
caption per frame key is kept, deterministically: one without audit flags first (when the store
has a ``flags`` view), then the newest (``created_at``), then the largest caption id on a tie.
``drop_flagged`` leaves flagged captions out altogether (their frames can still be trajectory-only
samples).

Only the columns the chain of thought needs are read (the answer, and the future the caption was
made for, to catch a caption whose frame changed since). The walk asks for the captions of one
scenario's frames at a time, in the reader's order, which is not the store's: the chosen captions
are streamed out of DuckDB in record batches (its memory capped by
:func:`~poutine_label.store.cap_memory`, so a large window spills to disk) into a keyed SQLite
file in a temporary folder, and each lookup reads that file's B-tree. Memory does not grow with the store; 2.4 M captions cost disk, not RAM.
"""

from __future__ import annotations

import json
import sqlite3
import tempfile
from collections.abc import Collection, Iterable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore, arrow_batches, cap_memory

CURRENT_VIEW = "current_captions"
_COLUMNS = [
    "frame_key",
    "caption_id",
    *[f"critical_{name}" for name in CRITICAL_OBJECT_CLASSES],
    "explanation",
    "speed",
    "command",
    "future",
]
FUTURE_TOLERANCE_M = 1e-3
BATCH_ROWS = 4096
_LOOKUP_KEYS = 500  # keys per IN (...) lookup, below SQLite's parameter limit


class CaptionRows(MutableMapping[str, dict[str, Any]]):
    """Frame key -> caption row, in a SQLite file (keyed by frame key) that this object owns: the
    folder holding it goes when the object does."""

    def __init__(self, folder: tempfile.TemporaryDirectory[str]) -> None:
        self._folder = folder
        self._db = sqlite3.connect(Path(folder.name) / "captions.sqlite")
        self._db.execute("PRAGMA journal_mode = OFF")
        self._db.execute("PRAGMA synchronous = OFF")
        self._db.execute(
            "CREATE TABLE captions (frame_key TEXT PRIMARY KEY, row TEXT NOT NULL) WITHOUT ROWID"
        )
        self._len = 0

    def add(self, rows: Iterable[dict[str, Any]]) -> None:
        cells = [(r["frame_key"], json.dumps(r, allow_nan=True)) for r in rows]
        self._db.executemany("INSERT INTO captions VALUES (?, ?)", cells)
        self._len += len(cells)

    def __getitem__(self, key: str) -> dict[str, Any]:
        found = self._db.execute("SELECT row FROM captions WHERE frame_key = ?", [key]).fetchone()
        if found is None:
            raise KeyError(key)
        row: dict[str, Any] = json.loads(found[0])
        return row

    def many(self, keys: Collection[str]) -> dict[str, dict[str, Any]]:
        """The rows of those of ``keys`` that have one, in a few queries."""
        wanted, out = list(keys), {}
        for i in range(0, len(wanted), _LOOKUP_KEYS):
            chunk = wanted[i : i + _LOOKUP_KEYS]
            marks = ", ".join("?" * len(chunk))
            for key, row in self._db.execute(
                f"SELECT frame_key, row FROM captions WHERE frame_key IN ({marks})", chunk
            ):
                out[key] = json.loads(row)
        return out

    def __setitem__(self, key: str, row: dict[str, Any]) -> None:
        """Replace (or add) the row of ``key`` (the export's reviews edit a few)."""
        had = key in self
        self._db.execute(
            "INSERT OR REPLACE INTO captions VALUES (?, ?)", [key, json.dumps(row, allow_nan=True)]
        )
        self._len += 0 if had else 1

    def __delitem__(self, key: str) -> None:
        if self._db.execute("DELETE FROM captions WHERE frame_key = ?", [key]).rowcount != 1:
            raise KeyError(key)
        self._len -= 1

    def __contains__(self, key: object) -> bool:
        if not isinstance(key, str):
            return False
        return self._db.execute("SELECT 1 FROM captions WHERE frame_key = ?", [key]).fetchone() is not None

    def __iter__(self) -> Iterator[str]:
        for (key,) in self._db.execute("SELECT frame_key FROM captions ORDER BY frame_key"):
            yield key

    def __len__(self) -> int:
        return self._len

    def count_prefixed(self, prefixes: Iterable[str]) -> int:
        """How many keys start with one of ``prefixes`` (a range of the B-tree each)."""
        total = 0
        for prefix in set(prefixes):
            # every key starting with the prefix sorts in [prefix, prefix + U+10FFFF)
            sql = "SELECT count(*) FROM captions WHERE frame_key >= ? AND frame_key < ?"
            total += int(self._db.execute(sql, [prefix, prefix + "\U0010ffff"]).fetchone()[0])
        return total


def _selection_sql(views: set[str], drop_flagged: bool) -> tuple[str, str]:
    """The source view, and the query choosing one caption per frame key from it."""
    view = CURRENT_VIEW if CURRENT_VIEW in views else "captions"
    flagged = "caption_id IN (SELECT caption_id FROM flags)" if "flags" in views else "false"
    where = f"WHERE NOT ({flagged})" if drop_flagged else ""
    cols = ", ".join(f'"{c}"' for c in _COLUMNS)
    return view, (
        f"SELECT {cols} FROM {view} {where} QUALIFY row_number() OVER "
        f"(PARTITION BY frame_key ORDER BY {flagged}, created_at DESC, caption_id DESC) = 1"
    )


@dataclass
class CaptionIndex:
    """Frame key -> the caption row (a dict of ``_COLUMNS``) an export uses."""

    by_key: MutableMapping[str, dict[str, Any]] = field(default_factory=dict)
    source: str = "none"
    duplicates: int = 0  # captions of the source view not used (another caption of the frame won, or flagged)

    @classmethod
    def empty(cls) -> CaptionIndex:
        return cls()

    @classmethod
    def load(cls, store: CaptionStore, *, drop_flagged: bool = False) -> CaptionIndex:
        folder = tempfile.TemporaryDirectory(prefix="poutine-export-captions-")
        con = cap_memory(store.connect())
        con.execute("SET preserve_insertion_order = false")  # the keyed file orders; DuckDB need not
        views = {r[0] for r in con.execute("SELECT view_name FROM duckdb_views()").fetchall()}
        view, sql = _selection_sql(views, drop_flagged)
        (total,) = con.execute(f"SELECT count(*) FROM {view}").fetchall()[0]  # drained: a stream follows
        rows = CaptionRows(folder)
        for batch in arrow_batches(con, sql, [], BATCH_ROWS):
            rows.add(batch.to_pylist())
        con.close()
        rule = "unflagged first, then newest (created_at, caption_id) per frame"
        if drop_flagged:
            rule += "; flagged captions dropped"
        return cls(rows, f"{view}: {rule}", int(total) - len(rows))

    def count_outside(self, datasets: set[str], splits: list[str], matched: Collection[str] | int) -> int:
        """Captions of these datasets and splits whose frame key is not in ``matched`` (the pool's
        captioned keys, every one a key of these datasets and splits; or how many there are)."""
        prefixes = [f"{d}/{s}/" for d in datasets for s in splits]
        if not prefixes:
            return 0
        if not isinstance(matched, int):
            return sum(1 for k in self.by_key if k.startswith(tuple(prefixes)) and k not in matched)
        if isinstance(self.by_key, CaptionRows):
            return self.by_key.count_prefixed(prefixes) - matched
        return sum(1 for k in self.by_key if k.startswith(tuple(prefixes))) - matched

    def __contains__(self, key: object) -> bool:
        return key in self.by_key

    def __len__(self) -> int:
        return len(self.by_key)

    def get(self, key: str) -> Mapping[str, Any] | None:
        return self.by_key.get(key)

    def get_many(self, keys: Collection[str]) -> dict[str, Mapping[str, Any]]:
        """The rows of those of ``keys`` that have a caption (one scenario's frames at a time)."""
        if isinstance(self.by_key, CaptionRows):
            return dict(self.by_key.many(keys))
        return {k: self.by_key[k] for k in keys if k in self.by_key}


def matches_future(caption: Mapping[str, Any], future: np.ndarray | None) -> bool:
    """Whether a caption was made for this future (a caption explains *this* trajectory)."""
    stored = caption.get("future")
    if stored is None or future is None:
        return False
    arr = np.asarray(stored, dtype=np.float64)
    return arr.shape == future.shape and bool(np.max(np.abs(arr - future)) <= FUTURE_TOLERANCE_M)
