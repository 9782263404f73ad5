"""``inspect summary``: counts, failures, yes-rates, meta-behaviours and audit flag rates.

Label statistics are taken over ``current_captions`` (one caption per frame and configuration:
a re-labelled frame counts once, with its current caption), token totals over every caption
attempt (they are what the labelling cost). Flag rates are per rule over the current captions the
rule could judge (``pass`` or ``flag``; ``skip`` is left out of the denominator).
"""

from __future__ import annotations

from typing import Any

import duckdb

from poutine_label.audit.rules import RULES, RULES_HASH, SEVERITY
from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, SPEED_LABELS
from poutine_label.store import SOURCE_PREFIX, CaptionStore, cap_memory, fetch_row, views


def _read_captions(con: Any) -> bool:
    """``s_captions``: every caption once (the ``captions`` view), with the columns the summary and
    the choice of current captions need, read from the parts once; its ``current`` column tells
    the current caption of each frame (``current_captions``). Whether any frame was re-labelled."""
    critical = ", ".join(f"critical_{c}" for c in CRITICAL_OBJECT_CLASSES)
    con.execute(
        "CREATE TEMP TABLE s_captions AS SELECT caption_id, base_caption_id, redo, created_at, run_id, "
        f"filename, file_row_number, dataset, split, category, speed, command, {critical}, "
        "prompt_tokens, completion_tokens, image_tokens, attempts, true AS current FROM _captions"
    )
    relabelled = fetch_row(con, f"SELECT count(*) FROM ({views.relabelled('s_captions')})")[0] > 0
    if relabelled:  # the current caption of each re-labelled frame: current_captions' own SQL
        current = views.current_captions("s_captions", f"{SOURCE_PREFIX}checks")
        con.execute(
            f"UPDATE s_captions SET current = false WHERE hash({views.CURRENT_PARTITION}) IN "
            f"({views.relabelled('s_captions')}) AND caption_id NOT IN (SELECT caption_id FROM ({current}))"
        )
    return relabelled


def summarize(store: CaptionStore) -> dict[str, Any]:
    """The summary in a few grouped queries, each table's parts read once (``s_captions`` holds
    the captions' small columns; the temporary table spills past the memory cap: flat memory)."""
    con = cap_memory(store.connect())
    _read_captions(con)
    means = ", ".join(f"avg(critical_{c}::INT)" for c in CRITICAL_OBJECT_CLASSES)
    by_group, speed, command = [], {}, {}
    captions = 0
    yes: list[float | None] = [None for _ in CRITICAL_OBJECT_CLASSES]
    for row in con.execute(
        f"SELECT grouping(dataset, split, category, speed, command), dataset, split, coalesce(category, ''), "
        f"speed, command, count(*), {means} FROM s_captions WHERE current "
        "GROUP BY GROUPING SETS ((dataset, split, category), (speed), (command), ()) ORDER BY ALL"
    ).fetchall():
        grouping, dataset, split, category, speed_label, command_label, n = row[:7]
        if grouping == 0b00011:
            by_group.append(
                {"dataset": dataset, "split": split, "category": category or None, "captions": int(n)}
            )
        elif grouping == 0b11101:
            speed[speed_label] = int(n)
        elif grouping == 0b11110:
            command[command_label] = int(n)
        elif grouping == 0b11111:
            captions, yes = int(n), [None if v is None else float(v) for v in row[7:]]
    attempts, relabelled, *tokens = fetch_row(
        con,
        "SELECT count(*), count(*) FILTER (coalesce(redo, 0) > 0), coalesce(sum(prompt_tokens), 0), "
        "coalesce(sum(completion_tokens), 0), coalesce(sum(image_tokens), 0), coalesce(avg(attempts), 0) "
        "FROM s_captions",
    )
    reasons = con.execute(
        "SELECT grouping(reason), reason, count(*) FROM failures GROUP BY ROLLUP (reason) ORDER BY 1 DESC, 3 DESC, 2"
    ).fetchall()
    failures = int(reasons[0][2])  # the ROLLUP's total comes first
    frames = con.execute("SELECT status, count(*) FROM frames GROUP BY 1 ORDER BY 1").fetchall()
    answered = captions + failures
    yes_rate = dict(zip(CRITICAL_OBJECT_CLASSES, yes, strict=True))
    return {
        "store": str(store.root),
        "captions": captions,
        "caption_attempts": int(attempts),
        "relabelled": int(relabelled),
        "failures": failures,
        "failure_rate": (failures / answered) if answered else None,
        "by_group": by_group,
        "failure_reasons": {r: int(n) for _, r, n in reasons[1:]},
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


STATUSES = ("pass", "flag", "skip")  # a check's outcomes (audit.rules.Status)
# a check's rule as one bit: a caption's latest audit is complete when its bits under the current
# rules' hash are all set (``audit.flags.unaudited_sql`` counts its distinct rules: the same for
# the rules a hash names, and a hash aggregate instead of a distinct one)
_RULE_BIT = (
    "CASE rule " + " ".join(f"WHEN '{rule}' THEN {1 << i}" for i, rule in enumerate(RULES)) + " ELSE 0 END"
)


def audit_summary(store: CaptionStore, con: duckdb.DuckDBPyConnection, captions: int) -> dict[str, Any]:
    """Flag rates per rule and the share of current captions with at least one flag: one pass over
    the checks, grouped by caption and audit, then one row per caption joined with ``s_captions``."""
    pairs = [(rule, status) for rule in RULES for status in STATUSES]
    per_pair = ", ".join(
        f"count(*) FILTER (rule = '{r}' AND status = '{st}') AS \"{r}.{st}\"" for r, st in pairs
    )
    fields = ", ".join(f'"{r}.{st}" := "{r}.{st}"' for r, st in pairs)
    sums = ", ".join(f'sum((p.a)."{r}.{st}") FILTER (s.current)' for r, st in pairs)
    row = fetch_row(
        con,
        # the checks of each caption and audit in one pass over the rows (the latest audit of a
        # caption is then its audit of the largest key: the checks view's rule, without joining
        # rows back to it), then one row per caption joined with the captions
        "WITH pa AS (SELECT caption_id, audited_at, audit_id, bool_or(status = 'flag') AS flagged, "
        f"bit_or({_RULE_BIT}) FILTER (rules_hash = ?) AS rules, {per_pair} FROM {SOURCE_PREFIX}checks "
        "GROUP BY caption_id, audited_at, audit_id), "
        f"per AS (SELECT caption_id, arg_max(struct_pack(flagged := flagged, rules := rules, {fields}), "
        f"{views.AUDIT_KEY}) AS a FROM pa GROUP BY caption_id) "
        "SELECT count(*) FILTER (s.current), count(*) FILTER (s.current AND (p.a).flagged), "
        f"count(*) FILTER ((p.a).rules = ?), {sums} FROM per p JOIN s_captions s USING (caption_id)",
        [RULES_HASH, (1 << len(RULES)) - 1],
    )
    audited, flagged, complete = (int(v) for v in row[:3])
    counts = {pair: int(n or 0) for pair, n in zip(pairs, row[3:], strict=True)}
    attempts = int(fetch_row(con, "SELECT count(*) FROM s_captions")[0])
    stale = attempts - complete  # captions whose latest audit is missing, under other rules or incomplete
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
