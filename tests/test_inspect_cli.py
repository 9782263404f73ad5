"""`poutine-label inspect ...` on a demo store: every command in table and JSON form, the read-only
SQL connection, and the report without a browser (escaping, placeholders, overlays)."""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_audit_store import config

from poutine_label.audit.rules import RULES
from poutine_label.cli.main import app
from poutine_label.pipeline import RunConfig, run
from poutine_label.store import CaptionStore

EXPLANATION = (
    "A pedestrian waits at the kerb while a car ahead slows; the ego keeps its lane. "
    + "It holds a steady course and watches the pedestrian closely. " * 5
)
INSPECT = ["summary", "audit", "show", "sample", "flags", "sql", "report"]


@pytest.fixture
def store(demo_dataset, tmp_path, scripted_engine):
    store_dir = tmp_path / "store"
    run(config(demo_dataset, store_dir, engine_options={"explanation": EXPLANATION, "yes": "pedestrian"}))
    return store_dir


def invoke(runner, *args):
    result = runner.invoke(app, ["inspect", *[str(a) for a in args]])
    return result


@pytest.mark.parametrize("command", INSPECT)
def test_every_inspect_command_has_help(runner, command):
    result = invoke(runner, command, "--help")
    assert result.exit_code == 0 and "Usage" in result.output
    if command != "audit":
        assert "--format" in result.output


def test_summary_shows_counts_flags_and_rates(runner, store):
    data = json.loads(invoke(runner, "summary", "--store", store, "--format", "json").stdout)
    assert data["captions"] == 6 and data["yes_rate"]["pedestrian"] == 1.0
    assert data["by_group"] == [{"dataset": "demo", "split": "train", "category": "Demo", "captions": 6}]
    audit = data["audit"]
    assert audit["audited"] == 6 and audit["stale"] == 0
    assert audit["rules"]["unmarked_class"]["flagged"] == 6  # "car" while nearby_vehicle is "no"
    assert audit["rules"]["speed"]["flagged"] == 2 and audit["rules"]["command"]["flagged"] == 2
    table = invoke(runner, "summary", "--store", store)
    assert table.exit_code == 0
    for title in ("captions by group", "yes-rate per class", "meta-behaviour: command", "flag rate per rule"):
        assert title in table.stdout
    assert re.search(r"unmarked_class\s*│\s*error\s*│\s*6\s*│\s*6", table.stdout)


def test_show_one_frame_with_inputs_answer_and_flags(runner, store):
    key = "demo/train/demo-02-decelerate/0"
    data = json.loads(invoke(runner, "show", key, "--store", store, "--format", "json").stdout)
    assert data["frame_key"] == key and len(data["captions"]) == 1
    cap = data["captions"][0]
    assert cap["current"] and len(cap["future"]) == 20 and cap["images"]
    assert {c["rule"] for c in cap["checks"]} == set(RULES)
    assert set(cap["flags"]) == {"speed", "unmarked_class"}
    speed = next(c for c in cap["checks"] if c["rule"] == "speed")
    assert speed["evidence"]["expected"] == "decelerate"
    by_id = json.loads(invoke(runner, "show", cap["caption_id"], "--store", store, "--format", "json").stdout)
    assert by_id["frame_key"] == key
    table = invoke(runner, "show", key, "--store", store)
    assert (
        table.exit_code == 0 and "expected 'decelerate'" in table.stdout and "future (x, y)" in table.stdout
    )
    missing = invoke(runner, "show", "demo/test/demo-03-straight/0", "--store", store)
    assert missing.exit_code == 1 and "skipped" in missing.stderr


def test_sample_random_and_filtered(runner, store):
    first = json.loads(
        invoke(runner, "sample", "--store", store, "-n", 3, "--seed", 7, "--format", "json").stdout
    )
    again = json.loads(
        invoke(runner, "sample", "--store", store, "-n", 3, "--seed", 7, "--format", "json").stdout
    )
    assert [r["caption_id"] for r in first] == [r["caption_id"] for r in again] and len(first) == 3
    turns = json.loads(
        invoke(runner, "sample", "--store", store, "--rule", "command", "-n", 10, "--format", "json").stdout
    )
    assert {t["frame_key"].split("/")[2] for t in turns} == {"demo-01-left_turn"}
    clean = json.loads(
        invoke(runner, "sample", "--store", store, "--unflagged", "--by-key", "--format", "json").stdout
    )
    assert clean == []  # every caption says "car" without a vehicle class
    yes = invoke(runner, "sample", "--store", store, "--yes", "pedestrian", "-n", 2)
    assert yes.exit_code == 0 and "seed" in yes.stderr and "pedestrian" in yes.stdout
    bad = invoke(runner, "sample", "--store", store, "--yes", "unicorn")
    assert bad.exit_code == 1 and "unknown class" in bad.stderr


def test_flags_by_rule(runner, store):
    data = json.loads(invoke(runner, "flags", "--store", store, "--format", "json").stdout)
    assert data["counts"] == {"command": 2, "speed": 2, "unmarked_class": 6}
    speed = json.loads(
        invoke(runner, "flags", "--store", store, "--rule", "speed", "--format", "json").stdout
    )
    assert {f["frame_key"].split("/")[2] for f in speed["flags"]} == {"demo-02-decelerate"}
    assert all("expected 'decelerate'" in f["detail"] for f in speed["flags"])
    table = invoke(runner, "flags", "--store", store, "--severity", "error", "--limit", 3)
    assert table.exit_code == 0 and "flags per rule" in table.stdout
    assert invoke(runner, "flags", "--store", store, "--rule", "nope").exit_code == 2


def test_audit_command_reports_nothing_left_then_reaudits_everything(runner, store):
    data = json.loads(invoke(runner, "audit", "--store", store, "--format", "json").stdout)
    assert data["audited"] == 0 and data["already_current"] == 6
    data = json.loads(invoke(runner, "audit", "--store", store, "--all", "--format", "json").stdout)
    assert data["audited"] == 6 and data["flagged"] == 6
    one = json.loads(
        invoke(runner, "audit", "--store", store, "--all", "--workers", 1, "--format", "json").stdout
    )
    assert {k: one[k] for k in ("audited", "flagged", "flags")} == {
        k: data[k] for k in ("audited", "flagged", "flags")
    }
    assert invoke(runner, "audit", "--store", store, "--workers", 0).exit_code == 2


def test_sql_reads_the_views(runner, store):
    data = json.loads(
        invoke(
            runner,
            "sql",
            "SELECT rule, count(*) AS n FROM flags GROUP BY 1 ORDER BY 1",
            "--store",
            store,
            "--format",
            "json",
        ).stdout
    )
    assert data == [
        {"rule": "command", "n": 2},
        {"rule": "speed", "n": 2},
        {"rule": "unmarked_class", "n": 6},
    ]
    for query in (
        "WITH c AS (SELECT * FROM current_captions) SELECT count(*) FROM c",
        "FROM checks LIMIT 1",
        "DESCRIBE captions",
        "SHOW TABLES",
        "SUMMARIZE frames",
        "EXPLAIN SELECT * FROM captions",
        "EXPLAIN ANALYZE SELECT count(*) FROM captions",
        "EXPLAIN (FORMAT json) SELECT 1",
        "-- a comment first\nEXPLAIN ANALYZE (SELECT 1)",
        "EXPLAIN PIVOT captions ON speed USING count(*)",
        "PIVOT captions ON speed IN ('keep') USING count(*)",
        "UNPIVOT (SELECT 1 AS a, 2 AS b) ON a, b INTO NAME k VALUE v",
        "WITH p AS (PIVOT captions ON command USING count(*)) SELECT * FROM p",
        "DESCRIBE PIVOT captions ON speed USING count(*)",
        "SELECT run_id FROM runs",
    ):
        result = invoke(runner, "sql", query, "--store", store)
        assert result.exit_code == 0, (query, result.output)
    table = invoke(runner, "sql", "SELECT count(*) AS n FROM captions", "--store", store)
    assert "6" in table.stdout


def test_sql_runs_a_pivot_without_an_in_list(runner, store):
    """DuckDB types it MULTI (it makes an enum of the values first); it is a query all the same."""
    by_speed = json.loads(
        invoke(
            runner,
            "sql",
            "SELECT speed, count(*) AS n FROM captions GROUP BY 1",
            "--store",
            store,
            "--format",
            "json",
        ).stdout
    )
    result = invoke(
        runner,
        "sql",
        "PIVOT (SELECT speed FROM captions) ON speed USING count(*)",
        "--store",
        store,
        "--format",
        "json",
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{row["speed"]: row["n"] for row in by_speed}]


def test_sql_takes_a_query_that_starts_with_a_comment(runner, store):
    query = "-- count\nSELECT count(*) AS n FROM captions"
    for args in (
        ["--store", store, query, "--format", "json"],
        [query, "--store", store, "--format", "json"],
        ["--store", store, "--format", "json", "--", query],
    ):
        result = invoke(runner, "sql", *args)
        assert result.exit_code == 0, (args, result.output)
        assert json.loads(result.stdout) == [{"n": 6}]
    result = runner.invoke(
        app, ["inspect", "sql", "--store", str(store), "--format", "json", "-"], input=query
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{"n": 6}]


def test_sql_interrupts_a_query_past_its_timeout(runner, store):
    query = "SELECT sum(a.range * b.range) FROM range(1000000000) a, range(1000000000) b"
    result = invoke(runner, "sql", query, "--store", store, "--timeout", "0.5")
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("error (SQL): query exceeded --timeout 0.5 s\n")
    assert "next step: " in result.stderr and "Traceback" not in result.output


@pytest.mark.parametrize(
    "query",
    [
        "INSERT INTO captions (caption_id) VALUES ('x')",
        "CREATE TABLE t AS SELECT * FROM captions",
        "COPY (SELECT * FROM captions) TO '{out}'",
        "COPY captions TO '{out}' (FORMAT parquet)",
        "DROP VIEW flags",
        "ATTACH '{out}' AS other",
        "INSTALL httpfs",
        "LOAD httpfs",
        "SET threads = 1",
        "PRAGMA enable_profiling",
        "CALL pragma_version()",
        "EXPORT DATABASE '{dir}'",
        "UPDATE captions SET speed = 'keep'",
        "SELECT 1; DROP VIEW flags",
        "EXPLAIN ANALYZE CREATE TABLE t AS SELECT 1",
        # the allow-list does not tell reading from writing: only the statement check stops these
        "COPY (SELECT 1 AS a) TO '{part}' (USE_TMP_FILE false)",
        "COPY (PIVOT captions ON speed) TO '{part}' (USE_TMP_FILE false)",
        "-- a comment\nCOPY (SELECT 1 AS a) TO '{part}' (USE_TMP_FILE false)",
        "EXPLAIN ANALYZE COPY (SELECT 1 AS a) TO '{part}' (USE_TMP_FILE false)",
        "EXPLAIN (FORMAT json) COPY (SELECT 1) TO '{out}'",
        "EXPLAIN ANALYZE CREATE TABLE t AS PIVOT captions ON speed",
        "CREATE TABLE t AS PIVOT captions ON speed",
        "WITH p AS (PIVOT captions ON speed) INSERT INTO t FROM p",
        "PIVOT captions ON speed; DROP VIEW flags",
        "SET enable_external_access = true",
        "RESET lock_configuration",
        "DETACH memory",
        "CHECKPOINT",
        "VACUUM",
        "UPDATE EXTENSIONS",
        "PRAGMA version",
    ],
)
def test_sql_refuses_writes_with_a_clear_error_and_writes_nothing(runner, store, tmp_path, query):
    out = tmp_path / "written.out"
    part = CaptionStore.open(store).parts("captions")[0].resolve()
    before = {p.relative_to(store): p.read_bytes() for p in store.rglob("*") if p.is_file()}
    query = query.format(out=out, dir=tmp_path / "export", part=part)
    result = invoke(runner, "sql", query, "--store", store)
    assert result.exit_code == 1, result.output
    assert result.stderr.startswith("error (SQL): ") and "next step:" in result.stderr
    assert "Traceback" not in result.output
    assert not out.exists() and not (tmp_path / "export").exists()
    assert {p.relative_to(store): p.read_bytes() for p in store.rglob("*") if p.is_file()} == before
    assert CaptionStore.open(store).connect().execute("SELECT count(*) FROM flags").fetchone()[0] == 10


SECRET = "s3cr3t-value"


@pytest.fixture
def secrets_around(store, tmp_path, monkeypatch):
    """The same secret in files outside the store: the working directory's ``.tmp/`` (DuckDB's
    default temp directory), the system temp directory, next to the store, and behind links in it."""
    cwd = tmp_path / "cwd"
    (cwd / ".tmp").mkdir(parents=True)
    monkeypatch.chdir(cwd)
    (cwd / ".tmp" / "secret.txt").write_text(SECRET)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_text(SECRET)
    (outside / "secret.csv").write_text(f"a\n{SECRET}\n")
    (outside / "secret.json").write_text(json.dumps({"run_id": SECRET}))
    pq.write_table(pa.table({"a": [SECRET]}), outside / "secret.parquet")
    system_tmp = Path(tempfile.mkdtemp(prefix="poutine-test-secret-"))
    (system_tmp / "secret.txt").write_text(SECRET)
    (store / "link.txt").symlink_to(outside / "secret.txt")
    (store / "runs" / "linked.json").symlink_to(outside / "secret.json")
    (store / "links").symlink_to(outside, target_is_directory=True)
    yield {"store": store, "outside": outside, "system_tmp": system_tmp}
    shutil.rmtree(system_tmp)


@pytest.mark.parametrize(
    "query",
    [
        "SELECT * FROM read_text('.tmp/secret.txt')",
        "SELECT * FROM glob('.tmp/*')",
        "SELECT * FROM read_text('.tmp/*')",
        "SELECT * FROM read_text('{system_tmp}/secret.txt')",
        "SELECT * FROM glob('{system_tmp}/*')",
        "SELECT * FROM read_text('{outside}/secret.txt')",
        "SELECT * FROM read_blob('{outside}/secret.txt')",
        "SELECT * FROM read_csv('{outside}/secret.csv')",
        "SELECT * FROM '{outside}/secret.csv'",
        "SELECT * FROM read_json('{outside}/secret.json')",
        "SELECT * FROM read_parquet('{outside}/secret.parquet')",
        "SELECT * FROM parquet_metadata('{outside}/secret.parquet')",
        "DESCRIBE '{outside}/secret.parquet'",
        "SELECT * FROM read_text('{store}/captions/../../outside/secret.txt')",
        "SELECT * FROM read_text('{store}/link.txt')",
        "SELECT * FROM read_text('{store}/links/secret.txt')",
        "SELECT * FROM read_json('{store}/runs/linked.json')",
        "SELECT * FROM read_text('{store}/*')",
        "SELECT * FROM glob('{store}/*')",
        "SELECT * FROM read_text('/etc/*')",
        "SELECT * FROM glob('/etc/*')",
        "SELECT * FROM read_text(current_setting('temp_directory') || '/../*')",
    ],
)
def test_sql_cannot_read_or_list_files_outside_the_store(runner, secrets_around, query):
    result = invoke(runner, "sql", query.format(**secrets_around), "--store", secrets_around["store"])
    assert result.exit_code == 1, result.output
    assert "disabled by configuration" in result.stderr and SECRET not in result.output
    assert "next step: inspect sql opens the store's files only" in result.stderr


def test_sql_gets_a_private_temp_directory_and_keeps_reading_the_store(runner, secrets_around):
    store = secrets_around["store"]
    result = invoke(
        runner, "sql", "SELECT current_setting('temp_directory') AS t", "--store", store, "--format", "json"
    )
    temp_dir = Path(json.loads(result.stdout)[0]["t"])
    assert temp_dir.is_absolute() and temp_dir.name.startswith("poutine-sql-")
    assert not temp_dir.exists()  # removed after the query
    part = CaptionStore.open(store).parts("captions")[0].resolve()
    for query, expected in (
        (f"SELECT count(*) AS n FROM read_parquet('{part}')", pq.read_metadata(part).num_rows),
        ("SELECT count(*) AS n FROM captions", 6),
    ):
        result = invoke(runner, "sql", query, "--store", store, "--format", "json")
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout) == [{"n": expected}]
    # the link among the run records is left out of the views, unread (store/integrity.py)
    result = invoke(runner, "sql", "SELECT run_id FROM runs", "--store", store)
    assert result.exit_code == 0 and SECRET not in result.output


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str | None]]] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))


def test_report_escapes_model_and_dataset_text_and_keeps_a_csp(
    runner, demo_dataset, tmp_path, scripted_engine
):
    root = tmp_path / "data"
    shutil.copytree(demo_dataset.root, root)
    lines = [json.loads(line) for line in (root / "frames.jsonl").read_text().splitlines()]
    for rec in lines:
        rec["category"] = '<b id="pwned-category">x</b>'
    (root / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    payload = '<script>document.title="PWNED"</script><img src=x onerror="document.title=1"> a pedestrian'
    run(
        RunConfig(
            dataset="frames-jsonl",
            root=root,
            store=tmp_path / "store",
            engine="scripted",
            model="scripted-model",
            engine_options={"explanation": payload, "yes": "pedestrian"},
        )
    )
    result = invoke(
        runner, "report", "--store", tmp_path / "store", "--out", tmp_path / "report", "--format", "json"
    )
    assert result.exit_code == 0, result.output
    html = (tmp_path / "report" / "index.html").read_text()
    parser = _Collect()
    parser.feed(html)
    tags = [t for t, _ in parser.tags]
    assert "script" not in tags and not any(a.get("id") == "pwned-category" for _, a in parser.tags)
    assert all(a.get("class") == "front" for t, a in parser.tags if t == "img")
    assert not any(k.startswith("on") for _, a in parser.tags for k in a)
    assert "&lt;script&gt;" in html and "&lt;b id=&#34;pwned-category&#34;&gt;" in html
    csp = next(a["content"] for t, a in parser.tags if t == "meta" and a.get("http-equiv"))
    assert "default-src 'none'" in csp and "script-src" not in csp
    assert '<mark class="yes" title="pedestrian">pedestrian</mark>' in html


def test_report_renders_with_placeholders_when_the_dataset_is_unreachable(runner, store, tmp_path):
    out = tmp_path / "report"
    result = invoke(
        runner, "report", "--store", store, "--out", out, "--root", tmp_path / "gone", "--format", "json"
    )
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["frames"] == 6 and data["images_missing"] == 6 and "placeholders" in result.stderr
    html = (out / "index.html").read_text()
    assert 'id="missing-images"' in html and html.count('class="placeholder"') == 6
    assert html.count('class="future-dot"') > 6 * 5  # the overlays are drawn on the placeholders
    assert 'data-rule="speed"' in html and "flag rate per rule" in html


@pytest.mark.parametrize(
    "config",
    [{"dataset": 5, "root": [1, 2]}, "not a mapping", None],
    ids=["wrong-types", "a-string", "null"],
)
def test_report_survives_a_run_record_with_wrong_field_types(runner, store, tmp_path, config):
    (record,) = (store / "runs").glob("*.json")
    data = json.loads(record.read_text())
    record.write_text(json.dumps({**data, "config": config}))
    result = invoke(runner, "report", "--store", store, "--out", tmp_path / "report", "--format", "json")
    assert "TypeError" not in result.output and "unexpected" not in result.stderr
    if result.exit_code == 0:  # the record is read: its frames are shown as placeholders
        assert json.loads(result.stdout)["images_missing"] == 6 and "has no dataset record" in result.stderr
    else:  # or the store refuses the record, in one line naming it
        assert result.exit_code == 3 and record.name in result.stderr


def test_flags_and_sample_show_one_page_and_stream_every_row(runner, store, monkeypatch):
    monkeypatch.setattr("poutine_label.cli.inspect.PAGE_ROWS", 4)
    monkeypatch.setattr("poutine_label.audit.queries.BATCH_ROWS", 3)  # several record batches
    every = json.loads(invoke(runner, "flags", "--store", store, "--format", "json").stdout)
    assert every["total"] == 10 and len(every["flags"]) == 10
    lines = invoke(runner, "flags", "--store", store, "--format", "jsonl").stdout.splitlines()
    assert [json.loads(line) for line in lines] == every["flags"]
    page = invoke(runner, "flags", "--store", store)
    assert page.exit_code == 0
    shown = {f["caption_id"] for f in every["flags"][:4]}
    later = {f["caption_id"] for f in every["flags"][4:]} - shown
    assert later and all(c in page.stdout for c in shown) and not any(c in page.stdout for c in later)
    assert "rows 1-4 of 10 flag(s)" in page.stderr and "--offset 4" in page.stderr
    pages = [
        json.loads(line)
        for offset in (0, 4, 8)
        for line in invoke(
            runner, "flags", "--store", store, "--format", "jsonl", "--limit", 4, "--offset", offset
        ).stdout.splitlines()
    ]
    assert pages == every["flags"]
    last = invoke(runner, "flags", "--store", store, "--offset", 8)
    assert "rows 9-10 of 10" in last.stderr and "--offset" not in last.stderr

    drawn = [
        json.loads(line)
        for line in invoke(
            runner, "sample", "--store", store, "--seed", 3, "--format", "jsonl"
        ).stdout.splitlines()
    ]
    assert len(drawn) == CaptionStore.open(store).count("current_captions") > 4
    head = json.loads(
        invoke(runner, "sample", "--store", store, "--seed", 3, "-n", 2, "--format", "json").stdout
    )
    assert head == drawn[:2]
    second = invoke(runner, "sample", "--store", store, "--seed", 3, "--offset", 4)
    assert f"rows 5-{min(8, len(drawn))} of {len(drawn)} matching" in second.stderr
    assert drawn[4]["frame_key"] in second.stdout and drawn[0]["frame_key"] not in second.stdout


def test_sample_rows_read_in_batches_are_the_rows_duckdb_returns(store, monkeypatch):
    from poutine_label.audit.queries import CAPTION_FIELDS, iter_samples

    monkeypatch.setattr("poutine_label.audit.queries.BATCH_ROWS", 2)
    opened = CaptionStore.open(store)
    rows = list(iter_samples(opened, limit=None, seed=None))
    cursor = opened.connect().execute(
        f"SELECT {', '.join(CAPTION_FIELDS)} FROM current_captions ORDER BY frame_key, caption_id"
    )
    expected = [dict(zip(CAPTION_FIELDS, row, strict=True)) for row in cursor.fetchall()]
    assert len(rows) == len(expected) > 2
    for got, want in zip(rows, expected, strict=True):
        assert {k: got[k] for k in CAPTION_FIELDS if k != "redo"} == {
            k: v for k, v in want.items() if k != "redo"
        }
        assert got["checks"] and got["redo"] == (want["redo"] or 0)
