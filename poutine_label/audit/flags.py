"""Audit results in the store: the ``checks`` table, audits of stored captions, re-label numbers.

Every rule outcome of a caption (:func:`poutine_label.audit.rules.audit_caption`) is one row of
``checks/<audit_id>/part-*.parquet``, written like every other table (atomic parts). Passes and
skips are kept, not only flags, for two reasons: a flag rate needs its denominator (how many
captions the rule could judge), and "the latest audit of a caption" must exist for a caption
that had no flag. The store's views (``poutine_label.store``) expose them:

* ``checks``: the rows of each caption's latest audit;
* ``flags``: those of ``checks`` with ``status = 'flag'``;
* ``current_captions``: per frame and configuration, the newest caption without flags, else the
  newest (a re-label replaces a flagged caption only when it is better or newer).

When audits happen:

* during ``run``: each caption is audited as it is written (audit id = the run id), so
  ``inspect summary`` shows flags without an extra step;
* ``inspect audit``: audits the captions whose latest audit is not under the current rules
  (``RULES_HASH``: a store written before this version, or after the thresholds changed) or is
  incomplete (fewer rules than :data:`RULES`: checks lost to a crash or a rejected row); with
  ``--all``, every caption again;
* ``run --redo flagged`` first audits what is not audited, then re-labels the flagged frames.
"""

from __future__ import annotations

import json
import uuid
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from typing import Any

from poutine_label.audit.pool import ChecksParts, audit_batches
from poutine_label.audit.rules import AUDIT_COLUMNS, RULES, RULES_HASH, RULES_VERSION, audit_caption
from poutine_label.store import CaptionStore, arrow_batches, cap_memory


def new_audit_id() -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"audit-{stamp}-{uuid.uuid4().hex[:8]}"


def check_rows(
    caption: Mapping[str, Any], audit_id: str, audited_at: datetime | None = None
) -> list[dict[str, Any]]:
    """The ``checks`` rows of one caption row (every rule, pass, flag or skip)."""
    when = audited_at or datetime.now(UTC)
    return [
        {
            "caption_id": caption["caption_id"],
            "frame_key": caption.get("frame_key"),
            "dataset": caption.get("dataset"),
            "split": caption.get("split"),
            "audit_id": audit_id,
            "rules_version": RULES_VERSION,
            "rules_hash": RULES_HASH,
            "rule": check.rule,
            "status": check.status,
            "severity": check.severity,
            "detail": check.detail,
            "evidence_json": json.dumps(check.evidence, sort_keys=True),
            "audited_at": when,
        }
        for check in audit_caption(caption)
    ]


@dataclass
class AuditReport:
    audit_id: str
    rules_hash: str
    audited: int = 0
    flagged: int = 0
    flags: int = 0
    already_current: int = 0

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def unaudited_sql(select: str = "*", captions: str = "captions", checks: str = "checks") -> str:
    """Captions whose latest audit is missing, under other rules or incomplete (params: UNAUDITED_PARAMS)."""
    return (
        f"SELECT {select} FROM {captions} WHERE caption_id NOT IN "
        f"(SELECT caption_id FROM {checks} WHERE rules_hash = ? GROUP BY caption_id "
        "HAVING count(DISTINCT rule) >= ?)"
    )


UNAUDITED_PARAMS = [RULES_HASH, len(RULES)]


def unaudited_count(store: CaptionStore) -> int:
    con = cap_memory(store.connect())
    return int(con.execute(unaudited_sql("count(*)"), UNAUDITED_PARAMS).fetchall()[0][0])


def audit_store(
    store: CaptionStore, *, everything: bool = False, batch_size: int = 2048, workers: int = 1
) -> AuditReport:
    """Audit the store's captions not audited under the current rules (every caption with ``everything``).

    The captions stream in Arrow batches, in no particular order (a sort of the whole table would
    only cost memory: the checks are a set), through :func:`~poutine_label.audit.batch.audit_batch`
    on ``workers`` processes (:mod:`poutine_label.audit.pool`). More than one starts worker
    processes with ``spawn``, which re-imports the caller's ``__main__``: a script that asks for
    them keeps its work under ``if __name__ == "__main__":`` (the CLI does; a library caller gets
    one, this process, unless it asks).
    """
    report = AuditReport(new_audit_id(), RULES_HASH)
    con = cap_memory(store.connect())
    total = int(con.execute("SELECT count(*) FROM captions").fetchall()[0][0])
    columns = ", ".join(AUDIT_COLUMNS)
    if everything:
        sql, params = f"SELECT {columns} FROM captions", []
    else:
        sql, params = unaudited_sql(columns), UNAUDITED_PARAMS
    audited_at = datetime.now(UTC)
    with ChecksParts(store.root, report.audit_id) as parts:
        batches = arrow_batches(con, sql, params, batch_size)
        for done in audit_batches(batches, report.audit_id, audited_at, workers):
            parts.add(done.checks)
            report.audited += done.audited
            report.flags += done.flags
            report.flagged += done.flagged
    report.already_current = total - report.audited
    return report


def prepare_redo(store: CaptionStore) -> dict[str, int]:
    """For ``run --redo flagged``: first caption id -> the next re-label number, per flagged frame.

    Captions not audited under the current rules are audited first (and stored), so that the
    choice does not depend on when the store was last audited.
    """
    if unaudited_count(store):
        audit_store(store)
    return redo_numbers(store)


def redo_numbers(store: CaptionStore) -> dict[str, int]:
    """First caption id -> 1 + the highest re-label number so far, for each flagged current caption."""
    con = store.connect()
    rows = con.execute(
        """
        WITH flagged AS (
            SELECT DISTINCT coalesce(base_caption_id, caption_id) AS base FROM current_captions
            WHERE caption_id IN (SELECT caption_id FROM flags)
        )
        SELECT coalesce(base_caption_id, caption_id) AS base, max(coalesce(redo, 0)) + 1
        FROM captions WHERE coalesce(base_caption_id, caption_id) IN (SELECT base FROM flagged)
        GROUP BY 1
        """
    ).fetchall()
    return {str(base): int(n) for base, n in rows}
