"""``inspect summary``: counts, failures, yes-rates, meta-behaviours and audit flag rates.

Label statistics are taken over ``current_captions`` (one caption per frame and configuration:
a re-labelled frame counts once, with its current caption), token totals over every caption
attempt (they are what the labelling cost). Flag rates are per rule over the current captions the
rule could judge (``pass`` or ``flag``; ``skip`` is left out of the denominator).
"""

from __future__ import annotations

from typing import Any

import duckdb

from poutine_label.audit.flags import UNAUDITED_PARAMS, unaudited_sql
from poutine_label.audit.rules import RULES, RULES_HASH, SEVERITY
from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, SPEED_LABELS
from poutine_label.store import CaptionStore, cap_memory, fetch_row

CURRENT_CHECKS = "SELECT * FROM s_checks WHERE caption_id IN (SELECT caption_id FROM s_current)"


def _materialize(con: Any) -> None:
    """Scan the parts once: the views re-read every Parquet part (and re-run their windows) per query."""
    critical = ", ".join(f"critical_{c}" for c in CRITICAL_OBJECT_CLASSES)
    con.execute(
        f"CREATE TEMP TABLE s_current AS SELECT caption_id, dataset, split, category, speed, command, {critical} "
        "FROM current_captions"
    )
    con.execute(
        "CREATE TEMP TABLE s_captions AS SELECT caption_id, redo, prompt_tokens, completion_tokens, image_tokens, "
        "attempts FROM captions"
    )
    con.execute("CREATE TEMP TABLE s_checks AS SELECT caption_id, rule, status, rules_hash FROM checks")


def summarize(store: CaptionStore) -> dict[str, Any]:
    con = cap_memory(store.connect())  # the temporary tables spill past the cap: flat memory
    _materialize(con)

    def scalar(sql: str, params: list[Any] | None = None) -> Any:
        return fetch_row(con, sql, params)[0]

    captions = int(scalar("SELECT count(*) FROM s_current"))
    attempts = int(scalar("SELECT count(*) FROM s_captions"))
    relabelled = int(scalar("SELECT count(*) FROM s_captions WHERE coalesce(redo, 0) > 0"))
    failures = int(scalar("SELECT count(*) FROM failures"))
    answered = captions + failures
    groups = con.execute(
        "SELECT dataset, split, coalesce(category, '') AS category, count(*) FROM s_current "
        "GROUP BY ALL ORDER BY ALL"
    ).fetchall()
    reasons = con.execute("SELECT reason, count(*) FROM failures GROUP BY 1 ORDER BY 2 DESC, 1").fetchall()
    frames = con.execute("SELECT status, count(*) FROM frames GROUP BY 1 ORDER BY 1").fetchall()
    yes_rate: dict[str, float | None]
    if captions:
        row = fetch_row(
            con,
            "SELECT "
            + ", ".join(f"avg(critical_{c}::INT)" for c in CRITICAL_OBJECT_CLASSES)
            + " FROM s_current",
        )
        yes_rate = {c: float(v) for c, v in zip(CRITICAL_OBJECT_CLASSES, row, strict=True)}
    else:
        yes_rate = {c: None for c in CRITICAL_OBJECT_CLASSES}
    speed = dict(con.execute("SELECT speed, count(*) FROM s_current GROUP BY 1").fetchall())
    command = dict(con.execute("SELECT command, count(*) FROM s_current GROUP BY 1").fetchall())
    tokens = fetch_row(
        con,
        "SELECT coalesce(sum(prompt_tokens), 0), coalesce(sum(completion_tokens), 0), "
        "coalesce(sum(image_tokens), 0), coalesce(avg(attempts), 0) FROM s_captions",
    )
    return {
        "store": str(store.root),
        "captions": captions,
        "caption_attempts": attempts,
        "relabelled": relabelled,
        "failures": failures,
        "failure_rate": (failures / answered) if answered else None,
        "by_group": [
            {"dataset": d, "split": s, "category": c or None, "captions": int(n)} for d, s, c, n in groups
        ],
        "failure_reasons": {r: int(n) for r, n in reasons},
        "frames": {s: int(n) for s, n in frames},
        "yes_rate": yes_rate,
        "speed": {label: int(speed.get(label, 0)) for label in SPEED_LABELS},
        "command": {label: int(command.get(label, 0)) for label in COMMAND_LABELS},
        "tokens": {
            "prompt": int(tokens[0]),
            "completion": int(tokens[1]),
            "image": int(tokens[2]),
            "mean_attempts": float(tokens[3]),
        },
        "audit": audit_summary(store, con, captions),
    }


def audit_summary(store: CaptionStore, con: duckdb.DuckDBPyConnection, captions: int) -> dict[str, Any]:
    """Flag rates per rule and the share of current captions with at least one flag."""
    audited = int(fetch_row(con, f"SELECT count(DISTINCT caption_id) FROM ({CURRENT_CHECKS})")[0])
    flagged = int(
        fetch_row(con, f"SELECT count(DISTINCT caption_id) FROM ({CURRENT_CHECKS}) WHERE status = 'flag'")[0]
    )
    stale = int(fetch_row(con, unaudited_sql("count(*)", "s_captions", "s_checks"), UNAUDITED_PARAMS)[0])
    counts = {
        (rule, status): int(n)
        for rule, status, n in con.execute(
            f"SELECT rule, status, count(*) FROM ({CURRENT_CHECKS}) GROUP BY 1, 2"
        ).fetchall()
    }
    rules = {}
    for rule in RULES:
        flags, passes = counts.get((rule, "flag"), 0), counts.get((rule, "pass"), 0)
        judged = flags + passes
        rules[rule] = {
            "severity": SEVERITY[rule],
            "judged": judged,
            "flagged": flags,
            "skipped": counts.get((rule, "skip"), 0),
            "flag_rate": flags / judged if judged else None,
        }
    return {
        "rules_hash": RULES_HASH,
        "audited": audited,
        "not_audited": captions - audited,
        "stale": stale,
        "flagged": flagged,
        "flagged_rate": flagged / audited if audited else None,
        "rules": rules,
    }
