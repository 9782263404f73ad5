"""``inspect sql``: ad-hoc queries on the store's views over a connection that cannot write.

Two layers, so that one mistake does not open the store to writes or the disk to reads:

1. **Statement check.** The text is split with DuckDB's own parser (``duckdb.extract_statements``);
   exactly one statement is allowed, and it must be a query. DuckDB types most queries ``SELECT``
   (also ``WITH``, ``FROM``-first queries, ``VALUES``, ``DESCRIBE``, ``SHOW``, ``SUMMARIZE``,
   ``UNPIVOT`` and a ``PIVOT ... IN (...)``), two others oddly:

   - ``EXPLAIN [ANALYZE] [(options)] X`` is ``EXPLAIN`` whatever ``X`` is (``EXPLAIN ANALYZE``
     runs it): the prefix is cut with DuckDB's tokenizer and ``X`` is checked like a statement.
   - Any statement holding a ``PIVOT`` without an ``IN`` list is ``MULTI`` (DuckDB first creates
     an enum of the pivoted values), a ``COPY (PIVOT ...) TO`` or ``CREATE TABLE AS PIVOT`` as
     well as a plain ``PIVOT``. Such a statement is a query exactly when it parses as a subquery,
     ``SELECT * FROM (X)``: a write, ``COPY`` or DDL cannot stand inside parentheses.

   ``INSERT``, ``UPDATE``, ``DELETE``, ``CREATE``, ``DROP``, ``ALTER``, ``COPY``, ``EXPORT``,
   ``ATTACH``, ``DETACH``, ``INSTALL``/``LOAD``, ``SET``/``RESET``, ``PRAGMA``, ``CALL``,
   ``CHECKPOINT`` and anything else are refused before they run. This layer is what keeps the
   store's own files unchanged: DuckDB's allow-list does not tell reading from writing.
2. **Sandbox.** The connection may open the store's part files and run records and nothing else
   (``allowed_paths`` + ``enable_external_access = false``; a part that is a link to a file
   outside the store is left off the list). DuckDB puts its temp directory on the allow-list
   too, so each query gets a fresh private folder (``tempfile.mkdtemp``, mode 0700) as its temp
   directory, removed afterwards: there is nothing in it but what the query spills itself, never
   the default ``.tmp`` of the working directory. Extensions are neither installed nor loaded
   automatically and the configuration is locked, so a statement that slipped through could
   not read another file, load code or reach the network.

A query runs under a time limit: a timer thread calls ``interrupt()`` on the connection and the
query ends with :class:`QueryTimeoutError`.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import duckdb

from poutine_label.errors import PoutineError
from poutine_label.store import VIEWS, CaptionStore, view_columns
from poutine_label.store.integrity import is_read_error
from poutine_label.store.layout import TABLES, run_record_files

_QUERY_HINT = "use SELECT (or WITH, DESCRIBE, SHOW, SUMMARIZE, PIVOT, EXPLAIN); the store is not changed"


class QueryError(PoutineError):
    """A query ``inspect sql`` refused, that failed, or that ran out of time (the CLI: ``error (SQL)``)."""


class ReadOnlyQueryError(QueryError):
    """A statement ``inspect sql`` does not run (it could write, or it is not one query), or one
    that DuckDB could not run (its message, with the views and the named views' columns)."""


class QueryTimeoutError(QueryError):
    """A query ran past its time limit and was interrupted."""


def _parse(sql: str) -> list[Any]:
    try:
        return duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise ReadOnlyQueryError(f"not valid SQL: {str(exc).strip().splitlines()[0]}") from exc


def _kind(statement: Any) -> duckdb.StatementType | None:
    try:
        return statement.type
    except ValueError:  # a statement type the Python client has no name for (UPDATE EXTENSIONS)
        return None


def check_read_only(sql: str) -> str:
    """Return the single query in ``sql``, or raise :class:`ReadOnlyQueryError` naming the problem."""
    statements = _parse(sql)
    if len(statements) != 1:
        hint = "run one SELECT at a time"
        if not statements and sql.lstrip().startswith("-") and "\n" not in sql.strip():
            hint = f"{sql.strip()!r} was taken as the query; see --help for the options"
        raise ReadOnlyQueryError(f"expected exactly one statement, got {len(statements)}", hint=hint)
    statement = statements[0]
    query = statement.query.strip().rstrip(";")
    explained = _explain_bodies(query)
    if explained is not None:
        if not any(_is_query(body) for body in explained):
            raise ReadOnlyQueryError("EXPLAIN is allowed for a query only", hint=_QUERY_HINT)
    elif not _is_query(query):
        kind = getattr(_kind(statement), "name", "unknown")
        if _kind(statement) == duckdb.StatementType.MULTI:
            kind = "MULTI (a PIVOT inside a statement that is not a query)"
        raise ReadOnlyQueryError(
            f"inspect sql runs read-only queries; a statement of type {kind} is refused", hint=_QUERY_HINT
        )
    return query


def _is_query(text: str) -> bool:
    """Whether ``text`` is exactly one statement, and a query (see the module docstring)."""
    try:
        statements = duckdb.extract_statements(text)
    except (duckdb.Error, ValueError):
        return False
    if len(statements) != 1:
        return False
    kind = _kind(statements[0])
    if kind == duckdb.StatementType.SELECT:
        return True
    if kind == duckdb.StatementType.MULTI:
        try:  # the newline keeps a trailing "-- comment" from hiding the parenthesis
            return len(duckdb.extract_statements(f"SELECT * FROM (\n{text}\n)")) == 1
        except (duckdb.Error, ValueError):
            return False
    return False


def _explain_bodies(query: str) -> list[str] | None:
    """What an ``EXPLAIN [ANALYZE] [(options)]`` prefix explains, or None without that prefix.

    Two readings when a parenthesis follows: ``EXPLAIN (SELECT 1)`` explains the parenthesised
    query, ``EXPLAIN (FORMAT json) SELECT 1`` has options; only one of them parses as a query.
    """
    found = duckdb.tokenize(query)
    ends = [start for start, _ in found[1:]] + [len(query)]
    tokens = [
        (start, query[start:end].strip())
        for (start, kind), end in zip(found, ends, strict=True)
        if kind != duckdb.token_type.comment
    ]
    if not tokens or tokens[0][1].upper() != "EXPLAIN":
        return None
    i = 1
    if i < len(tokens) and tokens[i][1].upper() in ("ANALYZE", "ANALYSE"):
        i += 1
    if i >= len(tokens):
        return [""]
    bodies = [query[tokens[i][0] :]]
    if tokens[i][1].startswith("("):
        depth = 0
        for j in range(i, len(tokens)):
            depth += tokens[j][1].count("(") - tokens[j][1].count(")")
            if depth <= 0:
                if j + 1 < len(tokens):
                    bodies.append(query[tokens[j + 1][0] :])
                break
    return bodies


def _store_files(store: CaptionStore) -> list[str]:
    """The store's part files and run records, as the views name them, if they lie in the store."""
    root = store.root.resolve()
    files = [p for table in TABLES for p in store.parts(table)]
    files += run_record_files(store.root)
    return [str(p) for p in files if p.resolve().is_relative_to(root)]


def _sandbox(store: CaptionStore, temp_dir: Path) -> duckdb.DuckDBPyConnection:
    con = store.connect()
    allowed = ", ".join("'" + f.replace("'", "''") + "'" for f in _store_files(store))
    con.execute("SET temp_directory = '" + str(temp_dir).replace("'", "''") + "'")
    con.execute(f"SET allowed_paths = [{allowed}]")
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")
    return con


@contextmanager
def sandboxed_connection(store: CaptionStore) -> Iterator[duckdb.DuckDBPyConnection]:
    """The store's views on a locked connection that can open the store's files only.

    Its temp directory is a fresh private folder, removed (with the connection closed) on exit.
    """
    store = CaptionStore(store.root.resolve(), store.meta)  # absolute paths in the views
    temp_dir = Path(tempfile.mkdtemp(prefix="poutine-sql-"))
    try:
        con = _sandbox(store, temp_dir)
        try:
            yield con
        finally:
            con.close()
    finally:
        shutil.rmtree(temp_dir, ignore_errors=True)


def run_query(
    store: CaptionStore, sql: str, *, max_rows: int | None = None, timeout: float | None = None
) -> tuple[list[str], list[tuple[Any, ...]]]:
    """Column names and rows of one read-only query on the store's views.

    ``timeout`` (seconds; None or 0: no limit) bounds the query and the fetch of its rows.
    """
    query = check_read_only(sql)
    with sandboxed_connection(store) as con:
        expired = threading.Event()

        def interrupt() -> None:
            expired.set()
            con.interrupt()

        timer = threading.Timer(timeout, interrupt) if timeout else None
        if timer is not None:
            timer.daemon = True
            timer.start()
        try:
            cursor = con.execute(query)
            columns = [d[0] for d in cursor.description or []]
            rows = cursor.fetchall() if max_rows is None else cursor.fetchmany(max_rows)
        except duckdb.Error as exc:
            if is_read_error(exc) and (type(exc) is duckdb.Error or str(store.root.resolve()) in str(exc)):
                raise  # a store file that cannot be read: the CLI reports a store error (exit 3)
            if expired.is_set():
                raise QueryTimeoutError(
                    f"query exceeded --timeout {timeout:g} s",
                    hint="narrow the query (WHERE, LIMIT) or raise --timeout (0: no limit)",
                ) from exc
            hint = views_hint(con, query)
            if isinstance(exc, duckdb.PermissionException):
                hint = "inspect sql opens the store's files only; " + hint
            raise ReadOnlyQueryError(str(exc).strip().splitlines()[0], hint=hint) from exc
        finally:
            if timer is not None:
                timer.cancel()
    return columns, rows


def _named_views(query: str) -> list[str]:
    """The store's views that ``query`` names, in the order it first names them."""
    try:
        found = duckdb.tokenize(query)
    except (duckdb.Error, ValueError):
        return []
    ends = [start for start, _ in found[1:]] + [len(query)]
    named: list[str] = []
    for (start, kind), end in zip(found, ends, strict=True):
        word = query[start:end].strip().strip('"').lower()
        if kind == duckdb.token_type.identifier and word in VIEWS and word not in named:
            named.append(word)
    return named


def views_hint(con: duckdb.DuckDBPyConnection, query: str) -> str:
    """The next step of a failed query: the store's views (the public ones only), and the columns
    of each view the query names."""
    parts = ["the views: " + ", ".join(VIEWS)]
    for view in _named_views(query):
        try:
            parts.append(f"{view} has " + ", ".join(view_columns(con, view)))
        except duckdb.Error:  # the query's own error is the one to report
            continue
    return "; ".join(parts)
