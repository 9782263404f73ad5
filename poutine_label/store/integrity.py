"""Is every file of a store what it claims to be? Parts, run records and leftover temporaries.

A part is *good* when its footer is readable and every column it has is a column of its table with
exactly the table's type (:data:`poutine_label.store.tables.SCHEMAS`). A part may lack columns
added after it was written: the readers add them as NULLs. An extra column, another type, a
0-byte or truncated file makes the part *bad*. Only footers are read, and the verdict (with the
footer's row count, :func:`part_rows`) is cached per path, size and modification time, so
validating on every ``connect`` costs one ``stat`` per part once a process has seen it.

Every reader of the store (:class:`poutine_label.store.CaptionStore`) refuses a bad part with a
:class:`StoreError` naming it: a bad part is never mixed into a view, nor silently skipped.
``store check --deep`` also reads every data page (a part corrupted behind a valid footer; readers
meeting one fail with a store error, exit 3). ``poutine-label store check --repair`` moves bad parts and broken run records to
``STORE/quarantine/<time>/`` (the same relative path; nothing is deleted).

A part is *left out* of the views (reported by ``store check``, quarantined by ``--repair``, and
counted in :attr:`Listing.left_out` so that a reader can say so) when it is *foreign*: stamped with
another store's id (``layout.STORE_ID_KEY``), or, written before stamps existed, holding rows of a
run that has no record here; when it is reached through a symbolic link (``layout.linked_entry``);
or while a pending compaction replaces it (``journal.hidden_parts``).

A run record (``runs/<run_id>.json``) is broken when it is not a JSON object or the strict model of
``records.py`` refuses it; a record reached through a symbolic link is left out unread.

Temporaries (``*.tmp``) are files a writer renames into place once complete; one left behind is
garbage from a killed writer. A writer rewrites its temporary from start to end within seconds,
so one untouched for :data:`STALE_TMP_S` belongs to no live writer: ``store check`` reports those
as not ok, ``store check --repair`` quarantines them and the next ``run`` (and ``store compact``)
deletes them. A compaction's own temporaries are ``compaction.recover``'s.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from poutine_label.errors import StoreError
from poutine_label.store.journal import hidden_parts
from poutine_label.store.layout import (
    QUARANTINE,
    STORE_ID_KEY,
    TABLES,
    TMP_SUFFIX,
    linked_entry,
    part_files,
    run_record_files,
)
from poutine_label.store.records import run_record_error

STALE_TMP_S = 600.0
REPAIR_HINT = "run `poutine-label store check --repair --store {root}` to quarantine it"

_verdicts: dict[tuple[str, int, int, str], str | None] = {}
_rows: dict[tuple[str, int, int], int] = {}  # a good footer's row count, keyed like _verdicts
_stamps: dict[tuple[str, int, int], str | None] = {}  # a good footer's store id
_run_ids: dict[tuple[str, int, int], frozenset[str]] = {}  # an unstamped part's run ids
_layouts: dict[tuple[str, int, int], tuple[tuple[str, str], ...]] = {}  # a good footer's (column, type)s


@dataclass(frozen=True)
class BadPart:
    table: str
    path: Path
    kind: str  # unreadable | schema
    reason: str


def _same_type(have: pa.DataType, want: pa.DataType) -> bool:
    """Type equality that ignores the names of list items (``item`` or ``element``)."""
    if pa.types.is_fixed_size_list(want):
        return (
            pa.types.is_fixed_size_list(have)
            and have.list_size == want.list_size
            and _same_type(have.value_type, want.value_type)
        )
    if pa.types.is_list(want):
        return pa.types.is_list(have) and _same_type(have.value_type, want.value_type)
    if pa.types.is_struct(want):
        if not pa.types.is_struct(have) or have.num_fields != want.num_fields:
            return False
        return all(h.name == w.name and _same_type(h.type, w.type) for h, w in zip(have, want, strict=True))
    return have.equals(want)


def schema_problem(schema: pa.Schema, expected: pa.Schema) -> str | None:
    """What differs between a part's schema and its table's (None when acceptable)."""
    problems = []
    for field in schema:
        idx = expected.get_field_index(field.name)
        if idx < 0:
            problems.append(f"extra column {field.name!r}")
        elif not _same_type(field.type, expected.field(idx).type):
            problems.append(f"column {field.name!r} is {field.type}, expected {expected.field(idx).type}")
    return "; ".join(problems) or None


def part_problem(path: Path, table: str) -> BadPart | None:
    """Why a part is bad, or None: an unreadable footer, an extra column or another type."""
    from poutine_label.store.tables import SCHEMAS

    try:
        st = path.stat()
    except OSError as exc:
        return BadPart(table, path, "unreadable", exc.strerror or str(exc))
    stat_key = (str(path), st.st_size, st.st_mtime_ns)
    key = (*stat_key, table)
    if key not in _verdicts:
        _verdicts[key] = _judge(path, stat_key, SCHEMAS[table])
    verdict = _verdicts[key]
    if verdict is None:
        return None
    kind, _, reason = verdict.partition(":")
    return BadPart(table, path, kind, reason)


def _judge(path: Path, stat_key: tuple[str, int, int], expected: pa.Schema) -> str | None:
    if stat_key[1] == 0:
        return "unreadable:empty file (0 bytes)"
    try:
        with pq.ParquetFile(path) as file:
            schema, rows = file.schema_arrow, file.metadata.num_rows
            stamp = (file.metadata.metadata or {}).get(STORE_ID_KEY)
            run_ids = _run_ids_from_statistics(file.metadata) if stamp is None else None
    except (OSError, pa.ArrowException) as exc:
        return f"unreadable:{' '.join(str(exc).split())}"
    problem = schema_problem(schema, expected)
    if problem is not None:
        return f"schema:{problem}"
    _rows[stat_key] = rows
    _layouts[stat_key] = _layout(schema)
    _stamps[stat_key] = stamp.decode("utf-8", "replace") if stamp is not None else None
    if run_ids is not None:
        _run_ids[stat_key] = run_ids
    return None


def _run_ids_from_statistics(metadata: pq.FileMetaData) -> frozenset[str] | None:
    """The one run id of a part whose footer statistics say every row has it (None: read the column).

    A part written by one run (all parts before compaction) is told from its footer alone.
    """
    if metadata.num_row_groups == 0:
        return frozenset()
    first = metadata.row_group(0)
    leaves = [first.column(i).path_in_schema for i in range(first.num_columns)]
    if "run_id" not in leaves:
        return frozenset()
    index = leaves.index("run_id")
    found: set[str] = set()
    for group in range(metadata.num_row_groups):
        stats = metadata.row_group(group).column(index).statistics
        if stats is None or not stats.has_min_max or stats.min != stats.max:
            return None
        found.add(stats.min.decode() if isinstance(stats.min, bytes) else str(stats.min))
    return frozenset(found) if len(found) == 1 else None


def _stat_key(path: Path) -> tuple[str, int, int]:
    st = path.stat()
    return (str(path), st.st_size, st.st_mtime_ns)


def part_stamp(path: Path) -> str | None:
    """The id of the store that wrote a good part (None: written before stamps existed)."""
    key = _stat_key(path)
    if key not in _stamps:
        stamp = (pq.read_metadata(path).metadata or {}).get(STORE_ID_KEY)
        _stamps[key] = stamp.decode("utf-8", "replace") if stamp is not None else None
    return _stamps[key]


def part_run_ids(path: Path) -> frozenset[str]:
    """The run ids a part's rows carry (an unstamped part's provenance; read once per version)."""
    key = _stat_key(path)
    if key not in _run_ids:
        file = pq.ParquetFile(path)
        if "run_id" not in file.schema_arrow.names:
            _run_ids[key] = frozenset()
        else:
            column = file.read(columns=["run_id"]).column(0).drop_null()
            _run_ids[key] = frozenset(column.unique().to_pylist())
    return _run_ids[key]


def foreign_reason(path: Path, store_id: str | None, known_runs: set[str]) -> str | None:
    """Why a good part belongs to another store, or None (it is this store's, or cannot be told)."""
    stamp = part_stamp(path)
    if stamp is not None:
        if store_id is not None and stamp != store_id:
            return f"written by another store (id {stamp[:40]})"
        return None
    strangers = sorted(part_run_ids(path) - known_runs)
    if strangers:
        return f"rows of run {strangers[0][:80]}, which has no record in this store"
    return None


def part_rows(path: Path) -> int:
    """A part's row count from its footer: the one read to validate it, when unchanged since."""
    st = path.stat()
    rows = _rows.get((str(path), st.st_size, st.st_mtime_ns))
    return pq.read_metadata(path).num_rows if rows is None else rows


def _layout(schema: pa.Schema) -> tuple[tuple[str, str], ...]:
    return tuple((field.name, str(field.type)) for field in schema)


def part_layout(path: Path) -> tuple[tuple[str, str], ...]:
    """A part's columns and their types, in order (from the footer read to validate it, when
    unchanged since): parts of one layout are read by one scan that binds on its first file."""
    key = _stat_key(path)
    layout = _layouts.get(key)
    return _layout(pq.read_schema(path)) if layout is None else layout


def data_problem(path: Path, table: str) -> BadPart | None:
    """Why a part's data pages cannot be read (``store check --deep``: reads the whole part)."""
    try:
        pq.ParquetFile(path).read()
    except (OSError, pa.ArrowException) as exc:
        return BadPart(table, path, "unreadable", " ".join(str(exc).split()))
    return None


def bad_parts(root: Path, table: str, *, deep: bool = False) -> list[BadPart]:
    """The table's bad parts: footer and schema; with ``deep``, every data page too (a part reached
    through a link is not read: :func:`linked_items`)."""
    out = []
    parts = [p for p in part_files(root, table) if linked_entry(root, p) is None]
    for path, bad in zip(parts, _judge_all(parts, table), strict=True):
        if bad is None and deep:
            bad = data_problem(path, table)
        if bad is not None:
            out.append(bad)
    return out


def is_read_error(exc: BaseException) -> bool:
    """A DuckDB error of reading a file (I/O, a file that is not what it claims, a corrupt page)."""
    import duckdb

    return isinstance(exc, duckdb.IOException | duckdb.InvalidInputException) or type(exc) is duckdb.Error


def _judge_all(paths: list[Path], table: str) -> list[BadPart | None]:
    """``part_problem`` of many parts; footers not seen yet are read by a few threads (a shared
    filesystem answers many small reads in parallel faster than one after another)."""
    if len(paths) < 32:
        return [part_problem(p, table) for p in paths]
    with ThreadPoolExecutor(max_workers=8) as pool:
        return list(pool.map(lambda p: part_problem(p, table), paths))


@dataclass(frozen=True)
class LeftOut:
    """A part (or run record) that readers leave out: ``kind`` foreign | linked | compaction."""

    path: Path
    kind: str
    reason: str


@dataclass
class Listing:
    """The parts a table's readers use, and those they leave out (with why)."""

    parts: list[Path]
    left_out: list[LeftOut]


def linked_items(root: Path, paths: list[Path]) -> list[LeftOut]:
    """The links through which ``paths`` are reached, once each (the link, not what it points to)."""
    found: dict[Path, LeftOut] = {}
    for path in paths:
        link = linked_entry(root, path)
        if link is not None and link not in found:
            target = os.path.realpath(link)
            where = "outside the store" if not Path(target).is_relative_to(root.resolve()) else "in the store"
            found[link] = LeftOut(link, "linked", f"a symbolic link to {where}")
    return list(found.values())


def part_listing(
    root: Path,
    table: str,
    store_id: str | None,
    known_runs: set[str],
    hidden: dict[Path, str] | None = None,
) -> Listing:
    """The table's parts as readers see them, or a StoreError naming the first bad one.

    ``known_runs``: the run ids with a record here; ``hidden``: the parts a pending compaction
    hides (:func:`journal.hidden_parts`, read once per call when None).
    """
    hidden = hidden_parts(root) if hidden is None else hidden
    paths = part_files(root, table)
    links = linked_items(root, paths)
    linked = {link.path for link in links}
    paths = [p for p in paths if not any(p == link or link in p.parents for link in linked)]
    for path, bad in zip(paths, _judge_all(paths, table), strict=True):
        if bad is not None:
            raise StoreError(
                f"{root}/{table}/{path.parent.name}/{path.name}: {bad.kind}: {bad.reason}",
                hint=REPAIR_HINT.format(root=root),
            )
    good: list[Path] = []
    left_out = list(links)
    for path in paths:
        if path in hidden:
            left_out.append(LeftOut(path, "compaction", hidden[path]))
        elif (why := foreign_reason(path, store_id, known_runs)) is not None:
            left_out.append(LeftOut(path, "foreign", why))
        else:
            good.append(path)
    return Listing(good, left_out)


def known_run_ids(root: Path) -> set[str]:
    """The run ids with a record file in this store (as named by their files)."""
    return {path.stem for path in run_record_files(root) if linked_entry(root, path) is None}


def _load_run_record(path: Path) -> tuple[dict[str, Any] | None, str | None]:
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        return None, f"unreadable ({exc.strerror or exc})"
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        return None, f"not JSON ({' '.join(str(exc).split())[:200]})"
    if not isinstance(record, dict):
        return None, f"not a JSON object ({type(record).__name__})"
    problem = run_record_error(record, path.stem)
    if problem is not None:
        return None, problem
    return record, None


def run_record_problem(path: Path) -> str | None:
    """Why a run record is broken (unreadable, not JSON, not a valid record), or None."""
    return _load_run_record(path)[1]


def _own_run_record_files(root: Path) -> list[Path]:
    """The run record files, without those reached through a link (:func:`linked_run_records`)."""
    return [path for path in run_record_files(root) if linked_entry(root, path) is None]


def linked_run_records(root: Path) -> list[LeftOut]:
    return linked_items(root, run_record_files(root))


def run_records(root: Path) -> Iterator[tuple[Path, dict[str, Any]]]:
    """Every run record that is sound, with its path (broken ones are left out: :func:`run_record_problem`)."""
    for path in _own_run_record_files(root):
        record, _ = _load_run_record(path)
        if record is not None:
            yield path, record


def broken_run_records(root: Path) -> list[tuple[Path, str]]:
    """Every broken run record with why (linked ones are not read: :func:`linked_run_records`)."""
    return [
        (p, problem) for p in _own_run_record_files(root) if (problem := run_record_problem(p)) is not None
    ]


def _checked_run_records(root: Path) -> list[tuple[Path, dict[str, Any]]]:
    """Every run record with its path, or a StoreError naming the first broken one."""
    records = []
    for path in _own_run_record_files(root):
        record, problem = _load_run_record(path)
        if record is None:
            raise StoreError(
                f"{root}/runs/{path.name}: broken run record: {problem}", hint=REPAIR_HINT.format(root=root)
            )
        records.append((path, record))
    return records


def read_run_records(root: Path) -> list[dict[str, Any]]:
    """Every run record, or a StoreError naming the first broken one."""
    return [record for _, record in _checked_run_records(root)]


def good_run_files(root: Path) -> list[Path]:
    """The run records, or a StoreError naming the first broken one."""
    return [path for path, _ in _checked_run_records(root)]


def temporaries(root: Path) -> list[Path]:
    """Every ``*.tmp`` file of the store, outside the quarantine (none reached through a link)."""
    return sorted(
        p
        for p in root.rglob(f"*{TMP_SUFFIX}")
        if QUARANTINE not in p.relative_to(root).parts and linked_entry(root, p) is None
    )


def is_stale(path: Path, now: float | None = None) -> bool:
    try:
        return (now or time.time()) - path.stat().st_mtime >= STALE_TMP_S
    except OSError:
        return False


def remove_temporaries(root: Path, *, stale_only: bool = True) -> list[Path]:
    """Delete leftover part and record temporaries (not a compaction's: ``maintenance.recover``)."""
    removed = []
    now = time.time()
    for path in temporaries(root):
        rel = path.relative_to(root).parts
        if len(rel) >= 2 and rel[0] in TABLES and rel[1].startswith("compact-"):
            continue
        if stale_only and not is_stale(path, now):
            continue
        try:
            os.unlink(path)
        except FileNotFoundError:  # renamed or removed meanwhile
            continue
        removed.append(path)
    return removed
