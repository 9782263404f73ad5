"""The caption store: Parquet parts plus DuckDB views, and the Python API trainers import.

>>> store = CaptionStore.open("runs/captions")           # doctest: +SKIP
>>> con = store.connect()                                 # DuckDB with the views below
>>> con.sql("SELECT command, count(*) FROM captions GROUP BY 1").show()
>>> for row in store.iter_captions(dataset="wod_e2e"):   # plain dicts
...     ...

Views (each a snapshot of the parts present when ``connect`` is called; a part whose schema is not
its table's, or a broken run record, is refused with a :class:`StoreError`, see ``integrity.py``;
foreign and linked parts, and the side of a pending compaction that is not the truth, are left
out: :attr:`CaptionStore.left_out`, and a :class:`StoreWarning` for the first two):

* ``captions``: one row per caption id (a caption written twice, by two shards, say, shows once);
* ``failures``: the latest failure of each caption id that has no caption;
* ``failure_log``: every failed answer ever stored;
* ``frames``: the latest status of each frame a run saw (queued, skipped with a reason, bad input);
* ``runs``: one provenance record per run and shard;
* ``checks``: the audit rule outcomes (pass, flag, skip) of each caption's latest audit;
* ``reviews``: the latest verdict of each reviewer on each caption (``poutine-label review``);
* ``review_log``: every verdict ever stored (append-only: a second verdict adds a row);
* ``flags``: the checks of ``checks`` that flagged (``poutine_label.audit.rules``);
* ``current_captions``: the current caption of each frame and configuration (model, prompt,
  schema, sampling, image policy): of a caption and its re-labels (``run --redo flagged``), the
  newest without flags, else the newest.

No import of the CLI happens here: a trainer needs only this package's base install.
"""

from __future__ import annotations

import atexit
import itertools
import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from poutine_label.errors import StoreError
from poutine_label.store import views
from poutine_label.store.diskio import quarantine_stamp, write_atomic
from poutine_label.store.idset import IdSet
from poutine_label.store.integrity import (
    LeftOut,
    good_run_files,
    known_run_ids,
    part_layout,
    part_listing,
    part_rows,
    read_run_records,
    remove_temporaries,
)
from poutine_label.store.journal import hidden_parts
from poutine_label.store.layout import (
    FORMAT_FILE,
    FORMAT_NAME,
    FORMAT_VERSION,
    LOCKS,
    RUNS,
    TABLES,
    TMP_SUFFIX,
    part_files,
    run_path,
)
from poutine_label.store.meta import (
    FormatFileError,
    ensure_store_id,
    meta_gate,
    new_meta,
    only_the_gate,
    read_meta,
    rebuild_meta,
    write_meta,
)
from poutine_label.store.migrations import migrate
from poutine_label.store.tables import REASON_ENGINE, SCHEMAS
from poutine_label.store.writer import StoreWriter

__all__ = ["VIEWS", "CaptionStore", "IdSet", "StoreWarning", "StoreWriter", "view_columns"]


class StoreWarning(UserWarning):
    """Parts a reader left out of the views (foreign or linked parts): ``store check`` lists them."""


# ``connect``'s view of a table's every row, with the columns that name each (``views.ROW_NAME``)
SOURCE_PREFIX = "_rows_"


def view_sql(src: dict[str, str]) -> dict[str, str]:
    """Each view's SQL over its table's source (``views.latest``: one row per id without a window
    over every row), in the order they are created."""
    captions, failures, frames, checks, reviews = (
        src[t] for t in ("captions", "failures", "frames", "checks", "reviews")
    )
    no_row_name = "* EXCLUDE (filename, file_row_number)"
    # a failure whose caption was stored later is answered: the filter is on the partition, so it
    # may follow the dedupe; the captions it reads are only those with a failure (a small hash table)
    answered = f"SELECT caption_id FROM {captions} WHERE caption_id IN (SELECT caption_id FROM {failures})"
    return {
        "_captions": views.first_captions(captions),
        "captions": f"SELECT {no_row_name} FROM _captions",
        "failure_log": f"SELECT {no_row_name} FROM {failures}",
        "failures": (
            f"SELECT * FROM ({views.latest(failures, 'caption_id', 'created_at DESC, run_id DESC')}) "
            f"WHERE caption_id NOT IN ({answered})"
        ),
        "frames": views.latest(frames, "coalesce(frame_key, source)", "created_at DESC, run_id DESC"),
        "checks": views.latest_audit(checks),
        "review_log": f"SELECT {no_row_name} FROM {reviews}",
        "reviews": views.latest(reviews, "caption_id, reviewer", "reviewed_at DESC, review_id DESC"),
        "flags": "SELECT * FROM checks WHERE status = 'flag' AND caption_id IS NOT NULL",  # flags of captions: IN (flags) is never NULL
        "current_captions": views.current_captions(captions, checks),
    }


# The views ``connect`` creates, the ones users query (``inspect sql``); the tables it registers
# to stand for a table without parts (``_empty_*``, ``_columns_*``) are internal.
VIEWS: tuple[str, ...] = tuple(
    sorted((*(v for v in view_sql({t: t for t in TABLES}) if v[0] != "_"), "runs"))
)


def view_columns(con: duckdb.DuckDBPyConnection, view: str) -> list[str]:
    """The column names of a view (or table) of ``con``, in order."""
    return [row[0] for row in con.execute(f'DESCRIBE "{view}"').fetchall()]


def arrow_batches(con: duckdb.DuckDBPyConnection, sql: str, params: list[Any], batch_size: int) -> Any:
    """Arrow record batches of a query (``to_arrow_reader`` in DuckDB 2, ``fetch_arrow_reader`` in 1.x)."""
    rel = con.sql(sql, params=params)
    to_reader = getattr(rel, "to_arrow_reader", None) or rel.fetch_arrow_reader
    return to_reader(batch_size)


# the rows of one record batch when a run reads the ids it has done (``CaptionStore.done_ids``)
ID_BATCH_ROWS = 65_536


# a failure that counts as done: the answer failed the policy (an engine error asked nothing)
def _final_failure() -> pc.Expression:
    # built when a run reads its done ids: pyarrow imports pandas to build it (0.3 s of start-up)
    return (pc.field("reason") != REASON_ENGINE) | pc.field("reason").is_null()


# what a reader's DuckDB holds before it spills (flat memory at any store size); a DuckDB size
READ_MEMORY_LIMIT = os.environ.get("POUTINE_LABEL_DUCKDB_MEMORY", "512MB")
_SPILL_DIR: list[Path] = []


def _spill_dir() -> Path:
    """This process's folder for DuckDB's spilled data (DuckDB removes its files; the folder goes at exit)."""
    if not _SPILL_DIR:
        folder = Path(tempfile.mkdtemp(prefix="poutine-label-duckdb-"))
        atexit.register(shutil.rmtree, folder, ignore_errors=True)
        _SPILL_DIR.append(folder)
    return _SPILL_DIR[0]


def cap_memory(con: duckdb.DuckDBPyConnection, limit: str = READ_MEMORY_LIMIT) -> duckdb.DuckDBPyConnection:
    """Cap what ``con``'s queries hold in memory: sorts, windows, joins and temporary tables past
    ``limit`` spill to a temporary folder of this process (never the working directory)."""
    con.execute(f"SET memory_limit = '{limit}'")
    con.execute("SET temp_directory = ?", [str(_spill_dir())])
    return con


def fetch_row(con: duckdb.DuckDBPyConnection, sql: str, params: list[Any] | None = None) -> tuple[Any, ...]:
    """The first row of a query that always returns one (an aggregate: ``SELECT count(*) ...``)."""
    row = con.execute(sql, params or []).fetchone()
    if row is None:
        raise StoreError(f"the query returned no row: {sql}")
    return row


def _sql_list(paths: list[Path]) -> str:
    return "[" + ", ".join("'" + str(p).replace("'", "''") + "'" for p in paths) + "]"


def _parts_source(files: list[Path]) -> str:
    """The rows of ``files`` with the columns that name each row (``views.ROW_NAME``): one scan per
    column layout, so a scan binds on its first file's footer (``union_by_name`` reads every footer
    at each reference, and a view names its table's parts several times), ``UNION ALL BY NAME``
    over the layouts when old and new parts differ (a column a part lacks is NULL there)."""
    groups: dict[tuple[tuple[str, str], ...], list[Path]] = {}
    for path in files:
        groups.setdefault(part_layout(path), []).append(path)
    scans = [views.parquet_source(_sql_list(paths)) for paths in groups.values()]
    if len(scans) == 1:
        return scans[0]
    return "(" + " UNION ALL BY NAME ".join(f"SELECT * FROM {scan}" for scan in scans) + ")"


def _with_missing_columns(con: duckdb.DuckDBPyConnection, src: str, table: str) -> str:
    """Parts written before a column existed lack it: the source gets it as typed NULLs."""
    have = {row[0] for row in con.execute(f"DESCRIBE SELECT * FROM {src}").fetchall()}
    missing = [name for name in SCHEMAS[table].names if name not in have]
    if not missing:
        return src
    empty = f"_columns_{table}"
    con.register(empty, SCHEMAS[table].empty_table())
    types = {row[0]: row[1] for row in con.execute(f"DESCRIBE {empty}").fetchall()}
    extra = ", ".join(f'NULL::{types[name]} AS "{name}"' for name in missing)
    return f"(SELECT *, {extra} FROM {src})"


def _empty_source(con: duckdb.DuckDBPyConnection, table: str) -> str:
    """A table without parts: its columns, and the two that name a row in a part (none here)."""
    name = f"_empty_{table}"
    schema = (
        SCHEMAS[table]
        .append(pa.field("filename", pa.string()))
        .append(pa.field("file_row_number", pa.int64()))
    )
    con.register(name, schema.empty_table())
    return name


def _not_a_store(root: Path) -> StoreError:
    return StoreError(
        f"{root} holds files but no {FORMAT_FILE}: not a caption store",
        hint=f"choose an empty or new folder; if it was a store whose {FORMAT_FILE} was deleted, "
        f"run `poutine-label store init --adopt --store {root}`",
    )


def _being_created(entry: Path) -> bool:
    """``entry`` is what a store being created (by this or another process) may hold."""
    name = entry.name
    return (
        name in (LOCKS, RUNS, *TABLES)
        or name == FORMAT_FILE
        or (name.startswith(FORMAT_FILE + ".") and name.endswith(TMP_SUFFIX))
    )


class CaptionStore:
    """A store directory. Use :meth:`open` for an existing store and :meth:`create` for a new one."""

    def __init__(self, root: Path, meta: dict[str, Any]) -> None:
        self.root = Path(root)
        self.meta = meta
        # table -> the parts the last listing left out ({path, kind, reason}; see good_parts)
        self.left_out: dict[str, list[dict[str, str]]] = {}

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, root: str | os.PathLike[str], *, create: bool = False) -> CaptionStore:
        root = Path(root)
        meta_path = root / FORMAT_FILE
        if not meta_path.is_file():
            if create:
                return cls.create(root)
            if root.is_dir() and any(root.iterdir()):
                raise _not_a_store(root)
            raise StoreError(
                f"no caption store at {root}", hint="check --store, or run `poutine-label run` to create one"
            )
        meta = read_meta(root)
        if meta.get("format") != FORMAT_NAME:
            raise StoreError(
                f"{meta_path}: not a poutine-label caption store (format={str(meta.get('format'))[:80]!r})"
            )
        version = meta["format_version"]
        if version > FORMAT_VERSION:
            raise StoreError(
                f"{root}: store format version {version} is newer than this poutine-label reads ({FORMAT_VERSION})",
                hint="upgrade poutine-label (pip install -U poutine-label)",
            )
        store = cls(root, meta)
        if version < FORMAT_VERSION:
            migrate(store, version)
        ensure_store_id(root, store.meta)
        return store

    @classmethod
    def create(cls, root: str | os.PathLike[str], *, adopt: bool = False) -> CaptionStore:
        """A new store in a missing or empty folder (a folder holding other files is refused).

        ``adopt``: write the format file into a folder that holds only a store's files (a store
        whose ``poutine-store.json`` was deleted, or is broken: it is quarantined and rebuilt,
        ``meta.rebuild_meta``); anything else in it is refused.
        """
        root = Path(root)
        meta_path = root / FORMAT_FILE
        if root.is_dir() and not adopt and any(not _being_created(entry) for entry in root.iterdir()):
            raise _not_a_store(root)  # before the gate: a folder of other files gets no locks/ folder
        root.mkdir(parents=True, exist_ok=True)
        with meta_gate(root):  # two processes creating one store at once: one store, one id
            if meta_path.is_file():
                try:
                    return cls.open(root)
                except FormatFileError:
                    if not adopt:
                        raise
                rebuild_meta(root, quarantine_stamp())
                return cls.open(root)
            if any(not only_the_gate(entry) for entry in root.iterdir()):
                if not adopt:
                    raise _not_a_store(root)
                rebuild_meta(root, quarantine_stamp())
                return cls.open(root)
            meta = new_meta()
            write_meta(root, meta)
            for table in TABLES:
                (root / table).mkdir(exist_ok=True)
            (root / RUNS).mkdir(exist_ok=True)
            return cls(root, meta)

    @property
    def store_id(self) -> str | None:
        """The store's id (``meta.py``; None for a store this process could not give one)."""
        value = self.meta.get("store_id")
        return value if isinstance(value, str) else None

    # ------------------------------------------------------------------ writing
    def writer(self, run_id: str, **kwargs: Any) -> StoreWriter:
        """A writer for one run (it holds the store lock shared: ``locks.py``); then deletes the
        temporaries a killed writer left (``integrity.py``)."""
        writer = StoreWriter(
            self.root, run_id, known_ids=self.caption_ids(), store_id=self.store_id, **kwargs
        )
        remove_temporaries(self.root)
        return writer

    def write_run(self, record: dict[str, Any]) -> Path:
        """Write a run record atomically; a full disk is a StoreError naming the store."""
        path = run_path(self.root, record["run_id"])
        text = json.dumps(record, indent=2, sort_keys=True, default=str) + "\n"
        write_atomic(
            self.root, path, text.encode("utf-8"), kept="the previous version of this run record is kept"
        )
        return path

    # ------------------------------------------------------------------ reading
    def parts(self, table: str) -> list[Path]:
        """Every part file of a table, good or bad (readers use :meth:`good_parts`)."""
        return part_files(self.root, table)

    def good_parts(
        self, table: str, *, known_runs: set[str] | None = None, hidden: dict[Path, str] | None = None
    ) -> list[Path]:
        """The table's parts readers use; a StoreError naming the first part whose schema is not the
        table's. Foreign and linked parts, and the side of a pending compaction that is not the
        truth, are left out: listed in :attr:`left_out` and warned about (:class:`StoreWarning`).
        ``known_runs`` and ``hidden`` (the run ids with a record, the parts a pending compaction
        hides) are read here when not given (``connect`` reads them once for every table)."""
        runs = known_run_ids(self.root) if known_runs is None else known_runs
        listing = part_listing(self.root, table, self.store_id, runs, hidden)
        self._note_left_out(table, listing.left_out)
        return listing.parts

    def _note_left_out(self, table: str, left_out: list[LeftOut]) -> None:
        self.left_out[table] = [
            {"path": str(item.path.relative_to(self.root)), "kind": item.kind, "reason": item.reason}
            for item in left_out
        ]
        shown = [item for item in left_out if item.kind != "compaction"]
        if shown:
            first = self.left_out[table][left_out.index(shown[0])]
            warnings.warn(
                f"{self.root}: {len(shown)} {table} part(s) left out of the views, first {first['path']}: "
                f"{first['reason']} (`poutine-label store check --repair` quarantines them)",
                StoreWarning,
                stacklevel=3,
            )

    def run_records(self) -> list[dict[str, Any]]:
        """Every ``runs/*.json`` record; a StoreError naming the first broken one."""
        return read_run_records(self.root)

    def _id_arrays(self, table: str, keep: pc.Expression | None = None) -> tuple[int, Iterator[pa.Array]]:
        """A table's rows (from the footers its listing read) and its ``caption_id`` column, one
        record batch at a time, part after part (a scan of many parts at once holds many batches);
        ``keep``: a filter on the rows. Reading them raises a StoreError naming an unreadable part."""
        files = self.good_parts(table)
        try:
            rows = sum(part_rows(path) for path in files)
        except (pa.ArrowException, OSError):
            rows = 0  # the read below names the broken part
        return rows, self._id_batches(table, files, keep)

    def _id_batches(self, table: str, files: list[Path], keep: pc.Expression | None) -> Iterator[pa.Array]:
        columns = ["caption_id"] if keep is None else ["caption_id", "reason"]
        for path in files:
            try:
                for batch in pq.ParquetFile(path).iter_batches(batch_size=ID_BATCH_ROWS, columns=columns):
                    yield batch.column(0) if keep is None else batch.filter(keep).column(0)
            except (pa.ArrowException, OSError) as exc:
                raise StoreError(
                    f"{path}: unreadable part ({' '.join(str(exc).split())})",
                    hint="run `poutine-label store check`",
                ) from exc

    def caption_ids(self) -> IdSet:
        """The ids of every stored caption, as a compact :class:`~poutine_label.store.idset.IdSet`
        (16 bytes an id, read in record batches: flat memory at any store size)."""
        rows, batches = self._id_arrays("captions")
        return IdSet.from_arrow(batches, capacity=rows)

    def failure_ids(self, *, final_only: bool = True) -> IdSet:
        """Ids with a stored failure; ``final_only`` leaves out engine errors (nothing was answered)."""
        rows, batches = self._id_arrays("failures", _final_failure() if final_only else None)
        return IdSet.from_arrow(batches, capacity=rows)

    def done_ids(self) -> IdSet:
        """Ids a re-run skips: captions, and answers that failed the policy (one :class:`IdSet`).

        A failure whose reason is an engine error (an endpoint that was down, say) is not done:
        nothing was answered, so the next run asks again.
        """
        caption_rows, captions = self._id_arrays("captions")
        failure_rows, failures = self._id_arrays("failures", _final_failure())
        return IdSet.from_arrow(itertools.chain(captions, failures), capacity=caption_rows + failure_rows)

    def connect(self) -> duckdb.DuckDBPyConnection:
        """An in-memory DuckDB connection with the store's views."""
        con = duckdb.connect(":memory:")
        # DuckDB's footer cache stays off: it keeps every part's footer (about 0.1 MB a captions
        # part), memory that grows with the store; a scan binds on one footer per layout anyway
        known_runs, hidden = known_run_ids(self.root), hidden_parts(self.root)  # once for all views
        sources = {}
        for table in TABLES:
            files = self.good_parts(table, known_runs=known_runs, hidden=hidden)
            if not files:
                source = _empty_source(con, table)
            else:
                source = _parts_source(files)
                if table == "captions":
                    source = _with_missing_columns(con, source, table)
            con.execute(f"CREATE VIEW {SOURCE_PREFIX}{table} AS SELECT * FROM {source}")
            sources[table] = f"{SOURCE_PREFIX}{table}"
        for view, sql in view_sql(sources).items():
            con.execute(f"CREATE VIEW {view} AS {sql}")
        run_files = good_run_files(self.root)
        if run_files:
            con.execute(
                f"CREATE VIEW runs AS SELECT * FROM read_json_auto({_sql_list(run_files)}, union_by_name = true)"
            )
        else:
            con.execute("CREATE VIEW runs AS SELECT NULL::VARCHAR AS run_id WHERE false")
        return con

    def iter_captions(self, batch_size: int = 1024, **equals: Any) -> Iterator[dict[str, Any]]:
        """Captions as dicts, optionally filtered by column equality (``dataset="covla"``)."""
        con = self.connect()
        for column in equals:
            if column not in SCHEMAS["captions"].names:
                raise StoreError(f"captions have no column {column!r}")
        where = " AND ".join(f'"{c}" = ?' for c in equals) or "true"
        sql = f"SELECT * FROM captions WHERE {where} ORDER BY frame_key, caption_id"
        for batch in arrow_batches(con, sql, list(equals.values()), batch_size):
            yield from batch.to_pylist()

    def count(self, view: str) -> int:
        return int(fetch_row(self.connect(), f"SELECT count(*) FROM {view}")[0])
