"""Store maintenance: ``compact`` (merge small parts), ``check`` (is every file sound) and ``repair``.

``check`` validates every part's footer and schema against its table (``integrity.py``), every
run record, and lists leftover temporaries, compaction journals and dead runs (records still
``running`` whose process is gone, ``locks.py``); it is ok only when no file is bad, no temporary
is stale and no journal is pending. ``repair`` (``store check --repair``) finishes interrupted
compactions, moves bad parts and broken run records to ``quarantine/<time>/`` under their
relative path (nothing is deleted), deletes stale temporaries and marks dead runs ``crashed``.
Both, like compaction, are meant for when no job is writing.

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

from poutine_label.errors import StoreError
from poutine_label.store.integrity import (
    bad_parts,
    is_stale,
    part_rows,
    remove_temporaries,
    run_record_problem,
    temporaries,
)
from poutine_label.store.layout import QUARANTINE, RUNS, TABLES, TMP_SUFFIX, part_files, run_record_files
from poutine_label.store.locks import dead_runs, mark_crashed
from poutine_label.store.tables import SCHEMAS
from poutine_label.store.writer import _fsync_dir

JOURNAL_GLOB = "compaction-*.json"


@dataclass
class CompactReport:
    tables: dict[str, dict[str, int]] = field(default_factory=dict)
    recovered: int = 0
    removed_temporaries: int = 0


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
    """Merge each table's parts; refuses a store with a bad part (it would be merged in)."""
    root = Path(root)
    for table in TABLES:
        bad = bad_parts(root, table)
        if bad:
            raise StoreError(
                f"{len(bad)} bad part(s), first {bad[0].path.relative_to(root)}: {bad[0].kind}: {bad[0].reason}",
                hint=f"run `poutine-label store check --repair --store {root}` to quarantine them, then compact",
            )
    report = CompactReport(recovered=recover(root))
    report.removed_temporaries = len(remove_temporaries(root, stale_only=False))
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
    return sum(part_rows(p) for p in parts)


def check(root: Path, *, deep: bool = False) -> dict[str, Any]:
    """Every part's footer and schema (``deep``: and data), every run record, temporaries and
    journals; ``ok`` if sound."""
    root = Path(root)
    unreadable: list[dict[str, str]] = []
    schema: list[dict[str, str]] = []
    rows: dict[str, int] = {}
    for table in TABLES:
        rows[table] = 0
        bad = {b.path: b for b in bad_parts(root, table, deep=deep)}
        for part in part_files(root, table):
            if part in bad:
                entry = {"part": str(part.relative_to(root)), "reason": bad[part].reason}
                (unreadable if bad[part].kind == "unreadable" else schema).append(entry)
                continue
            try:
                rows[table] += part_rows(part)  # the footer read to validate it
            except (OSError, pa.ArrowException) as exc:  # changed since it was validated
                unreadable.append({"part": str(part.relative_to(root)), "reason": str(exc)})
    broken_runs = [
        {"run": str(path.relative_to(root)), "reason": problem}
        for path in run_record_files(root)
        if (problem := run_record_problem(path)) is not None
    ]
    tmps = temporaries(root)
    stale = [str(p.relative_to(root)) for p in tmps if is_stale(p)]
    journals = [str(p.relative_to(root)) for p in root.glob(JOURNAL_GLOB)]
    return {
        "rows": rows,
        "unreadable": unreadable,
        "schema": schema,
        "broken_runs": broken_runs,
        "temporaries": [str(p.relative_to(root)) for p in tmps],
        "stale_temporaries": stale,
        "journals": journals,
        "dead_runs": dead_runs(root),  # records still `running` whose process is gone (locks.py)
        "ok": not (unreadable or schema or broken_runs or stale or journals),
    }


def problems_line(report: dict[str, Any]) -> str:
    """One line naming what ``check`` found wrong (empty when ok)."""
    counts = [
        (len(report["unreadable"]), "unreadable part(s)"),
        (len(report["schema"]), "part(s) with another schema"),
        (len(report["broken_runs"]), "broken run record(s)"),
        (len(report["stale_temporaries"]), "temporaries left by a killed writer"),
        (len(report["journals"]), "interrupted compaction(s)"),
    ]
    found = ", ".join(f"{n} {what}" for n, what in counts if n)
    first = (report["unreadable"] + report["schema"] + report["broken_runs"])[:1]
    if first:
        name = first[0].get("part") or first[0].get("run")
        found += f" (first: {name}: {first[0]['reason']})"
    return found


def repair(root: Path, *, deep: bool = False) -> dict[str, Any]:
    """Finish compactions, quarantine bad parts and broken run records, delete stale temporaries."""
    root = Path(root)
    journals = recover(root)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:6]
    target = root / QUARANTINE / stamp
    bad = [b.path for table in TABLES for b in bad_parts(root, table, deep=deep)]
    bad += [p for p in run_record_files(root) if run_record_problem(p) is not None]
    moved = []
    for path in bad:
        rel = path.relative_to(root)
        (target / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, target / rel)
        moved.append(str(rel))
        folder = path.parent
        if folder != root / RUNS and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
    removed = [str(p.relative_to(root)) for p in remove_temporaries(root)]
    crashed = mark_crashed(root, dead_runs(root))
    return {
        "journals_finished": journals,
        "quarantined": moved,
        "quarantine": str(target.relative_to(root)) if moved else None,
        "removed_temporaries": removed,
        "marked_crashed": crashed,
    }
