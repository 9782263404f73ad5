"""Run :func:`~poutine_label.audit.batch.audit_batch` over a stream of batches, on every core, in
flat memory; write the checks as whole tables.

* **Workers.** Batches go to a pool of ``workers`` processes (the CLI's default: every core), at
  most ``2 * workers`` in flight, and come back in the order they went: memory is bounded by a
  few batches, never by the store, and the parts are the same whatever the number of workers.
  A stream of one batch is audited in this process (a pool would only add its start-up). The
  pool starts its processes with ``spawn``: this process holds DuckDB's threads, which a fork
  must not copy.
* **Parts.** :class:`ChecksParts` gathers the checks tables of whole batches and writes one part
  of at least ``flush_rows`` rows at a time (atomically, like :class:`~poutine_label.store.StoreWriter`,
  whose lock and store id it holds): a caption's checks are never split across two parts, since a
  batch never is.
"""

from __future__ import annotations

import multiprocessing
import os
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from datetime import datetime
from itertools import chain
from pathlib import Path
from typing import Any

import pyarrow as pa

from poutine_label.audit.batch import BatchAudit, audit_batch
from poutine_label.store import StoreWriter
from poutine_label.store.layout import part_path
from poutine_label.store.writer import write_part_atomic


def default_workers() -> int:
    return os.cpu_count() or 1


def audit_batches(
    batches: Iterable[pa.RecordBatch], audit_id: str, audited_at: datetime, workers: int = 1
) -> Iterator[BatchAudit]:
    """The audit of each batch, in order (``workers`` processes; 1 audits here)."""
    stream = iter(batches)
    first = [b for b in (next(stream, None), next(stream, None)) if b is not None]
    if workers == 1 or len(first) < 2:
        for batch in chain(first, stream):
            yield audit_batch(batch, audit_id, audited_at)
        return
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        pending: deque[Future[BatchAudit]] = deque()
        for batch in chain(first, stream):
            pending.append(pool.submit(audit_batch, batch, audit_id, audited_at))
            if len(pending) >= 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


class ChecksParts:
    """Whole tables of ``checks`` rows, written as parts of ``checks/<audit_id>/``."""

    def __init__(self, root: Path, audit_id: str, *, flush_rows: int = 50_000) -> None:
        self.root = Path(root)
        self.audit_id = audit_id
        self.flush_rows = flush_rows
        self._writer = StoreWriter(self.root, audit_id)  # the store lock and id; it writes nothing
        folder = self.root / "checks" / audit_id
        seqs = [int(p.name[5:11]) for p in folder.glob("part-*.parquet") if p.name[5:11].isdigit()]
        self._seq = max(seqs, default=-1) + 1
        self._tables: list[pa.Table] = []
        self._rows = 0
        self.written = 0

    def add(self, table: pa.Table) -> None:
        """Buffer ``table`` (never split); write a part once ``flush_rows`` rows are buffered."""
        if table.num_rows:
            self._tables.append(table)
            self._rows += table.num_rows
        if self._rows >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        if not self._rows:
            return
        table = pa.concat_tables(self._tables).combine_chunks()
        path = part_path(self.root, "checks", self.audit_id, self._seq)
        write_part_atomic(path, table, root=self.root, store_id=self._writer.store_id)
        self._seq += 1
        self.written += table.num_rows
        self._tables, self._rows = [], 0

    def close(self) -> None:
        """Write what is buffered and release the store lock (also when the write fails)."""
        try:
            self.flush()
        finally:
            self._writer.close()

    def __enter__(self) -> ChecksParts:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
