"""The data behind ``inspect show``, ``inspect sample`` and ``inspect flags``, as plain dicts.

Everything reads the store's views (``poutine_label.store``); the CLI only formats. By default the
current caption of each frame is used (``current_captions``); ``all_attempts`` includes captions
a re-label replaced.

``inspect sample`` and ``inspect flags`` read in record batches (:func:`iter_samples`,
:func:`iter_flags`): one page, or every row streamed, in memory that does not grow with the store.
The ``ORDER BY ... LIMIT`` of a page is DuckDB's top-N (it keeps N rows, not the store).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from poutine_label.audit.rules import RULES
from poutine_label.errors import ConfigError
from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, SPEED_LABELS
from poutine_label.store import (
    SOURCE_PREFIX,
    CaptionStore,
    arrow_batches,
    cap_memory,
    fetch_row,
    view_sql,
    views,
)

GALLERIES = ("mixed", "flagged", "sample")  # the frames inspect report shows (audit/report.py)
PAGE_ROWS = 50  # what a person reads at once: inspect flags and sample show one page by default
BATCH_ROWS = 1024

CAPTION_FIELDS = (
    "caption_id",
    "base_caption_id",
    "redo",
    "frame_key",
    "dataset",
    "split",
    "category",
    "intent",
    "speed_mps",
    "accel_mps2",
    "past",
    "future",
    "front_camera",
    "images",
    "calibrations_json",
    "yes_classes",
    "explanation",
    "speed",
    "command",
    "model",
    "model_revision",
    "engine",
    "prompt_variant",
    "prompt_hash",
    "sampling_json",
    "run_id",
    "created_at",
    "attempts",
)


def checks_of(
    con: Any, caption_ids: list[str], source: str = "SELECT * FROM checks"
) -> dict[str, list[dict[str, Any]]]:
    """The latest audit's checks of each caption id, in rule order (``source``: the view, or a query
    that stands for it)."""
    if not caption_ids:
        return {}
    rows = con.execute(
        "SELECT caption_id, rule, status, severity, detail, evidence_json, audit_id, rules_hash "
        f"FROM ({source}) WHERE list_contains(?, caption_id)",
        [caption_ids],
    ).fetchall()
    out: dict[str, list[dict[str, Any]]] = {}
    for cid, rule, status, severity, detail, evidence, audit_id, rules_hash in rows:
        out.setdefault(cid, []).append(
            {
                "rule": rule,
                "status": status,
                "severity": severity,
                "detail": detail,
                "evidence": json.loads(evidence) if evidence else {},
                "audit_id": audit_id,
                "rules_hash": rules_hash,
            }
        )
    order = {rule: i for i, rule in enumerate(RULES)}
    for checks in out.values():
        checks.sort(key=lambda c: order.get(c["rule"], len(order)))
    return out


def _records(con: Any, sql: str, params: list[Any]) -> list[dict[str, Any]]:
    cursor = con.execute(sql, params)
    names = [d[0] for d in cursor.description]
    return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]


OTHER_SOURCES = {table: f"{SOURCE_PREFIX}{table}" for table in ("failures", "reviews")}  # unused by show


def show_frame(store: CaptionStore, key: str) -> dict[str, Any]:
    """One frame (by frame key or caption id): its inputs, every caption with its checks.

    The captions, current captions, checks and frame status are views that partition their rows
    within a frame (a caption id, a frame key, a caption and its re-labels): the views' own SQL
    (``store.view_sql``) over the frame's rows answers as the views do over the whole store,
    without ranking all of it (``tests/test_store_views.py`` compares them). Failures come from
    their view: a caption of any frame answers a failure."""
    con = cap_memory(store.connect())
    if key.startswith("b2:"):
        found = con.execute("SELECT frame_key FROM captions WHERE caption_id = ?", [key]).fetchone()
        if found is None:
            raise ConfigError(f"no caption with id {key!r}", hint="see `poutine-label inspect sample`")
        frame_key = found[0]
    else:
        frame_key = key
    for table in ("captions", "frames"):
        con.execute(
            f"CREATE TEMP TABLE frame_{table} AS SELECT * FROM {SOURCE_PREFIX}{table} WHERE frame_key = ?",
            [frame_key],
        )
    con.execute(
        f"CREATE TEMP TABLE frame_checks AS SELECT * FROM {SOURCE_PREFIX}checks "
        "WHERE caption_id IN (SELECT caption_id FROM frame_captions)"
    )
    frame = view_sql({table: f"frame_{table}" for table in ("captions", "frames", "checks")} | OTHER_SOURCES)
    fields = ", ".join(CAPTION_FIELDS)
    captions = _records(
        con,
        f"WITH cur AS ({frame['current_captions']}) "
        f"SELECT {fields}, caption_id IN (SELECT caption_id FROM cur) AS current "
        f"FROM ({frame['_captions']}) ORDER BY model, coalesce(redo, 0), created_at",
        [],
    )
    if not captions:
        status = con.execute(
            f"SELECT status, reason FROM ({frame['frames']}) WHERE frame_key = ?", [frame_key]
        )
        found_status = status.fetchone()
        hint = (
            f"the frame was {found_status[0]} ({found_status[1]})"
            if found_status
            else "check the key: dataset/split/scenario/frame"
        )
        raise ConfigError(f"no caption of frame {frame_key!r}", hint=hint)
    checks = checks_of(con, [c["caption_id"] for c in captions], frame["checks"])
    failures = _records(  # the view: a failure is answered by a caption of any frame
        con,
        "SELECT caption_id, reason, detail, attempts, created_at FROM failures WHERE frame_key = ?",
        [frame_key],
    )
    for caption in captions:
        caption["redo"] = caption["redo"] or 0
        caption["base_caption_id"] = caption["base_caption_id"] or caption["caption_id"]
        caption["checks"] = checks.get(caption["caption_id"], [])
        caption["flags"] = [c["rule"] for c in caption["checks"] if c["status"] == "flag"]
    return {"frame_key": frame_key, "captions": captions, "failures": failures}


@dataclass(frozen=True)
class Filters:
    """What ``inspect sample`` (and the report's gallery) may filter on."""

    dataset: str | None = None
    split: str | None = None
    category: str | None = None
    speed: str | None = None
    command: str | None = None
    yes: str | None = None  # a class marked "yes"
    rule: str | None = None  # flagged by this rule
    flagged: bool | None = None  # True: with a flag, False: without
    all_attempts: bool = False

    def where(self) -> tuple[str, list[Any]]:
        clauses, params = [], []
        for column in ("dataset", "split", "category", "speed", "command"):
            value = getattr(self, column)
            if value is not None:
                clauses.append(f"c.{column} = ?")
                params.append(value)
        if self.speed is not None and self.speed not in SPEED_LABELS:
            raise ConfigError(f"unknown speed label {self.speed!r}", hint=f"one of {', '.join(SPEED_LABELS)}")
        if self.command is not None and self.command not in COMMAND_LABELS:
            raise ConfigError(
                f"unknown command label {self.command!r}", hint=f"one of {', '.join(COMMAND_LABELS)}"
            )
        if self.yes is not None:
            if self.yes not in CRITICAL_OBJECT_CLASSES:
                raise ConfigError(
                    f"unknown class {self.yes!r}", hint=f"one of {', '.join(CRITICAL_OBJECT_CLASSES)}"
                )
            clauses.append(f"c.critical_{self.yes}")
        if self.rule is not None:
            if self.rule not in RULES:
                raise ConfigError(f"unknown rule {self.rule!r}", hint=f"one of {', '.join(RULES)}")
            clauses.append("c.caption_id IN (SELECT caption_id FROM flags WHERE rule = ?)")
            params.append(self.rule)
        if self.flagged is True:
            clauses.append("c.caption_id IN (SELECT caption_id FROM flags)")
        elif self.flagged is False:
            clauses.append("c.caption_id NOT IN (SELECT caption_id FROM flags)")
        return " AND ".join(clauses) or "true", params

    @property
    def view(self) -> str:
        return "captions" if self.all_attempts else "current_captions"


def _batches(con: Any, sql: str, params: list[Any]) -> Iterator[list[dict[str, Any]]]:
    for batch in arrow_batches(con, sql, params, BATCH_ROWS):
        if batch.num_rows:
            yield batch.to_pylist()


def _page(limit: int | None, offset: int) -> tuple[str, list[Any]]:
    """``LIMIT ? OFFSET ?`` (no limit: every row from ``offset``)."""
    return (" LIMIT ?" if limit is not None else "") + " OFFSET ?", [
        *([limit] if limit is not None else []),
        offset,
    ]


def _sample_sql(filters: Filters, seed: int | None) -> tuple[str, list[Any]]:
    where, params = filters.where()
    order = "c.frame_key, c.caption_id" if seed is None else "md5(c.caption_id || ?::VARCHAR), c.caption_id"
    sql = f"SELECT {', '.join('c.' + f for f in CAPTION_FIELDS)} FROM {filters.view} c WHERE {where} ORDER BY {order}"
    return sql, [*params, *([] if seed is None else [seed])]


def count_samples(store: CaptionStore, filters: Filters | None = None) -> int:
    """How many captions match the filters (the total a page of ``inspect sample`` is out of)."""
    filters = filters or Filters()
    where, params = filters.where()
    con = cap_memory(store.connect())
    return int(fetch_row(con, f"SELECT count(*) FROM {filters.view} c WHERE {where}", params)[0])


def iter_samples(
    store: CaptionStore,
    *,
    limit: int | None,
    offset: int = 0,
    seed: int | None = 0,
    filters: Filters | None = None,
) -> Iterator[dict[str, Any]]:
    """Captions matching the filters, in a seeded random order (``seed=None``: by frame key), from
    ``offset`` on, at most ``limit`` (None: all), with their checks: read a batch at a time."""
    con, checks_con = cap_memory(store.connect()), store.connect()  # one streams the rows, one reads checks
    sql, params = _sample_sql(filters or Filters(), seed)
    page, page_params = _page(limit, offset)
    for rows in _batches(con, sql + page, [*params, *page_params]):
        checks = checks_of(checks_con, [r["caption_id"] for r in rows])
        for row in rows:
            row["redo"] = row["redo"] or 0
            row["checks"] = checks.get(row["caption_id"], [])
            row["flags"] = [c["rule"] for c in row["checks"] if c["status"] == "flag"]
            yield row


def sample_captions(
    store: CaptionStore, n: int = 10, *, seed: int | None = 0, filters: Filters | None = None
) -> list[dict[str, Any]]:
    """``n`` captions matching the filters: a seeded random draw (``seed=None``: by frame key)."""
    return list(iter_samples(store, limit=n, seed=seed, filters=filters))


@dataclass(frozen=True)
class FlagQuery:
    """Which flags ``inspect flags`` lists: of the current captions (every attempt with
    ``all_attempts``), of one rule, of one severity."""

    rule: str | None = None
    severity: str | None = None
    all_attempts: bool = False

    def where(self) -> tuple[str, list[Any]]:
        view = "captions" if self.all_attempts else "current_captions"
        clauses, params = [f"f.caption_id IN (SELECT caption_id FROM {view})"], []
        if self.rule is not None:
            clauses.append("f.rule = ?")
            params.append(self.rule)
        if self.severity is not None:
            clauses.append("f.severity = ?")
            params.append(self.severity)
        return " AND ".join(clauses), params


def flag_counts(store: CaptionStore, query: FlagQuery, con: Any = None) -> dict[str, int]:
    """Flags per rule (one grouped query; ``con``: a connection of ``store`` to reuse)."""
    where, params = query.where()
    rows = (con or cap_memory(store.connect())).execute(
        f"SELECT f.rule, count(*) FROM flags f WHERE {where} GROUP BY 1 ORDER BY 1", params
    )
    return {rule: int(n) for rule, n in rows.fetchall()}


def iter_flags(
    store: CaptionStore, query: FlagQuery, *, limit: int | None, offset: int = 0, con: Any = None
) -> Iterator[dict[str, Any]]:
    """The flags, by rule, frame and caption, from ``offset`` on, at most ``limit`` (None: all).

    A page (``limit``) is chosen from the flags' keys alone (DuckDB's top-N), then read for its
    captions only; every row streams from one query."""
    where, params = query.where()
    con = con or cap_memory(store.connect())
    if limit is not None:
        yield from _flag_page(con, where, params, limit, offset)
        return
    page, page_params = _page(limit, offset)
    order = _FLAG_ORDER
    sql = (
        "WITH page AS MATERIALIZED (SELECT f.rule, f.severity, f.frame_key, f.caption_id, f.detail, f.audit_id "
        f"FROM flags f WHERE {where} ORDER BY {order}{page}) "
        "SELECT p.rule, p.severity, p.frame_key, p.caption_id, p.detail, c.speed, c.command, p.audit_id "
        "FROM page p JOIN (SELECT caption_id, speed, command FROM captions "
        "WHERE caption_id IN (SELECT caption_id FROM page)) c USING (caption_id) "
        f"ORDER BY {', '.join('p.' + c for c in order.split(', '))}"
    )
    for rows in _batches(con, sql, [*params, *page_params]):
        yield from rows


_FLAG_ORDER = "rule, frame_key, caption_id"


def _flag_page(con: Any, where: str, params: list[Any], limit: int, offset: int) -> Iterator[dict[str, Any]]:
    """One page of flags: the page's keys first (a top-N over three narrow columns: with the
    details, the scan behind it did not fit in DuckDB's cap at 2.4 M captions), then the details
    of those captions only, through the views' own SQL over their rows."""
    keys = con.execute(
        f"SELECT f.rule, f.frame_key, f.caption_id FROM flags f WHERE {where} ORDER BY {_FLAG_ORDER} LIMIT ? OFFSET ?",
        [*params, limit, offset],
    ).fetchall()
    if not keys:
        return
    ids = sorted({caption_id for _, _, caption_id in keys})
    mine = "(SELECT * FROM {table} WHERE list_contains($ids, caption_id))"
    checks = views.latest_audit(mine.format(table=f"{SOURCE_PREFIX}checks"))
    captions = views.first_captions(mine.format(table=f"{SOURCE_PREFIX}captions"))
    rows = con.execute(
        f"SELECT k.rule, k.severity, k.frame_key, k.caption_id, k.detail, c.speed, c.command, k.audit_id "
        f"FROM ({checks}) k JOIN ({captions}) c USING (caption_id) WHERE k.status = 'flag' "
        "ORDER BY k.rule, k.frame_key, k.caption_id",
        {"ids": ids},
    )
    names = [d[0] for d in rows.description]
    found: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows.fetchall():
        record = dict(zip(names, row, strict=True))
        found.setdefault((record["rule"], record["caption_id"]), []).append(record)
    for rule, _, caption_id in keys:  # a rule that flagged a caption twice in one audit: both rows
        yield found[(rule, caption_id)].pop(0)


def list_flags(
    store: CaptionStore,
    *,
    rule: str | None = None,
    severity: str | None = None,
    limit: int | None = None,
    offset: int = 0,
    all_attempts: bool = False,
) -> dict[str, Any]:
    """Flags of the current captions (every attempt with ``all_attempts``), grouped by rule."""
    query = FlagQuery(rule, severity, all_attempts)
    return {
        "counts": flag_counts(store, query),
        "flags": list(iter_flags(store, query, limit=limit, offset=offset)),
    }
