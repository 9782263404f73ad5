"""Append-only writer of Parquet parts.

Rows are buffered per table and flushed as one part file every ``flush_rows`` rows or
``flush_seconds`` seconds (whichever comes first), and on close. Each part is written under a
temporary name, fsynced, and renamed into place: after a crash at any moment, every ``*.parquet``
file is complete, and at most the rows not yet flushed are lost.

Rows added inside ``with writer.group():`` (a caption and its audit checks) are flushed together:
no flush happens inside a group, so a caption's checks are never split across two flushes. A
flush writes the tables in :data:`TABLES` order (captions before checks): a crash between two
renames leaves at worst a caption without checks, which ``inspect audit`` audits.

A row that cannot be converted to its table's schema (an int too big for its column, a list where
a string goes) never costs the other rows: the batch is retried row by row, the good rows are
written, and each bad row is listed in :attr:`StoreWriter.rejected` with its reason. A rejected
caption is stored as a failure (reason ``store_write``, the answer JSON as raw text), so its
answer is not lost. An ``OSError`` is not a row problem and is raised; a full disk is a
:class:`StoreError` naming the store, and the rows of the part that could not be written stay
buffered for the next flush (``diskio.py``).

Every part is stamped with the store's id (``meta.py``), and a writer holds the store lock shared
for its life (``locks.py``): ``store compact`` and ``--repair`` do not run meanwhile.

A caption whose id is already in the store (or in this writer) is dropped: writing the same caption
twice is a no-op.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from poutine_label.store.diskio import write_atomic
from poutine_label.store.idset import IdSet
from poutine_label.store.layout import STORE_ID_KEY, TABLES, TMP_SUFFIX, part_path
from poutine_label.store.locks import release_lock, take_writer_lock
from poutine_label.store.meta import ensure_store_id, read_meta
from poutine_label.store.tables import FAILURES, REASON_STORE_WRITE, SCHEMAS

# Conversion errors of a row's values (ArrowInvalid is a ValueError, ArrowTypeError a TypeError).
_ROW_ERRORS = (pa.ArrowException, OverflowError, TypeError, ValueError)


def write_part_atomic(
    path: Path, table: pa.Table, *, root: Path | None = None, store_id: str | None = None
) -> None:
    """Write a part via a fsynced temporary, stamped with ``store_id``; a full disk is a StoreError
    naming the store (``root``) and leaves no temporary."""
    root = root or path.parent.parent.parent
    if store_id is not None:
        table = table.replace_schema_metadata(
            {**(table.schema.metadata or {}), STORE_ID_KEY: store_id.encode()}
        )
    write_atomic(
        root,
        path,
        lambda fh: pq.write_table(table, fh, compression="zstd"),
        kept="the rows of this part are kept in memory and written at the next flush; "
        "stopped, the run resumes where it stopped",
        tmp=path.with_name(path.name + TMP_SUFFIX),
    )


@dataclass(frozen=True)
class Rejected:
    """A row the writer could not store: its table, key (caption id, frame key) and reason."""

    table: str
    key: str
    reason: str

    def __str__(self) -> str:
        return f"{self.table} row {self.key} not stored: {self.reason}"


def _row_error(exc: BaseException) -> bool:
    return isinstance(exc, _ROW_ERRORS) and not isinstance(exc, OSError)


def _fits(value: Any, type_: pa.DataType) -> bool:
    try:
        pa.array([value], type=type_)
    except Exception as exc:
        if _row_error(exc):
            return False
        raise
    return True


def _row_key(row: dict[str, Any], index: int) -> str:
    for name in ("caption_id", "frame_key", "source"):
        if row.get(name) is not None:
            return str(row[name])
    return f"#{index}"


def failure_of_caption(row: dict[str, Any], reason: str) -> dict[str, Any]:
    """The failure row that keeps a caption row's answer when the caption cannot be stored."""
    answer = row.get("answer_json")
    failure = {name: row[name] for name in FAILURES.names if name in row}
    failure |= {
        "reason": REASON_STORE_WRITE,
        "detail": f"the caption could not be stored: {reason}",
        "raw_text": answer if isinstance(answer, str) else repr(answer),
        "history": None,
    }
    return {k: v for k, v in failure.items() if _fits(v, FAILURES.field(k).type)}


class StoreWriter:
    def __init__(
        self,
        root: Path,
        run_id: str,
        *,
        known_ids: IdSet | set[str] | None = None,
        flush_rows: int = 256,
        flush_seconds: float = 30.0,
        store_id: str | None = None,
    ) -> None:
        self.root = Path(root)
        self.run_id = run_id
        self.store_id = store_id or ensure_store_id(self.root, read_meta(self.root))
        self._lock = take_writer_lock(self.root)  # compaction waits for it (locks.py)
        self.flush_rows = flush_rows
        self.flush_seconds = flush_seconds
        # the caption ids already stored (an IdSet: 16 bytes an id), and those this writer adds
        self._known = known_ids if known_ids is not None else IdSet()
        self._buffers: dict[str, list[dict[str, Any]]] = {t: [] for t in TABLES}
        self._seq = {t: self._next_seq(t) for t in TABLES}
        self._last_flush = time.monotonic()
        self.written = {t: 0 for t in TABLES}
        self.duplicates = 0
        self.rejected: list[Rejected] = []
        self._deferred = 0

    def _next_seq(self, table: str) -> int:
        folder = self.root / table / self.run_id
        if not folder.is_dir():
            return 0
        seqs = [int(p.name[5:11]) for p in folder.glob("part-*.parquet") if p.name[5:11].isdigit()]
        return max(seqs, default=-1) + 1

    def add(self, table: str, row: dict[str, Any]) -> bool:
        """Buffer a row; a caption whose id is already known is dropped (returns False).

        Failures are not deduplicated: a frame is only re-asked on purpose (``--redo``), and each
        failed try is history worth keeping.
        """
        if table == "captions":
            cid = row["caption_id"]
            if cid in self._known:
                self.duplicates += 1
                return False
            self._known.add(cid)
        self._buffers[table].append(row)
        self.maybe_flush()
        return True

    def add_many(self, table: str, rows: Iterable[dict[str, Any]]) -> int:
        return sum(self.add(table, r) for r in rows)

    @contextlib.contextmanager
    def group(self) -> Iterator[StoreWriter]:
        """Rows added inside land in the same flush (no flush until the outermost group ends)."""
        self._deferred += 1
        try:
            yield self
        finally:
            self._deferred -= 1
        if not self._deferred:
            self.maybe_flush()

    def take_rejected(self) -> list[Rejected]:
        """The rows rejected since the last call (and forget them)."""
        taken, self.rejected = self.rejected, []
        return taken

    def pending(self) -> int:
        return sum(len(b) for b in self._buffers.values())

    def maybe_flush(self) -> None:
        if self._deferred:
            return
        due = time.monotonic() - self._last_flush >= self.flush_seconds
        if due or any(len(b) >= self.flush_rows for b in self._buffers.values()):
            self.flush()

    def flush(self) -> list[Path]:
        written = []
        for table in TABLES:  # captions first: a rejected caption adds a failure row
            rows = self._buffers[table]
            if not rows:
                continue
            arrow = self._to_arrow(table, rows)
            if arrow.num_rows:
                path = part_path(self.root, table, self.run_id, self._seq[table])
                write_part_atomic(path, arrow, root=self.root, store_id=self.store_id)
                self._seq[table] += 1
                self.written[table] += arrow.num_rows
                written.append(path)
            self._buffers[table] = []
        self._last_flush = time.monotonic()
        return written

    def _to_arrow(self, table: str, rows: list[dict[str, Any]]) -> pa.Table:
        """The rows as a table of the table's schema; rows that do not convert are rejected."""
        schema = SCHEMAS[table]
        try:
            return pa.Table.from_pylist(rows, schema=schema)
        except Exception as exc:
            if not _row_error(exc):
                raise
        good = []
        for index, row in enumerate(rows):
            try:
                pa.Table.from_pylist([row], schema=schema)
            except Exception as exc:
                if not _row_error(exc):
                    raise
                self._reject(table, row, index, exc)
            else:
                good.append(row)
        return pa.Table.from_pylist(good, schema=schema)

    def _reject(self, table: str, row: dict[str, Any], index: int, exc: BaseException) -> None:
        schema = SCHEMAS[table]
        columns = [n for n in schema.names if n in row and not _fits(row[n], schema.field(n).type)]
        where = f"column {', '.join(map(repr, columns))}: " if columns else ""
        reason = f"{where}{type(exc).__name__}: {' '.join(str(exc).split())}"
        self.rejected.append(Rejected(table, _row_key(row, index), reason))
        if table == "captions":
            self._buffers["failures"].append(failure_of_caption(row, reason))

    def close(self) -> None:
        """Flush what is buffered and release the store lock (also when the flush fails)."""
        try:
            self.flush()
        finally:
            release_lock(self._lock)
            self._lock = None
