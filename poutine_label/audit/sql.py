"""``inspect sql``: ad-hoc queries on the store's views over a connection that cannot write.

Two layers, so that one mistake does not open the store to writes:

1. **Statement check.** The text is split with DuckDB's own parser (``duckdb.extract_statements``);
   exactly one statement is allowed, and it must be a query: ``SELECT`` (which DuckDB also uses
   for ``WITH``, ``FROM``-first queries, ``VALUES``, ``DESCRIBE``, ``SHOW`` and ``SUMMARIZE``) or
   an ``EXPLAIN [ANALYZE]`` of one. ``INSERT``, ``UPDATE``, ``DELETE``, ``CREATE``, ``DROP``,
   ``ALTER``, ``COPY``, ``EXPORT``, ``ATTACH``, ``DETACH``, ``INSTALL``/``LOAD``, ``SET``/``RESET``,
   ``PRAGMA``, ``CALL``, ``CHECKPOINT`` and anything else are refused before they run.
2. **Sandbox.** The connection may read the store's part files and run records and nothing else
   (``allowed_paths`` + ``enable_external_access = false``), extensions are neither installed
   nor loaded automatically, and the configuration is locked, so even a statement that slipped
   through could not write a file, read another one or reach the network.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import duckdb

from poutine_label.errors import PoutineError
from poutine_label.store import CaptionStore
from poutine_label.store.integrity import is_read_error
from poutine_label.store.layout import TABLES

ALLOWED = {duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN}
_EXPLAIN = re.compile(r"^\s*EXPLAIN(\s+ANALYZE)?\s+", re.IGNORECASE)


class ReadOnlyQueryError(PoutineError):
    """A statement ``inspect sql`` does not run (it could write, or it is not one query)."""


def check_read_only(sql: str) -> str:
    """Return the single query in ``sql``, or raise :class:`ReadOnlyQueryError` naming the problem."""
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise ReadOnlyQueryError(f"not valid SQL: {str(exc).splitlines()[0]}") from exc
    if len(statements) != 1:
        raise ReadOnlyQueryError(
            f"expected exactly one statement, got {len(statements)}",
            hint="run one SELECT at a time",
        )
    statement = statements[0]
    kind = statement.type
    if kind not in ALLOWED:
        raise ReadOnlyQueryError(
            f"inspect sql runs read-only queries; a {kind.name} statement is refused",
            hint="use SELECT (or WITH, DESCRIBE, SHOW, SUMMARIZE, EXPLAIN); the store is not changed",
        )
    query = statement.query.strip().rstrip(";")
    if kind == duckdb.StatementType.EXPLAIN:
        inner = _EXPLAIN.sub("", query, count=1)
        inner_statements = duckdb.extract_statements(inner)
        if len(inner_statements) != 1 or inner_statements[0].type != duckdb.StatementType.SELECT:
            raise ReadOnlyQueryError("EXPLAIN is allowed for a SELECT only")
    return query


def _store_files(store: CaptionStore) -> list[str]:
    files = [p for table in TABLES for p in store.parts(table)]
    files += sorted((store.root / "runs").glob("*.json"))
    return [str(Path(p).resolve()) for p in files]


def read_only_connection(store: CaptionStore) -> duckdb.DuckDBPyConnection:
    """The store's views on a connection that can read the store's files only, locked."""
    store = CaptionStore(store.root.resolve(), store.meta)  # absolute paths in the views
    con = store.connect()
    allowed = ", ".join("'" + f.replace("'", "''") + "'" for f in _store_files(store))
    con.execute(f"SET allowed_paths = [{allowed}]")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


def run_query(
    store: CaptionStore, sql: str, *, max_rows: int | None = None
) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Column names and rows of one read-only query on the store's views."""
    query = check_read_only(sql)
    con = read_only_connection(store)
    try:
        cursor = con.execute(query)
    except duckdb.Error as exc:
        if is_read_error(exc) and (type(exc) is duckdb.Error or str(store.root.resolve()) in str(exc)):
            raise  # a store file that cannot be read: the CLI reports a store error (exit 3)
        raise ReadOnlyQueryError(
            str(exc).strip().splitlines()[0], hint="the views: " + ", ".join(view_names(con))
        ) from exc
    columns = [d[0] for d in cursor.description or []]
    rows = cursor.fetchall() if max_rows is None else cursor.fetchmany(max_rows)
    return columns, rows


def view_names(con: duckdb.DuckDBPyConnection) -> list[str]:
    rows = con.execute(
        "SELECT view_name FROM duckdb_views() WHERE NOT internal AND schema_name = 'main' ORDER BY 1"
    ).fetchall()
    return [r[0] for r in rows]
