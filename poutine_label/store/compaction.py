"""Compaction: merge each table's small parts into a few large ones, never losing or doubling a row.

``compact`` holds the store lock exclusive (``locks.maintenance_lock``: refused, or waiting with
``wait_s``, while a run or any writer is alive) and rewrites one table at a time in named steps
(:func:`_step`; the tests crash the process at every one of them)::

    tmp_written      each new part written as <table>/compact-<id>/part-<n>.parquet.tmp, stamped
    tmp_synced       all fsynced, re-read and verified: rows and ids hash equal what was read
    journal_written  compaction-<id>.json: new parts (rows, ids hash each), old parts, "prepared"
    renamed          each new part renamed into place (then the folder fsynced)
    verified         every new part checked under its final name (size and footer's row count)
    committed        the journal's phase becomes "committed"
    old_deleted      each old part deleted
    journal_removed  the journal deleted: done

Readers use the old parts until the journal says ``committed`` and the new ones after
(``journal.hidden_parts``), so at no step is a row shown twice or missing. The *ids hash* of a set
of rows is the sum, modulo 2**128, of the BLAKE2b hashes of each row's key columns
(:data:`KEY_COLUMNS`): independent of row order and additive over parts, so the new parts' hashes
add up to the hash of the rows read from the old ones.

:func:`recover` (run by ``compact`` before it starts and by ``store check --repair``) finishes what
a crash left: a committed journal whose new parts all verify has its remaining old parts deleted;
a prepared one is rolled forward when every new part (renamed or still a temporary) verifies,
else rolled back (its new parts go to the quarantine, the old ones stay). Whatever cannot be
verified is left as it is, journal included, and reported: nothing is deleted on a guess.
Temporaries of a compaction that wrote no journal are quarantined.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from poutine_label.errors import StoreError
from poutine_label.store.diskio import Quarantine, fsync_dir, guarded_write, is_disk_full, write_atomic
from poutine_label.store.integrity import (
    bad_parts,
    known_run_ids,
    linked_run_records,
    part_listing,
    part_problem,
    part_rows,
    remove_temporaries,
)
from poutine_label.store.journal import COMMITTED, PREPARED, Journal, NewPart, journals, temporary_of
from poutine_label.store.layout import STORE_ID_KEY, TABLES, TMP_SUFFIX
from poutine_label.store.tables import SCHEMAS

# The columns that identify a row of each table (what the ids hash covers).
KEY_COLUMNS = {
    "captions": ("caption_id", "run_id", "created_at"),
    "failures": ("caption_id", "run_id", "created_at", "reason"),
    "frames": ("frame_key", "source", "run_id", "created_at", "status"),
    "checks": ("caption_id", "audit_id", "rule", "audited_at"),
    "reviews": ("review_id",),
}
_MOD = 2**128
_NULL, _SEPARATOR = "\x00", "\x1f"  # a key column's null, and what joins a row's key columns
REPAIR_HINT = "run `poutine-label store check --repair --store {root}` to quarantine them, then compact"


def _step(name: str) -> None:
    """A named point between two steps of a compaction (a no-op: tests crash the process here)."""


@dataclass
class IdsHash:
    """Rows and ids hash of a set of rows (see the module docstring)."""

    rows: int = 0
    total: int = 0

    def add(self, data: pa.Table | pa.RecordBatch, table: str) -> None:
        columns = []
        for name in KEY_COLUMNS[table]:
            column = data.column(name) if name in data.schema.names else pa.nulls(data.num_rows)
            columns.append(pc.fill_null(pc.cast(column, pa.string()), _NULL))
        keys = pc.binary_join_element_wise(*columns, _SEPARATOR).to_pylist() if data.num_rows else []
        total = self.total
        blake2b, from_bytes = hashlib.blake2b, int.from_bytes
        for key in keys:
            total += from_bytes(blake2b(key.encode("utf-8"), digest_size=16).digest(), "big")
        self.total = total % _MOD
        self.rows += data.num_rows

    @property
    def hexdigest(self) -> str:
        return f"sum-b2:{self.total:032x}"


def file_ids_hash(path: Path, table: str) -> IdsHash:
    """Rows and ids hash of one part file, read from disk."""
    file = pq.ParquetFile(path)
    names = [n for n in KEY_COLUMNS[table] if n in file.schema_arrow.names]
    digest = IdsHash()
    digest.add(file.read(columns=names), table)
    return digest


@dataclass
class CompactReport:
    tables: dict[str, dict[str, int]] = field(default_factory=dict)
    recovered: int = 0
    rolled_back: int = 0
    removed_temporaries: int = 0
    quarantined: list[str] = field(default_factory=list)


@dataclass
class Recovery:
    finished: int = 0
    rolled_back: int = 0
    unresolved: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------- verification
def _verify(root: Path, journal: Journal, *, allow_tmp: bool) -> str | None:
    """Why the journal's new parts do not hold what it says (None: they do)."""
    total = 0
    for part in journal.new:
        final = root / part.path
        path = final if final.is_file() else temporary_of(final) if allow_tmp else final
        if not path.is_file():
            return f"new part {part.path} is missing"
        bad = part_problem(path, journal.table)
        if bad is not None:
            return f"new part {part.path} is {bad.kind}: {bad.reason}"
        if part.rows is None:  # a journal of an older version: readable with the right schema is all
            continue
        try:
            digest = file_ids_hash(path, journal.table)
        except (OSError, pa.ArrowException) as exc:
            return f"new part {part.path} is unreadable: {' '.join(str(exc).split())}"
        if digest.rows != part.rows or digest.hexdigest != part.ids_hash:
            return (
                f"new part {part.path} holds {digest.rows} rows ({digest.hexdigest}), "
                f"the journal says {part.rows} ({part.ids_hash})"
            )
        total += digest.rows
    if journal.rows is not None and total != journal.rows:
        return f"the new parts hold {total} rows, the old ones {journal.rows}"
    return None


def _verify_renamed(root: Path, journal: Journal, sizes: list[int]) -> str | None:
    """Why the renamed new parts are not the verified temporaries (a rename keeps the content:
    their sizes and footers' row counts are checked, not their data again)."""
    for part, size in zip(journal.new, sizes, strict=True):
        final = root / part.path
        try:
            if final.stat().st_size != size or part_rows(final) != part.rows:
                return f"new part {part.path} changed while it was renamed"
        except (OSError, pa.ArrowException) as exc:
            return f"new part {part.path} is unreadable: {' '.join(str(exc).split())}"
    return None


def _rename_temporaries(root: Path, journal: Journal) -> None:
    for part in journal.new:
        final = root / part.path
        tmp = temporary_of(final)
        if not final.exists() and tmp.exists():
            os.replace(tmp, final)
            _step("renamed")
    for folder in {(root / p.path).parent for p in journal.new}:
        fsync_dir(folder)


def _delete_old(root: Path, journal: Journal) -> None:
    for rel in journal.old:
        path = root / rel
        if path.exists():
            path.unlink()
            _step("old_deleted")
    for folder in sorted({(root / rel).parent for rel in journal.old}):
        fsync_dir(folder)
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def _commit(root: Path, journal: Journal) -> None:
    """From ``prepared`` with every new part verified in place: commit, delete the old, finish."""
    _write_journal(root, journal, COMMITTED)
    _step("committed")
    _finish_committed(root, journal)


def _finish_committed(root: Path, journal: Journal) -> None:
    _delete_old(root, journal)
    journal.path.unlink()
    fsync_dir(root)
    _step("journal_removed")


def _write_journal(root: Path, journal: Journal, phase: str) -> None:
    data = {**journal.to_json(), "phase": phase}
    write_atomic(
        root,
        journal.path,
        (json.dumps(data, indent=2) + "\n").encode("utf-8"),
        kept="the old parts are unchanged and still the truth",
    )


def _quarantine_new(root: Path, journal: Journal, quarantine: Quarantine) -> None:
    for part in journal.new:
        for path in (root / part.path, temporary_of(root / part.path)):
            if path.exists():
                quarantine.move(path)


def recover(root: Path, quarantine: Quarantine) -> Recovery:
    """Finish or roll back every pending compaction (module docstring); quarantine orphans."""
    root = Path(root)
    out = Recovery()
    named: set[Path] = set()
    for journal in journals(root):
        named.update(root / p.path for p in journal.new)
        if journal.committed(root):
            problem = _verify(root, journal, allow_tmp=journal.phase is None)
            if problem is not None:
                out.unresolved.append(f"{journal.path.name}: {problem} (the remaining old parts are kept)")
                continue
            _rename_temporaries(root, journal)  # only a journal of an older version has any
            _finish_committed(root, journal)
            out.finished += 1
            continue
        problem = _verify(root, journal, allow_tmp=True)
        if problem is None:
            _rename_temporaries(root, journal)
            problem = _verify(root, journal, allow_tmp=False)
            if problem is None:
                _commit(root, journal)
                out.finished += 1
                continue
        if not all((root / rel).is_file() for rel in journal.old):
            out.unresolved.append(f"{journal.path.name}: {problem}, and old parts are missing")
            continue
        _quarantine_new(root, journal, quarantine)  # the old parts are complete: roll back
        journal.path.unlink()
        fsync_dir(root)
        out.rolled_back += 1
    for table in TABLES:
        for folder in sorted((root / table).glob("compact-*")):
            if not folder.is_dir() or folder.is_symlink():
                continue
            for path in sorted(folder.glob(f"*{TMP_SUFFIX}")):
                final = path.with_name(path.name.removesuffix(TMP_SUFFIX))
                if final not in named:  # written before its journal: the old parts are the truth
                    quarantine.move(path)
            if not any(folder.iterdir()):
                folder.rmdir()
    return out


# ---------------------------------------------------------------------- compaction
def refuse_unsound(root: Path, store_id: str | None) -> None:
    """A StoreError when a table has a bad, foreign or linked part (it would be merged in)."""
    for table in TABLES:
        bad = bad_parts(root, table)
        if bad:
            raise StoreError(
                f"{len(bad)} bad part(s), first {bad[0].path.relative_to(root)}: {bad[0].kind}: {bad[0].reason}",
                hint=REPAIR_HINT.format(root=root),
            )
        listing = part_listing(root, table, store_id, known_run_ids(root))
        strays = [item for item in listing.left_out if item.kind != "compaction"]
        if strays:
            raise StoreError(
                f"{len(strays)} {table} part(s) that are not this store's, first "
                f"{strays[0].path.relative_to(root)}: {strays[0].reason}",
                hint=REPAIR_HINT.format(root=root),
            )
    if linked_run_records(root):
        first = linked_run_records(root)[0]
        raise StoreError(
            f"{first.path.relative_to(root)}: {first.reason}", hint=REPAIR_HINT.format(root=root)
        )


def compact_table(
    root: Path, table: str, old: list[Path], store_id: str | None, target_rows: int, quarantine: Quarantine
) -> int:
    """Rewrite ``old`` (the table's parts) into parts of ``target_rows`` rows; returns their count."""
    cid = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:8]
    folder = root / table / f"compact-{cid}"
    folder.mkdir(parents=True)
    schema = SCHEMAS[table]
    if store_id is not None:
        schema = schema.with_metadata({STORE_ID_KEY: store_id.encode()})
    read = IdsHash()
    new: list[tuple[Path, IdsHash]] = []
    tmps: list[Path] = []
    writer: pq.ParquetWriter | None = None
    kept = "the old parts are unchanged and still the truth"
    with guarded_write(root, folder, tmps, kept):
        try:
            dataset = pads.dataset([str(p) for p in old], format="parquet", schema=SCHEMAS[table])
            for batch in dataset.to_batches():
                if writer is None or new[-1][1].rows >= target_rows:
                    if writer is not None:
                        writer.close()
                        _step("tmp_written")
                    final = folder / f"part-{len(new):06d}.parquet"
                    tmps.append(temporary_of(final))
                    new.append((final, IdsHash()))
                    writer = pq.ParquetWriter(str(tmps[-1]), schema, compression="zstd")
                writer.write_table(pa.Table.from_batches([batch], schema=SCHEMAS[table]))
                new[-1][1].add(batch, table)
                read.add(batch, table)
        finally:
            if writer is not None:
                writer.close()
        _step("tmp_written")
        for tmp in tmps:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        fsync_dir(folder)
    _step("tmp_synced")
    expected = sum(part_rows(p) for p in old)
    problem = (
        None if read.rows == expected else f"read {read.rows} rows from parts whose footers say {expected}"
    )
    for (_final, digest), tmp in zip(new, tmps, strict=True):
        on_disk = file_ids_hash(tmp, table)
        if problem is None and (on_disk.rows, on_disk.total) != (digest.rows, digest.total):
            problem = f"{tmp.relative_to(root)} holds {on_disk.rows} rows, {digest.rows} were written"
    journal = Journal(
        path=root / f"compaction-{cid}.json",
        id=cid,
        table=table,
        phase=PREPARED,
        new=[NewPart(str(final.relative_to(root)), d.rows, d.hexdigest) for final, d in new],
        old=[str(p.relative_to(root)) for p in old],
        rows=read.rows,
        ids_hash=read.hexdigest,
    )
    if problem is not None:
        _quarantine_new(root, journal, quarantine)
        folder.rmdir()
        raise StoreError(
            f"{root}/{table}: compaction stopped, nothing changed: {problem}",
            hint=f"run `poutine-label store check --deep --store {root}`; the new parts are in {quarantine.used}",
        )
    try:
        _write_journal(root, journal, PREPARED)
    except StoreError:  # a full disk: the copies go, the old parts are the truth
        for tmp in tmps:
            tmp.unlink(missing_ok=True)
        folder.rmdir()
        raise
    _step("journal_written")
    sizes = [tmp.stat().st_size for tmp in tmps]
    _rename_temporaries(root, journal)
    problem = _verify_renamed(root, journal, sizes)
    if problem is not None:
        _quarantine_new(root, journal, quarantine)
        journal.path.unlink()
        raise StoreError(
            f"{root}/{table}: compaction rolled back, nothing changed: {problem}",
            hint=f"run `poutine-label store check --deep --store {root}`; the new parts are in {quarantine.used}",
        )
    _step("verified")
    _commit(root, journal)
    return len(new)


def compact_tables(
    root: Path, store_id: str | None, target_rows: int, quarantine: Quarantine, report: CompactReport
) -> None:
    """Compact every table of a store whose pending journals were recovered (lock held)."""
    refuse_unsound(root, store_id)
    report.removed_temporaries = len(remove_temporaries(root))
    for table in TABLES:
        old = part_listing(root, table, store_id, known_run_ids(root)).parts
        rows = sum(part_rows(p) for p in old)
        if len(old) <= 1:
            report.tables[table] = {"parts_before": len(old), "parts_after": len(old), "rows": rows}
            continue
        try:
            after = compact_table(root, table, old, store_id, target_rows, quarantine)
        except OSError as exc:
            if is_disk_full(exc):  # raised outside guarded_write (an fsync of the folder, say)
                raise StoreError(f"{root}/{table}: disk full while compacting ({exc.strerror})") from exc
            raise
        report.tables[table] = {"parts_before": len(old), "parts_after": after, "rows": rows}
