"""The batched audit (audit.batch, audit.pool, lexicon's fast matcher) against the per-caption
reference (rules.audit_caption via flags.check_rows, lexicon's one big pattern): the same rows."""

from __future__ import annotations

import math
import random
import re
from datetime import UTC, datetime

import duckdb
import numpy as np
import pyarrow as pa
import pytest
from test_audit_store import config

from poutine_label.audit import lexicon, rules
from poutine_label.audit.batch import audit_batch, measure_batch
from poutine_label.audit.flags import AUDIT_COLUMNS, audit_store, check_rows
from poutine_label.frames import FUTURE_TIMES_S, PAST_TIMES_S
from poutine_label.pipeline import run
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore
from poutine_label.store.tables import SCHEMAS

T = np.array(FUTURE_TIMES_S)
SPEEDS = ("keep", "accelerate", "decelerate", "other", None)
COMMANDS = (
    "straight",
    "lane_follow",
    "left_turn",
    "right_turn",
    "lane_change_left",
    "lane_change_right",
    "reverse",
    "yield",
    "other",
    None,
)
INTENTS = ("GO_STRAIGHT", "GO_LEFT", "GO_RIGHT", None)
FILLER = ("the", "expert", "slows", "ahead", "lane", "road", "while", "but", "and then", "not", "no", "isn't")
PUNCT = ("", "", "", ",", ".", ";", " (", ")", ":", "!")
ODD = ("\u212a", "\u0130", "\u017f", "\u0131", "\u2019", "é", "-", "_", "ego-", "'s", "  ", "\n")


def future_of(rng: random.Random, kind: int) -> list[list[float]] | None:
    """A future of one of many shapes: cruising, braking, stopped, reversing, turning (to a U-turn),
    lane changes, jitter, creeping, and the ones the rules cannot use."""
    v = rng.uniform(0.0, 16.0)
    accel = rng.uniform(-3.0, 3.0)
    x = np.maximum(v * T + 0.5 * accel * T**2, 0.0)
    if kind == 0:
        yaw = np.cumsum(np.full_like(T, rng.uniform(-0.8, 0.8) * 0.25))
        steps = np.diff(np.concatenate([[0.0], x]))
        pts = np.cumsum(np.stack([steps * np.cos(yaw), steps * np.sin(yaw)], axis=1), axis=0)
    elif kind == 1:
        side = rng.choice((-1.0, 1.0)) * rng.uniform(0.5, 4.0)
        pts = np.stack([x, side / (1.0 + np.exp(-(T - 2.5) * 2.5))], axis=1)
    elif kind == 2:
        pts = np.zeros((len(T), 2)) + rng.uniform(0, 0.04)  # stopped, sensor jitter
    elif kind == 3:
        pts = np.stack([-rng.uniform(0.1, 1.5) * T, rng.uniform(-0.2, 0.2) * T], axis=1)  # reversing
    elif kind == 4:
        pts = np.stack([x, np.zeros_like(x)], axis=1) + rng.gauss(0, 0.3)
    elif kind == 5:
        pts = np.stack([rng.uniform(0, 0.06) * np.arange(1, len(T) + 1), np.zeros_like(T)], axis=1)
    elif kind == 6:
        return None
    else:
        n = rng.choice((0, 4, 7, 8, 12, 16, 21, 24))  # short, not whole seconds, longer
        pts = np.stack([v * np.arange(1, n + 1) / 4, np.zeros(n)], axis=1)
    out = pts.tolist()
    if out and rng.random() < 0.05:
        out[rng.randrange(len(out))][rng.randrange(2)] = rng.choice((math.nan, math.inf))
    if out and rng.random() < 0.1:
        out[0] = [-out[0][0], out[0][1]]  # the first move points backwards
    return out


def explanation_of(rng: random.Random) -> str | None:
    if rng.random() < 0.03:
        return rng.choice((None, "", " "))
    terms = list(lexicon._term_classes())
    words = []
    for _ in range(rng.choice((3, 12, 40, 60, 120, 160))):
        r = rng.random()
        word = rng.choice(terms) if r < 0.3 else rng.choice(FILLER)
        if rng.random() < 0.3:
            word = word.upper() if rng.random() < 0.3 else word.title()
        if rng.random() < 0.05:
            word = rng.choice(("s", "es", "ies")) + word if rng.random() < 0.2 else word + rng.choice(ODD)
        words.append(word + rng.choice(PUNCT))
    return " ".join(words)


def caption_row(i: int, rng: random.Random) -> dict[str, object]:
    speed = rng.choice((rng.uniform(0, 16), rng.uniform(0, 16), None, math.nan, -3.0, 0.0))
    past = [[speed_or(speed, 5.0) * t, 0.0] for t in PAST_TIMES_S] if rng.random() < 0.9 else []
    yes = rng.sample(CRITICAL_OBJECT_CLASSES, rng.randrange(4))
    return {
        "caption_id": f"b2:{i:06d}",
        "frame_key": f"ds/train/s{i % 7}/{i}",
        "dataset": rng.choice(("covla", "wod_e2e", None)),
        "split": "train",
        "past": past,
        "future": future_of(rng, i % 9),
        "speed_mps": speed,
        "intent": rng.choice(INTENTS),
        "explanation": explanation_of(rng),
        "yes_classes": None if rng.random() < 0.05 else yes,
        "speed": rng.choice(SPEEDS),
        "command": rng.choice(COMMANDS),
    }


def speed_or(speed: float | None, default: float) -> float:
    return default if speed is None or not math.isfinite(speed) else speed


@pytest.fixture(scope="module")
def captions() -> list[dict[str, object]]:
    rng = random.Random(23)
    return [caption_row(i, rng) for i in range(3000)]


def as_table(rows: list[dict[str, object]]) -> pa.Table:
    schema = pa.schema([SCHEMAS["captions"].field(c) for c in AUDIT_COLUMNS])
    return pa.Table.from_pylist(rows, schema=schema)


def test_the_batch_audit_gives_exactly_the_reference_checks(captions):
    when = datetime(2026, 12, 24, 12, 0, tzinfo=UTC)
    table = as_table(captions)
    expected = [r for c in captions for r in check_rows(c, "a-1", when)]
    got: list[dict[str, object]] = []
    for start in range(0, len(captions), 700):  # slices: offsets into shared buffers
        got += audit_batch(table.slice(start, 700).to_batches()[0], "a-1", when).checks.to_pylist()
    assert len(got) == len(expected) == len(captions) * len(rules.RULES)
    for g, e in zip(got, expected, strict=True):
        assert g == e
    statuses = {(r["rule"], r["status"]) for r in expected}
    for rule in ("speed", "command"):  # the data set reaches every outcome of the trajectory rules
        assert {(rule, s) for s in ("pass", "flag", "skip")} <= statuses


def test_the_batch_counts_match_its_rows(captions):
    done = audit_batch(as_table(captions[:500]), "a-1", datetime.now(UTC))
    status = done.checks.column("status").to_pylist()
    ids = done.checks.column("caption_id").to_pylist()
    assert done.audited == 500 and done.flags == status.count("flag")
    assert done.flagged == len({c for c, s in zip(ids, status, strict=True) if s == "flag"})


def test_measure_batch_is_bitwise_the_reference_measure(captions):
    table = as_table(captions)
    got = measure_batch(table.column("future"), table.column("speed_mps"), lambda i: captions[i])
    for row, motion in zip(captions, got, strict=True):
        ref = rules.measure(row)
        assert (ref is None) == (motion is None)
        if ref is not None and motion is not None:
            assert repr(ref) == repr(motion)  # repr: -0.0 and 0.0 differ


def reference_terms(text: str) -> list[tuple[int, int, str, bool]]:
    """The lexicon's matches as its one big pattern finds them, negated as ``lexicon._negated`` says."""
    pattern, terms = lexicon._matcher()
    return [
        (m.start(), m.end(), terms[int(str(m.lastgroup)[1:])], lexicon._negated(text, m.start()))
        for m in pattern.finditer(text)
    ]


def test_the_fast_lexicon_matcher_finds_what_the_big_pattern_finds(captions):
    texts = [c["explanation"] or "" for c in captions]
    texts += ["no \u212aids or \u0130ce; the ſnow", "a car-door opened", "and then cars", "but cyclist"]
    rng = random.Random(5)
    alphabet = "abcdeghilmnoprstuvwy -_,.;'\u2019\u212a\u0130é"
    texts += ["".join(rng.choice(alphabet) for _ in range(200)) for _ in range(300)]
    found = 0
    for text in texts:
        got = [(m.start, m.end, m.term, m.negated) for m in lexicon.find_mentions(text)]
        assert got == reference_terms(text), text
        found += len(got)
    assert found > 1000


def test_no_lexicon_term_starts_with_then():
    # lexicon._negated_at relies on it: a clause break could run past a mention only through "and then"
    assert not [t for t in lexicon._term_classes() if re.match(r"then\b", t)]


@pytest.mark.parametrize("workers", [1, 2])
def test_audit_store_batches_match_the_reference_and_keep_a_caption_in_one_part(
    larger_dataset, tmp_path, scripted_engine, workers
):
    store_dir = tmp_path / "store"
    run(config(larger_dataset, store_dir))
    store = CaptionStore.open(store_dir)
    report = audit_store(store, everything=True, batch_size=4, workers=workers)
    con = store.connect()
    cursor = con.execute(f"SELECT {', '.join(AUDIT_COLUMNS)} FROM captions")
    rows = [dict(zip(AUDIT_COLUMNS, r, strict=True)) for r in cursor.fetchall()]
    assert report.audited == len(rows) == 30
    when = con.execute("SELECT DISTINCT audited_at FROM checks").fetchall()
    assert when and len(when) == 1
    expected = sorted(
        (r["caption_id"], r["rule"], r["status"], r["detail"], r["evidence_json"])
        for c in rows
        for r in check_rows(c, report.audit_id, when[0][0])
    )
    got = sorted(con.execute("SELECT caption_id, rule, status, detail, evidence_json FROM checks").fetchall())
    assert got == expected
    parts = duckdb.sql(
        f"SELECT caption_id, count(DISTINCT filename) FROM read_parquet('{store_dir}/checks/*/*.parquet', "
        f"filename = true) WHERE audit_id = '{report.audit_id}' GROUP BY 1"
    ).fetchall()
    assert len(parts) == 30 and {n for _, n in parts} == {1}
