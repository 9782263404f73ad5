"""Store maintenance: ``compact`` (merge small parts), ``check`` (is every file sound) and ``repair``.

``check`` validates every part's footer and schema against its table (``integrity.py``), every
run record (``records.py``), and lists foreign parts (another store's, ``integrity.py``), parts
and run records reached through a symbolic link, leftover temporaries, pending compaction
journals and dead runs (records still ``running`` whose process is gone, ``locks.py``); it is ok
only when none of these but dead runs and fresh temporaries is found.

``repair`` (``store check --repair``) and ``compact`` hold the store lock exclusive
(``locks.maintenance_lock``): they refuse, naming the run, while a run or any writer is alive
(``wait_s``: wait up to that long for it). ``repair`` finishes or rolls back interrupted
compactions (``compaction.recover``), moves bad, foreign and linked parts, broken run records and
stale temporaries to ``quarantine/<time>/`` under their relative path (nothing is deleted; a link
is moved itself, never what it points to) and marks dead runs ``crashed``. A broken
``poutine-store.json`` is rebuilt by ``store init --adopt`` or ``store check --repair``
(``meta.rebuild_meta``). Compaction itself is described in ``compaction.py``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pyarrow as pa

from poutine_label.errors import StoreError
from poutine_label.store.compaction import CompactReport, compact_tables, recover
from poutine_label.store.diskio import Quarantine, quarantine_stamp
from poutine_label.store.integrity import (
    bad_parts,
    broken_run_records,
    is_stale,
    known_run_ids,
    linked_run_records,
    part_listing,
    part_rows,
    temporaries,
)
from poutine_label.store.journal import journals, load_journal
from poutine_label.store.layout import JOURNAL_GLOB, RUNS, TABLES, part_files
from poutine_label.store.locks import dead_runs, maintenance_lock, mark_crashed
from poutine_label.store.meta import ensure_store_id, read_meta

__all__ = ["CompactReport", "check", "compact", "problems_line", "recover", "repair"]


def compact(root: Path, *, target_rows: int = 200_000, wait_s: float = 0.0) -> CompactReport:
    """Merge each table's parts (``compaction.py``); refuses a store with a bad, foreign or linked
    part (it would be merged in) and, unless it frees up within ``wait_s``, a store being written."""
    root = Path(root)
    with maintenance_lock(root, "compact", wait_s=wait_s):
        store_id = ensure_store_id(root, read_meta(root))
        quarantine = Quarantine(root, quarantine_stamp())
        recovery = recover(root, quarantine)
        if recovery.unresolved:
            raise StoreError(
                f"{root}: an interrupted compaction cannot be finished: {recovery.unresolved[0]}",
                hint="what is left needs a look by hand (`poutine-label store check` lists it)",
            )
        report = CompactReport(recovered=recovery.finished, rolled_back=recovery.rolled_back)
        compact_tables(root, store_id, target_rows, quarantine, report)
        report.quarantined = quarantine.moved
    return report


def _journal_entries(root: Path) -> list[dict[str, Any]]:
    out = []
    for path in sorted(root.glob(JOURNAL_GLOB)):
        try:
            journal = load_journal(path)
        except StoreError as exc:
            out.append({"journal": path.name, "phase": None, "problem": str(exc)})
            continue
        phase = "committed" if journal.committed(root) else "prepared"
        out.append({"journal": path.name, "phase": phase, "table": journal.table})
    return out


def _foreign_and_linked(
    root: Path, store_id: str | None
) -> tuple[list[dict[str, str]], list[dict[str, str]]]:
    foreign: list[dict[str, str]] = []
    linked: list[dict[str, str]] = []
    known = known_run_ids(root)
    try:
        hidden_ok: dict[Path, str] = {}  # journals are reported on their own
        for table in TABLES:
            for item in part_listing(root, table, store_id, known, hidden=hidden_ok).left_out:
                entry = {"path": str(item.path.relative_to(root)), "reason": item.reason}
                if item.kind == "foreign":
                    foreign.append(entry)
                elif item.kind == "linked":
                    linked.append(entry)
    except StoreError:  # a bad part: reported on its own, and foreign parts once it is out
        pass
    for item in linked_run_records(root):
        linked.append({"path": str(item.path.relative_to(root)), "reason": item.reason})
    return foreign, linked


def check(root: Path, *, deep: bool = False) -> dict[str, Any]:
    """Every part's footer and schema (``deep``: and data), every run record, foreign and linked
    parts, temporaries and journals; ``ok`` if sound."""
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
            if part.is_symlink() or not part.resolve().is_relative_to(root.resolve()):
                continue  # linked: listed below, not read
            try:
                rows[table] += part_rows(part)  # the footer read to validate it
            except (OSError, pa.ArrowException) as exc:  # changed since it was validated
                unreadable.append({"part": str(part.relative_to(root)), "reason": str(exc)})
    broken_runs = [
        {"run": str(path.relative_to(root)), "reason": why} for path, why in broken_run_records(root)
    ]
    try:
        store_id = read_meta(root).get("store_id")
    except StoreError:
        store_id = None
    foreign, linked = _foreign_and_linked(root, store_id if isinstance(store_id, str) else None)
    tmps = temporaries(root)
    stale = [str(p.relative_to(root)) for p in tmps if is_stale(p)]
    journal_entries = _journal_entries(root)
    return {
        "rows": rows,
        "store_id": store_id,
        "unreadable": unreadable,
        "schema": schema,
        "broken_runs": broken_runs,
        "foreign": foreign,
        "linked": linked,
        "temporaries": [str(p.relative_to(root)) for p in tmps],
        "stale_temporaries": stale,
        "journals": [entry["journal"] for entry in journal_entries],
        "journal_phases": journal_entries,
        "dead_runs": dead_runs(root),  # records still `running` whose process is gone (locks.py)
        "ok": not (unreadable or schema or broken_runs or foreign or linked or stale or journal_entries),
    }


def problems_line(report: dict[str, Any]) -> str:
    """One line naming what ``check`` found wrong (empty when ok)."""
    counts = [
        (len(report["unreadable"]), "unreadable part(s)"),
        (len(report["schema"]), "part(s) with another schema"),
        (len(report["broken_runs"]), "broken run record(s)"),
        (len(report["foreign"]), "part(s) of another store"),
        (len(report["linked"]), "symbolic link(s) in the store"),
        (len(report["stale_temporaries"]), "temporaries left by a killed writer"),
        (len(report["journals"]), "interrupted compaction(s)"),
    ]
    found = ", ".join(f"{n} {what}" for n, what in counts if n)
    first = (
        report["unreadable"] + report["schema"] + report["broken_runs"] + report["foreign"] + report["linked"]
    )[:1]
    if first:
        name = first[0].get("part") or first[0].get("run") or first[0].get("path")
        found += f" (first: {name}: {first[0]['reason']})"
    return found


def repair(root: Path, *, deep: bool = False, wait_s: float = 0.0) -> dict[str, Any]:
    """Finish or roll back compactions; quarantine bad, foreign and linked parts, broken run records
    and stale temporaries; mark dead runs crashed. Refused while a run writes (``compact``)."""
    root = Path(root)
    with maintenance_lock(root, "check --repair", wait_s=wait_s):
        quarantine = Quarantine(root, quarantine_stamp())
        try:
            recovery = recover(root, quarantine)
            unresolved = recovery.unresolved
        except StoreError as exc:  # an unreadable journal: left for a look by hand
            recovery, unresolved = None, [str(exc)]
        for table in TABLES:
            for bad in bad_parts(root, table, deep=deep):
                _move(root, quarantine, bad.path)
        for path, _ in broken_run_records(root):
            _move(root, quarantine, path)
        try:
            store_id = ensure_store_id(root, read_meta(root))
        except StoreError:
            store_id = None
        foreign, linked = _foreign_and_linked(root, store_id)
        for entry in foreign + linked:
            _move(root, quarantine, root / entry["path"])
        stale = [p for p in temporaries(root) if is_stale(p) and not _in_compaction(root, p)]
        for path in stale:
            _move(root, quarantine, path)
        crashed = mark_crashed(root, dead_runs(root))
    return {
        "journals_finished": recovery.finished if recovery else 0,
        "journals_rolled_back": recovery.rolled_back if recovery else 0,
        "journals_unresolved": unresolved,
        "quarantined": [rel for rel in quarantine.moved if not _is_temporary(rel)],
        "quarantined_temporaries": [rel for rel in quarantine.moved if _is_temporary(rel)],
        "quarantine": quarantine.used,
        "marked_crashed": crashed,
    }


def _is_temporary(rel: str) -> bool:
    return rel.endswith(".tmp") or "/compact-" in rel


def _in_compaction(root: Path, path: Path) -> bool:
    parts = path.relative_to(root).parts
    return len(parts) >= 2 and parts[0] in TABLES and parts[1].startswith("compact-") and bool(journals(root))


def _move(root: Path, quarantine: Quarantine, path: Path) -> None:
    if not (path.exists() or path.is_symlink()):
        return
    quarantine.move(path)
    folder = path.parent
    if folder not in (root, root / RUNS) and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
