"""Store maintenance: ``compact`` (merge small parts) and ``check`` (every part readable, dead runs).

Compaction rewrites every table's parts into a few large ones without changing their content (all
rows are kept, in part order; the views deduplicate as before). It is crash-safe through a
journal:

1. the new parts are written as ``*.parquet.tmp`` under ``<table>/compact-<id>/``;
2. ``compaction-<id>.json`` (the journal) is written atomically, naming the new and the old parts;
3. the new parts are renamed into place, the old parts deleted, the journal removed.

:func:`recover` (run before every compaction and by ``store check``) finishes step 3 for a journal
left by a crash, and deletes temporaries that no journal names (a crash before step 2: the old
parts are still the truth). Run compaction when no job is writing to the store.
"""

from __future__ import annotations

import json
import os
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from poutine_label.store.layout import TABLES, TMP_SUFFIX, part_files
from poutine_label.store.locks import dead_runs
from poutine_label.store.tables import SCHEMAS
from poutine_label.store.writer import _fsync_dir

JOURNAL_GLOB = "compaction-*.json"


@dataclass
class CompactReport:
    tables: dict[str, dict[str, int]] = field(default_factory=dict)
    recovered: int = 0


def _write_journal(root: Path, journal: dict[str, Any]) -> Path:
    path = root / f"compaction-{journal['id']}.json"
    tmp = path.with_name(path.name + TMP_SUFFIX)
    tmp.write_text(json.dumps(journal, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    _fsync_dir(root)
    return path


def _finish(root: Path, journal: dict[str, Any]) -> None:
    for rel in journal["new"]:
        final = root / rel
        tmp = final.with_name(final.name + TMP_SUFFIX)
        if tmp.exists():
            os.replace(tmp, final)
    for rel in journal["old"]:
        (root / rel).unlink(missing_ok=True)
    for rel in journal["old"]:
        folder = (root / rel).parent
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def recover(root: Path) -> int:
    """Finish interrupted compactions and delete orphaned temporaries; returns journals finished."""
    root = Path(root)
    finished = 0
    named: set[Path] = set()
    for path in sorted(root.glob(JOURNAL_GLOB)):
        journal = json.loads(path.read_text(encoding="utf-8"))
        named.update(root / rel for rel in journal["new"])
        _finish(root, journal)
        path.unlink()
        finished += 1
    for table in TABLES:
        for tmp in (root / table).glob(f"compact-*/*{TMP_SUFFIX}"):
            if tmp.with_name(tmp.name[: -len(TMP_SUFFIX)]) not in named:
                tmp.unlink()
        for folder in (root / table).glob("compact-*"):
            if folder.is_dir() and not any(folder.iterdir()):
                folder.rmdir()
    return finished


def compact(root: Path, *, target_rows: int = 200_000) -> CompactReport:
    root = Path(root)
    report = CompactReport(recovered=recover(root))
    for table in TABLES:
        old = part_files(root, table)
        if len(old) <= 1:
            report.tables[table] = {"parts_before": len(old), "parts_after": len(old), "rows": _rows(old)}
            continue
        cid = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:8]
        folder = root / table / f"compact-{cid}"
        folder.mkdir(parents=True)
        dataset = pads.dataset([str(p) for p in old], format="parquet", schema=SCHEMAS[table])
        new: list[Path] = []
        writer: pq.ParquetWriter | None = None
        rows_in_part = 0
        total = 0
        try:
            for batch in dataset.to_batches():
                if writer is None or rows_in_part >= target_rows:
                    if writer is not None:
                        writer.close()
                    final = folder / f"part-{len(new):06d}.parquet"
                    new.append(final)
                    writer = pq.ParquetWriter(str(final) + TMP_SUFFIX, SCHEMAS[table], compression="zstd")
                    rows_in_part = 0
                writer.write_table(pa.Table.from_batches([batch], schema=SCHEMAS[table]))
                rows_in_part += batch.num_rows
                total += batch.num_rows
        finally:
            if writer is not None:
                writer.close()
        for path in new:
            with open(str(path) + TMP_SUFFIX, "rb") as fh:
                os.fsync(fh.fileno())
        journal = {
            "id": cid,
            "table": table,
            "new": [str(p.relative_to(root)) for p in new],
            "old": [str(p.relative_to(root)) for p in old],
        }
        journal_path = _write_journal(root, journal)
        _finish(root, journal)
        journal_path.unlink()
        report.tables[table] = {"parts_before": len(old), "parts_after": len(new), "rows": total}
    return report


def _rows(parts: list[Path]) -> int:
    return sum(pq.read_metadata(p).num_rows for p in parts)


def check(root: Path) -> dict[str, Any]:
    """Every part's footer is readable; lists unreadable parts and leftover temporaries."""
    root = Path(root)
    bad: list[dict[str, str]] = []
    rows: dict[str, int] = {}
    for table in TABLES:
        rows[table] = 0
        for part in part_files(root, table):
            try:
                rows[table] += pq.read_metadata(part).num_rows
            except (OSError, pa.ArrowInvalid) as exc:
                bad.append({"part": str(part.relative_to(root)), "reason": str(exc)})
    temporaries = [str(p.relative_to(root)) for p in root.rglob(f"*{TMP_SUFFIX}")]
    journals = [str(p.relative_to(root)) for p in root.glob(JOURNAL_GLOB)]
    return {
        "rows": rows,
        "unreadable": bad,
        "temporaries": temporaries,
        "journals": journals,
        "dead_runs": dead_runs(root),  # records still `running` whose process is gone (locks.py)
        "ok": not bad,
    }
