"""The store's views (``poutine_label.store.views``: windows over the candidate rows only) give
exactly the rows of their plain window definitions, on stores where every id repeats in every way
a store allows: captions written by several writers (with tied times), re-labels of flagged and
clean captions, captions audited twice (or incompletely, or with tied audits), frames seen twice,
failures with and without a caption, and reviewers who changed their mind."""

from __future__ import annotations

import random
from datetime import UTC, datetime, timedelta

import pytest

from poutine_label.audit.queries import show_frame
from poutine_label.audit.rules import RULES, RULES_HASH
from poutine_label.audit.summary import summarize
from poutine_label.store import VIEWS, CaptionStore, StoreWriter
from poutine_label.store.tables import CHECKS, FAILURES, FRAMES, REVIEWS
from tests.test_store import caption

T0 = datetime(2026, 1, 1, tzinfo=UTC)

# The plain definitions (the views before ``views.latest``), with ties broken by file and row like
# the views, over ``read_parquet(..., filename = true, file_row_number = true)`` sources.
ROW = "filename, file_row_number"
PLAIN = {
    "captions": "SELECT * FROM {captions} QUALIFY row_number() OVER "
    f"(PARTITION BY caption_id ORDER BY created_at, run_id, {ROW}) = 1",
    "failure_log": "SELECT * FROM {failures}",
    "failures": "SELECT * FROM {failures} WHERE caption_id NOT IN (SELECT caption_id FROM {captions}) "
    f"QUALIFY row_number() OVER (PARTITION BY caption_id ORDER BY created_at DESC, run_id DESC, {ROW}) = 1",
    "frames": "SELECT * FROM {frames} QUALIFY row_number() OVER "
    f"(PARTITION BY coalesce(frame_key, source) ORDER BY created_at DESC, run_id DESC, {ROW}) = 1",
    "checks": "SELECT * FROM {checks} QUALIFY rank() OVER "
    "(PARTITION BY caption_id ORDER BY audited_at DESC, audit_id DESC) = 1",
    "review_log": "SELECT * FROM {reviews}",
    "reviews": "SELECT * FROM {reviews} QUALIFY row_number() OVER "
    f"(PARTITION BY caption_id, reviewer ORDER BY reviewed_at DESC, review_id DESC, {ROW}) = 1",
}
PLAIN_DERIVED = {
    "flags": "SELECT * FROM plain_checks WHERE status = 'flag' AND caption_id IS NOT NULL",
    "current_captions": "SELECT * FROM plain_captions QUALIFY row_number() OVER ("
    "PARTITION BY coalesce(base_caption_id, caption_id) "
    # a flag row without a caption id flags no caption (with it, IN would be NULL for the others)
    "ORDER BY caption_id IN (SELECT caption_id FROM plain_flags WHERE caption_id IS NOT NULL), "
    "coalesce(redo, 0) DESC, "
    f"created_at DESC, run_id DESC, {ROW}) = 1",
}


def _time(rng: random.Random) -> datetime:
    return T0 + timedelta(seconds=rng.choice([0, 0, 1, 2, 3]))  # ties on purpose


def _row(schema, **values):
    return {name: values.get(name) for name in schema.names}


def _write_store(root, seed: int) -> CaptionStore:
    rng = random.Random(seed)
    store = CaptionStore.create(root)
    frames = [f"demo/train/s{i % 5}/{i}" for i in range(12)]
    firsts = [f"b2:first{i}" for i in range(10)]
    runs = [f"r{i}" for i in range(4)]
    ids = list(firsts)
    for run in runs:
        # a writer that knows nothing: ids repeat across runs (two shards that did not see each other)
        writer = StoreWriter(
            store.root, run, known_ids=set(), flush_rows=rng.randint(2, 6), flush_seconds=1e9
        )
        for _ in range(rng.randint(8, 16)):
            kind = rng.random()
            if kind < 0.55:
                base = rng.choice(firsts)
                redo = 0 if rng.random() < 0.6 else rng.randint(1, 3)
                cid = base if redo == 0 else f"{base}-redo{redo}-{rng.randint(0, 1)}"
                base_id = None if (redo == 0 and rng.random() < 0.3) else base  # old parts: no base id
                ids.append(cid)
                writer.add(
                    "captions",
                    caption(
                        cid,
                        frames[firsts.index(base)],
                        run_id=run,
                        created_at=_time(rng),
                        redo=redo,
                        base_caption_id=base_id,
                    ),
                )
            elif kind < 0.7:
                key = rng.choice([*frames, None])
                writer.add(
                    "frames",
                    _row(
                        FRAMES,
                        frame_key=key,
                        dataset="demo",
                        split="train",
                        status=rng.choice(["queued", "skipped", "bad_input"]),
                        source=None if key else rng.choice(["a.tfrecord [3]", "b.tfrecord [1]"]),
                        run_id=run,
                        created_at=_time(rng),
                    ),
                )
            elif kind < 0.8:
                writer.add(
                    "failures",
                    _row(
                        FAILURES,
                        caption_id=rng.choice([*ids, "b2:never-captioned", "b2:never-2"]),
                        frame_key=rng.choice(frames),
                        reason=rng.choice(["schema", "engine_error", "length"]),
                        run_id=run,
                        created_at=_time(rng),
                        history=[],
                    ),
                )
            elif kind < 0.9:
                audit_id = rng.choice(["audit-a", "audit-b", run])
                at = _time(rng) if rng.random() > 0.15 else None  # a time the writer lost: NULLs sort last
                rules_hash = rng.choice([RULES_HASH, "an-older-rule-set"])
                target = rng.choice(ids) if rng.random() > 0.05 else None  # a check that lost its caption id
                with writer.group():
                    for rule in rng.sample(
                        ["speed", "command", "other"], rng.randint(1, 3)
                    ):  # incomplete too
                        writer.add(
                            "checks",
                            _row(
                                CHECKS,
                                caption_id=target,
                                audit_id=audit_id,
                                rules_hash=rules_hash,
                                rule=rule,
                                status=rng.choice(["pass", "flag", "skip"]),
                                audited_at=at,
                            ),
                        )
            else:
                writer.add(
                    "reviews",
                    _row(
                        REVIEWS,
                        review_id=f"rev-{rng.randint(0, 5)}",
                        caption_id=rng.choice(ids),
                        reviewer=rng.choice(["ana", "bo"]),
                        reviewed_at=_time(rng),
                        flags=[],
                    ),
                )
        writer.close()
    return store


def _plain(con, store: CaptionStore) -> None:
    sources = {}
    for table in ("captions", "failures", "frames", "checks", "reviews"):
        files = ", ".join(f"'{p}'" for p in store.parts(table))
        sources[table] = (
            f"read_parquet([{files}], union_by_name = true, filename = true, file_row_number = true)"
            if files
            else f"(SELECT *, NULL::VARCHAR AS filename, NULL::BIGINT AS file_row_number FROM {table} WHERE false)"
        )
    for view, sql in PLAIN.items():
        con.execute(f"CREATE TEMP VIEW plain_{view} AS {sql.format(**sources)}")
    for view, sql in PLAIN_DERIVED.items():
        con.execute(f"CREATE TEMP VIEW plain_{view} AS {sql}")


def _rows(con, sql: str) -> list[str]:
    return sorted(repr(row) for row in con.execute(sql).fetchall())


@pytest.mark.parametrize("seed", range(12))
def test_each_view_is_its_plain_window(tmp_path, seed):
    store = _write_store(tmp_path / "s", seed)
    con = store.connect()
    _plain(con, store)
    for view in (*PLAIN, *PLAIN_DERIVED):
        columns = ", ".join(f'"{c}"' for c in (r[0] for r in con.execute(f"DESCRIBE {view}").fetchall()))
        assert _rows(con, f"SELECT {columns} FROM {view}") == _rows(
            con, f"SELECT {columns} FROM plain_{view}"
        ), view
        assert "filename" not in columns and "file_row_number" not in columns


def test_the_stores_written_repeat_ids_in_every_way(tmp_path):
    """The stores above are not trivial: each kind of repetition occurs across the seeds."""
    seen = dict.fromkeys(("captions", "current_captions", "checks", "frames", "failures", "reviews"), 0)
    for seed in range(12):
        store = _write_store(tmp_path / f"s{seed}", seed)
        con = store.connect()

        def count(sql: str, con=con) -> int:
            return int(con.execute(sql).fetchall()[0][0])

        def raw(table: str, store=store) -> int:
            files = ", ".join(f"'{p}'" for p in store.parts(table))
            return count(f"SELECT count(*) FROM read_parquet([{files}])") if files else 0

        seen["captions"] += raw("captions") > count("SELECT count(*) FROM captions")
        seen["current_captions"] += count("SELECT count(*) FROM captions") > count(
            "SELECT count(*) FROM current_captions"
        )
        seen["checks"] += raw("checks") > count("SELECT count(*) FROM checks")
        seen["frames"] += raw("frames") > count("SELECT count(*) FROM frames")
        seen["failures"] += raw("failures") > count("SELECT count(*) FROM failures")
        seen["reviews"] += raw("reviews") > count("SELECT count(*) FROM reviews")
    assert all(seen.values()), seen
    assert set(PLAIN) | set(PLAIN_DERIVED) == set(VIEWS) - {"runs"}


@pytest.mark.parametrize("seed", range(12))
def test_summary_counts_what_the_plain_views_hold(tmp_path, seed):
    """``inspect summary`` reads the parts its own way (the captions once, the checks grouped by
    caption and audit): its counts are those of plain SQL over the plain views."""
    store = _write_store(tmp_path / "s", seed)
    con = store.connect()
    _plain(con, store)

    def one(sql: str, params: list | None = None) -> int:
        return int(con.execute(sql, params or []).fetchall()[0][0])

    got = summarize(store)
    current = "SELECT caption_id FROM plain_current_captions"
    checks = f"(SELECT * FROM plain_checks WHERE caption_id IN ({current}))"
    assert got["captions"] == one("SELECT count(*) FROM plain_current_captions")
    assert got["caption_attempts"] == one("SELECT count(*) FROM plain_captions")
    assert got["failures"] == one("SELECT count(*) FROM plain_failures")
    frames = con.execute("SELECT status, count(*) FROM plain_frames GROUP BY 1").fetchall()
    assert got["frames"] == {status: n for status, n in frames}
    audit = got["audit"]
    assert audit["audited"] == one(f"SELECT count(DISTINCT caption_id) FROM {checks}")
    assert audit["flagged"] == one(f"SELECT count(DISTINCT caption_id) FROM {checks} WHERE status = 'flag'")
    complete = (
        "SELECT caption_id FROM plain_checks WHERE rules_hash = ? GROUP BY 1 HAVING count(DISTINCT rule) >= ?"
    )
    stale = f"SELECT count(*) FROM plain_captions WHERE caption_id NOT IN ({complete})"
    assert audit["stale"] == one(stale, [RULES_HASH, len(RULES)])
    counts = dict(
        ((rule, status), n)
        for rule, status, n in con.execute(
            f"SELECT rule, status, count(*) FROM {checks} GROUP BY 1, 2"
        ).fetchall()
    )
    for rule in RULES:
        assert audit["rules"][rule]["flagged"] == counts.get((rule, "flag"), 0), rule
        assert audit["rules"][rule]["skipped"] == counts.get((rule, "skip"), 0), rule
        assert audit["rules"][rule]["judged"] == counts.get((rule, "flag"), 0) + counts.get((rule, "pass"), 0)


@pytest.mark.parametrize("seed", range(6))
def test_show_frame_reads_the_frame_as_the_views_do(tmp_path, seed):
    """``inspect show`` runs the views' SQL over one frame's rows: the same captions, current
    caption, checks and failures as the views over the whole store."""
    store = _write_store(tmp_path / "s", seed)
    con = store.connect()
    keys = [k for (k,) in con.execute("SELECT DISTINCT frame_key FROM captions").fetchall()]
    assert keys
    current = {c for (c,) in con.execute("SELECT caption_id FROM current_captions").fetchall()}
    shown_by_id = show_frame(store, next(iter(current)))
    assert shown_by_id["frame_key"] in keys
    for key in keys:
        shown = show_frame(store, key)
        ids = sorted(c["caption_id"] for c in shown["captions"])
        assert ids == sorted(
            i for (i,) in con.execute("SELECT caption_id FROM captions WHERE frame_key = ?", [key]).fetchall()
        )
        assert {c["caption_id"] for c in shown["captions"] if c["current"]} == current & set(ids)
        for c in shown["captions"]:
            want = con.execute(
                "SELECT rule, status, audit_id FROM checks WHERE caption_id = ?", [c["caption_id"]]
            ).fetchall()
            assert sorted((k["rule"], k["status"], k["audit_id"]) for k in c["checks"]) == sorted(want)
        failures = con.execute("SELECT caption_id FROM failures WHERE frame_key = ?", [key]).fetchall()
        assert sorted(f["caption_id"] for f in shown["failures"]) == sorted(i for (i,) in failures)
