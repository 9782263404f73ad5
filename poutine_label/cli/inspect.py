"""``poutine-label inspect``: audit a caption store (summary, audit, show, sample, flags, sql, report,
quality).

Wiring only: the data comes from :mod:`poutine_label.audit`. Data goes to stdout (a table, or JSON
with ``--format json``); hints go to stderr.
"""

from __future__ import annotations

import secrets
import sys
from collections.abc import Iterable
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from poutine_label.audit.queries import (
    GALLERIES,
    PAGE_ROWS,
    Filters,
    FlagQuery,
    count_samples,
    flag_counts,
    iter_flags,
    iter_samples,
    show_frame,
)
from poutine_label.audit.rules import RULES
from poutine_label.audit.sql import run_query
from poutine_label.audit.summary import summarize
from poutine_label.cli.output import (
    OutputFormat,
    emit_json,
    emit_json_line,
    json_text,
    safe_text,
    stderr,
    stdout,
    table,
)
from poutine_label.store import CaptionStore, cap_memory

app = typer.Typer(help="Audit the captions of a store.", no_args_is_help=True)

StoreOpt = Annotated[Path, typer.Option("--store", help="caption store folder")]
FormatOpt = Annotated[OutputFormat, typer.Option("--format", help="table or json")]


class ListFormat(StrEnum):
    """A listing's output: one page as a table, or every row (unless ``--limit``) as JSON or JSON Lines."""

    table = "table"
    json = "json"
    jsonl = "jsonl"


ListFormatOpt = Annotated[
    ListFormat,
    typer.Option(
        "--format", help=f"table (one page, {PAGE_ROWS} rows unless --limit), json or jsonl (every row)"
    ),
]
LimitOpt = Annotated[
    int | None,
    typer.Option(
        "--limit", min=1, help=f"at most N rows (default: {PAGE_ROWS} in a table, every row in json/jsonl)"
    ),
]
OffsetOpt = Annotated[int, typer.Option("--offset", min=0, help="skip the first N rows (the next page)")]
AllAttemptsOpt = Annotated[
    bool, typer.Option("--all-attempts", help="include captions a re-label replaced (default: current only)")
]


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:.1%}"


def _short(text: str | None, n: int = 120) -> str:
    text = " ".join((text or "").split())
    return text if len(text) <= n else text[: n - 1] + "…"


@app.command("summary")
def summary(store: StoreOpt, fmt: FormatOpt = OutputFormat.table) -> None:
    """Counts per dataset, split and category; failures; yes-rates; meta-behaviours; flag rates per rule."""
    data = summarize(CaptionStore.open(store))
    audit = data["audit"]
    if audit["stale"]:
        stderr().print(
            f"{audit['stale']} caption(s) not audited under the current rules: "
            "run `poutine-label inspect audit`",
            markup=False,
        )
    if fmt is OutputFormat.json:
        emit_json(data)
        return
    out = stdout()
    out.print(
        table(
            "store",
            ["captions", "attempts", "re-labels", "failures", "failure rate", "flagged", "flagged rate"],
            [
                [
                    data["captions"],
                    data["caption_attempts"],
                    data["relabelled"],
                    data["failures"],
                    _pct(data["failure_rate"]),
                    audit["flagged"],
                    _pct(audit["flagged_rate"]),
                ]
            ],
        )
    )
    out.print(
        table(
            "captions by group",
            ["dataset", "split", "category", "captions"],
            [[g["dataset"], g["split"], g["category"], g["captions"]] for g in data["by_group"]],
        )
    )
    if data["failure_reasons"]:
        out.print(table("failure reasons", ["reason", "count"], data["failure_reasons"].items()))
    out.print(
        table(
            "yes-rate per class", ["class", "yes-rate"], [[c, _pct(v)] for c, v in data["yes_rate"].items()]
        )
    )
    out.print(table("meta-behaviour: speed", ["speed", "count"], data["speed"].items()))
    out.print(table("meta-behaviour: command", ["command", "count"], data["command"].items()))
    out.print(
        table(
            "flag rate per rule",
            ["rule", "severity", "judged", "flagged", "skipped", "flag rate"],
            [
                [rule, r["severity"], r["judged"], r["flagged"], r["skipped"], _pct(r["flag_rate"])]
                for rule, r in audit["rules"].items()
            ],
        )
    )


@app.command("audit")
def audit(
    store: StoreOpt,
    everything: Annotated[
        bool, typer.Option("--all", help="audit every caption again, not only those not audited yet")
    ] = False,
    fmt: FormatOpt = OutputFormat.table,
    workers: Annotated[
        int | None,
        typer.Option("--workers", min=1, help="processes that run the rules (default: one per core)"),
    ] = None,
) -> None:
    """Audit the captions not audited under the current rules (a run audits what it writes)."""
    from poutine_label.audit.flags import audit_store  # the audit's rules and pool: for this command only
    from poutine_label.audit.pool import default_workers

    n = workers or default_workers()
    report = audit_store(CaptionStore.open(store), everything=everything, workers=n).to_json()
    if fmt is OutputFormat.json:
        emit_json(report)
        return
    stdout().print(table("audit", ["", "value"], report.items()))


@app.command("show")
def show(
    key: Annotated[
        str, typer.Argument(help="frame key (dataset/split/scenario/frame) or caption id (b2:...)")
    ],
    store: StoreOpt,
    fmt: FormatOpt = OutputFormat.table,
) -> None:
    """One frame: its inputs, every caption (current and replaced) with its answer and flags."""
    data = show_frame(CaptionStore.open(store), key)
    if fmt is OutputFormat.json:
        emit_json(data)
        return
    out = stdout()
    for cap in data["captions"]:
        state = "current" if cap["current"] else "replaced"
        fields: list[list[Any]] = [
            ["frame", cap["frame_key"]],
            ["dataset / split / category", f"{cap['dataset']} / {cap['split']} / {cap['category'] or ''}"],
            ["model", f"{cap['model']} ({cap['engine']}, run {cap['run_id']})"],
            ["re-label", cap["redo"]],
            ["intent", cap["intent"]],
            ["speed_mps", cap["speed_mps"]],
            ["past (x, y)", _points(cap["past"])],
            ["future (x, y)", _points(cap["future"])],
            ["images", ", ".join(f"{i['camera']}@{i['t_s']:+.1f}s {i['ref']}" for i in cap["images"] or [])],
            ["yes classes", ", ".join(cap["yes_classes"] or []) or "none"],
            ["speed / command", f"{cap['speed']} / {cap['command']}"],
            ["explanation", cap["explanation"]],
        ]
        out.print(table(f"caption {cap['caption_id']} ({state})", ["", "value"], fields))
        out.print(
            table(
                "checks",
                ["rule", "status", "severity", "detail"],
                [[c["rule"], c["status"], c["severity"], c["detail"]] for c in cap["checks"]]
                or [["-", "not audited", "", "run `poutine-label inspect audit`"]],
            )
        )
    if data["failures"]:
        out.print(
            table(
                "failures",
                ["caption id", "reason", "detail", "attempts"],
                [
                    [f["caption_id"], f["reason"], _short(f["detail"]), f["attempts"]]
                    for f in data["failures"]
                ],
            )
        )


def _points(xy: list[list[float]] | None) -> str:
    if xy is None:
        return "none"
    return " ".join(f"({x:.1f}, {y:.1f})" for x, y in xy)


@app.command("sample")
def sample(
    store: StoreOpt,
    n: Annotated[
        int | None,
        typer.Option(
            "--limit",
            "--n",
            "-n",
            min=1,
            help=f"how many captions (default: {PAGE_ROWS} in a table, all in json/jsonl)",
        ),
    ] = None,
    offset: OffsetOpt = 0,
    seed: Annotated[int | None, typer.Option("--seed", help="seed of the draw (default: a new one)")] = None,
    by_key: Annotated[bool, typer.Option("--by-key", help="the first N by frame key, not random")] = False,
    dataset: Annotated[str | None, typer.Option("--dataset", help="only this dataset")] = None,
    split: Annotated[str | None, typer.Option("--split", help="only this split")] = None,
    category: Annotated[str | None, typer.Option("--category", help="only this scenario category")] = None,
    speed: Annotated[str | None, typer.Option("--speed", help="only this speed label")] = None,
    command: Annotated[str | None, typer.Option("--command", help="only this command label")] = None,
    yes: Annotated[str | None, typer.Option("--yes", help="only captions with this class marked yes")] = None,
    rule: Annotated[str | None, typer.Option("--rule", help="only captions flagged by this rule")] = None,
    flagged: Annotated[
        bool | None, typer.Option("--flagged/--unflagged", help="only flagged (or unflagged) captions")
    ] = None,
    all_attempts: AllAttemptsOpt = False,
    fmt: ListFormatOpt = ListFormat.table,
) -> None:
    """Random (seeded) or filtered captions with their labels, flags and explanation."""
    if not by_key and seed is None:
        seed = secrets.randbelow(1_000_000)
        stderr().print(f"seed {seed} (pass --seed {seed} to draw the same sample)", markup=False)
    filters = Filters(dataset, split, category, speed, command, yes, rule, flagged, all_attempts)
    opened = CaptionStore.open(store)
    limit = PAGE_ROWS if n is None and fmt is ListFormat.table else n
    rows = iter_samples(opened, limit=limit, offset=offset, seed=None if by_key else seed, filters=filters)
    if fmt is not ListFormat.table:
        _emit_rows(fmt, {}, "captions", rows)
        return
    page = list(rows)
    total = count_samples(opened, filters)
    stdout().print(
        table(
            f"{len(page)} caption(s)",
            ["frame", "speed", "command", "yes classes", "flags", "explanation"],
            [
                [
                    r["frame_key"],
                    r["speed"],
                    r["command"],
                    ", ".join(r["yes_classes"] or []),
                    ", ".join(r["flags"]),
                    _short(r["explanation"]),
                ]
                for r in page
            ],
        )
    )
    _page_hint(len(page), offset, total, "matching caption(s)")


@app.command("flags")
def flags(
    store: StoreOpt,
    rule: Annotated[str | None, typer.Option("--rule", help=f"only this rule ({', '.join(RULES)})")] = None,
    severity: Annotated[str | None, typer.Option("--severity", help="only error or warning")] = None,
    limit: LimitOpt = None,
    offset: OffsetOpt = 0,
    all_attempts: AllAttemptsOpt = False,
    fmt: ListFormatOpt = ListFormat.table,
) -> None:
    """Flagged captions by rule, with what each rule measured (one page; --limit, --offset, --format jsonl)."""
    if rule is not None and rule not in RULES:
        raise typer.BadParameter(f"unknown rule {rule!r}; one of {', '.join(RULES)}", param_hint="--rule")
    if severity is not None and severity not in ("error", "warning"):
        raise typer.BadParameter("must be error or warning", param_hint="--severity")
    opened, query = CaptionStore.open(store), FlagQuery(rule, severity, all_attempts)
    con = cap_memory(opened.connect())  # one connection: its footers are read once
    counts = flag_counts(opened, query, con)
    if fmt is not ListFormat.table:
        rows = iter_flags(opened, query, limit=limit, offset=offset, con=con)
        _emit_rows(fmt, {"counts": counts, "total": sum(counts.values())}, "flags", rows)
        return
    page = list(iter_flags(opened, query, limit=limit or PAGE_ROWS, offset=offset, con=con))
    out = stdout()
    out.print(table("flags per rule", ["rule", "flags"], counts.items()))
    out.print(
        table(
            "flags",
            ["rule", "severity", "frame", "caption id", "detail"],
            [[f["rule"], f["severity"], f["frame_key"], f["caption_id"], f["detail"]] for f in page],
        )
    )
    _page_hint(len(page), offset, sum(counts.values()), "flag(s)")


def _page_hint(shown: int, offset: int, total: int, what: str) -> None:
    """On stderr: which rows of how many were shown, and how to see the others."""
    first = offset + 1 if shown else offset
    line = f"rows {first}-{offset + shown} of {total:,} {what}"
    if offset + shown < total:
        line += (
            f"; the next page: --offset {offset + shown}; more per page: --limit N; every row: --format jsonl"
        )
    stderr().print(line, markup=False)


def _emit_rows(fmt: ListFormat, head: dict[str, Any], key: str, rows: Iterable[dict[str, Any]]) -> None:
    """Rows as JSON Lines (one object a line), or as one JSON document (``head`` and the rows under
    ``key``; a bare list when ``head`` is empty), written as they come: constant memory."""
    if fmt is ListFormat.jsonl:
        for row in rows:
            emit_json_line(row)
        return
    if not head:
        _write_json_list(rows, "")
        sys.stdout.write("\n")
        return
    body = json_text(head, indent=2)  # "{...\n}": the rows go in before the closing brace
    sys.stdout.write(body[:-2] + f",\n  {json_text(key)}: ")
    _write_json_list(rows, "  ")
    sys.stdout.write("\n}\n")


def _write_json_list(rows: Iterable[dict[str, Any]], indent: str) -> None:
    sys.stdout.write("[")
    empty = True
    for row in rows:
        sys.stdout.write(("\n" if empty else ",\n") + f"{indent}  " + json_text(row))
        empty = False
    sys.stdout.write("]" if empty else f"\n{indent}]")


@app.command("sql", context_settings={"ignore_unknown_options": True})
def sql(
    query: Annotated[
        str,
        typer.Argument(
            help='one read-only query, e.g. "SELECT command, count(*) FROM captions GROUP BY 1"; '
            'one that starts with "--" (a comment) is taken as the query too; "-" reads it from stdin'
        ),
    ],
    store: StoreOpt,
    max_rows: Annotated[int | None, typer.Option("--max-rows", min=1, help="print at most N rows")] = None,
    timeout: Annotated[
        float, typer.Option("--timeout", min=0, help="interrupt the query after N seconds (0: no limit)")
    ] = 300.0,
    fmt: FormatOpt = OutputFormat.table,
) -> None:
    """Run one read-only SQL query on the store's views (writes, COPY, ATTACH, SET, ... are refused).

    Views: captions, current_captions, failures, failure_log, frames, runs, checks, flags.
    The query can open the store's files only.
    """
    if query == "-":
        query = sys.stdin.read()
    columns, rows = run_query(CaptionStore.open(store), query, max_rows=max_rows, timeout=timeout)
    if fmt is OutputFormat.json:
        emit_json([dict(zip(columns, row, strict=True)) for row in rows])
        return
    stdout().print(table(None, columns, rows))


@app.command("report")
def report(
    store: StoreOpt,
    out: Annotated[Path, typer.Option("--out", help="report folder (index.html is written there)")],
    gallery: Annotated[
        str,
        typer.Option("--gallery", help=f"which frames: {', '.join(GALLERIES)} (flagged first, then sampled)"),
    ] = "mixed",
    limit: Annotated[int, typer.Option("--limit", min=0, help="frames in the gallery")] = 24,
    seed: Annotated[int, typer.Option("--seed", help="seed of the sampled frames")] = 0,
    rule: Annotated[str | None, typer.Option("--rule", help="flagged frames of this rule only")] = None,
    root: Annotated[
        Path | None, typer.Option("--root", help="dataset folder, if it moved since the run")
    ] = None,
    dataset: Annotated[str | None, typer.Option("--dataset", help="reader name, if not the run's")] = None,
    fmt: FormatOpt = OutputFormat.table,
) -> None:
    """Write a self-contained HTML report: charts and a gallery with projected futures and flags."""
    if rule is not None and rule not in RULES:
        raise typer.BadParameter(f"unknown rule {rule!r}; one of {', '.join(RULES)}", param_hint="--rule")
    from poutine_label.audit.report import ReportOptions, build_report  # jinja2, figures: this command only

    options = ReportOptions(gallery=gallery, limit=limit, seed=seed, rule=rule, root=root, dataset=dataset)
    result = build_report(CaptionStore.open(store), out, options)
    for reason, count in result["missing_reasons"].items():
        stderr().print(safe_text(f"{count} image(s) shown as placeholders: {reason}"))
    if fmt is OutputFormat.json:
        emit_json(result)
        return
    rows = [[k, v] for k, v in result.items() if k != "missing_reasons"]
    stdout().print(table("report", ["", "value"], rows))


def _interval(p: dict[str, Any]) -> str:
    if p["value"] is None:
        return "-"
    return f"{p['value']:.1%} [{p['low']:.1%}, {p['high']:.1%}] ({p['k']}/{p['n']})"


@app.command("quality")
def quality_command(store: StoreOpt, fmt: FormatOpt = OutputFormat.table) -> None:
    """Measured caption quality from the reviews: accuracy per part with Wilson 95% intervals, per
    dataset and overall; precision and recall per class; audit rule precision; Cohen's kappa."""
    from poutine_label.review.quality import OVERALL, quality_of_store

    data = quality_of_store(CaptionStore.open(store))
    if not data["verdicts"]:
        stderr().print("no reviews in the store yet: run `poutine-label review --store DIR`", markup=False)
    if fmt is OutputFormat.json:
        emit_json(data)
        return
    out = stdout()
    for name, group in data["groups"].items():
        title = "overall" if name == OVERALL else f"dataset {name}"
        rows = [["whole caption", _interval(group["caption_right"])]]
        rows += [[part, _interval(p)] for part, p in group["parts"].items() if p["n"]]
        out.print(
            table(f"accuracy, {title} ({group['verdicts']} verdicts)", ["part", "accuracy [95% CI]"], rows)
        )
        classes = [
            [c, _interval(v["precision"]), _interval(v["recall"])]
            for c, v in group["classes"].items()
            if v["precision"]["n"] or v["recall"]["n"]
        ]
        if classes:
            out.print(table(f"critical objects, {title}", ["class", "precision", "recall"], classes))
    out.print(
        table(
            "audit rule precision against the reviewers",
            ["rule", "precision [95% CI]"],
            [[rule, _interval(r)] for rule, r in data["rules"].items()],
        )
    )
    if data["agreement"]:
        out.print(
            table(
                "agreement between reviewers",
                ["reviewers", "captions", "items", "Cohen's kappa"],
                [
                    [
                        " / ".join(a["reviewers"]),
                        a["captions"],
                        a["items"],
                        "-" if a["kappa"] is None else f"{a['kappa']:.3f}",
                    ]
                    for a in data["agreement"]
                ],
            )
        )
