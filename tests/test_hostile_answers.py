"""Hostile answers: no response of a server, nor any result of an engine, may end a run or cost a caption.

A corpus of hostile HTTP responses (fields of the wrong type, nesting 100K deep, usage as strings,
1e30, NaN or negative, a dict as finish_reason, lone surrogates, NUL, ANSI escapes, duplicate keys,
truncated JSON, bodies of 20 MB and more, compressed bombs, a wrong content-type, empty and
non-UTF-8 bodies, missing choices) goes through the openai engine and the answer policy: each ends
as a named failure with its raw text, never an exception and never a caption. A real run against a
server that mixes them with valid answers exits 0 with exactly one caption or failure per frame,
its counts equal to the rows, and a second run adds nothing. ``GenerationResult``s generated at
random (hypothesis) go through the policy into store rows that the store's schemas accept.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import subprocess
import sys
from functools import cache
from pathlib import Path

import pyarrow as pa
import pytest
from http_fixtures import Reply, ScriptedServer
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from poutine_label.answers import AnswerTracker, RetryPolicy
from poutine_label.columns import INT32_MAX
from poutine_label.images import ImagePolicy
from poutine_label.pipeline.jobs import prepare_job
from poutine_label.pipeline.rows import Provenance, caption_row, failure_row
from poutine_label.plugins import (
    EngineConfig,
    GenerationRequest,
    GenerationResult,
    SamplingParams,
    open_reader,
)
from poutine_label.plugins.engines.openai_engine import OpenAIEngine
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES, published_schema
from poutine_label.store import CaptionStore
from poutine_label.store.tables import CAPTIONS, FAILURES
from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset
from poutine_label.untrusted import RAW_TEXT_LIMIT

MB = 1024 * 1024
REASONS = {"bad_response", "invalid_json", "schema", "model", "empty", "length"}


def answer(n: int | str = 0, explanation: str | None = None) -> dict:
    return {
        "critical_objects": {name: "no" for name in CRITICAL_OBJECT_CLASSES},
        "explanation": explanation or f"Answer {n}: the road ahead is clear, so the expert keeps its lane.",
        "meta_behaviour": {"speed": "keep", "command": "lane_follow"},
    }


def answer_text(n: int | str = 0, explanation: str | None = None) -> str:
    return json.dumps(answer(n, explanation), separators=(",", ":"))


# valid answers whose text JSON-escapes control characters: captions, kept as the model wrote
# them (a terminal is shown them escaped: tests/test_terminal_safety.py)
ODD_BUT_VALID = {
    "answer-escaped-nul": answer_text(explanation="A NUL \x00 in the explanation."),
    "answer-ansi": answer_text(explanation="\x1b[31mRed\x1b[0m and \x1b]0;title\x07 text."),
    "answer-c1": answer_text(explanation="A C1 control \x83 and a CSI \x9b2J in the text."),
}


def completion(content, finish="stop", usage=None) -> dict:
    return {
        "id": "chatcmpl-1",
        "object": "chat.completion",
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": finish}
        ],
        "usage": usage if usage is not None else {"prompt_tokens": 100, "completion_tokens": 40},
    }


def body(obj) -> bytes:
    return json.dumps(obj).encode()


def valid_reply(n: int) -> Reply:
    return Reply(body(completion(answer_text(n))))


@cache
def hostile_corpus() -> dict[str, tuple[Reply, str]]:
    """Each hostile response, by name, with the failure reason it ends as when it is all a request gets."""
    good = body(completion(answer_text("x")))
    deep = b"[" * 100_000 + b"]" * 100_000
    usage_at = good.index(b'"prompt_tokens": 100')
    with_usage = lambda raw: good[:usage_at] + b'"prompt_tokens": ' + raw + good[usage_at + 20 :]  # noqa: E731
    cases: dict[str, tuple[Reply, str]] = {
        "content-dict": (Reply(body(completion({"a": 1}))), "bad_response"),
        "content-list": (Reply(body(completion([answer()]))), "bad_response"),
        "content-int": (Reply(body(completion(7))), "bad_response"),
        "content-bool": (Reply(body(completion(True))), "bad_response"),
        "content-nested-100k": (
            Reply(b'{"choices":[{"message":{"content":' + deep + b'},"finish_reason":"stop"}]}'),
            "bad_response",
        ),
        "extra-field-nested-100k": (Reply(good[:-1] + b', "x": ' + deep + b"}"), "bad_response"),
        "answer-nested-100k": (Reply(body(completion(deep.decode()))), "invalid_json"),
        "usage-strings": (
            Reply(body(completion(answer_text(), usage={"prompt_tokens": "12", "completion_tokens": "3"}))),
            "bad_response",
        ),
        "usage-1e30": (Reply(with_usage(b"1e30")), "bad_response"),
        "usage-nan": (Reply(with_usage(b"NaN")), "bad_response"),
        "usage-1e400": (Reply(with_usage(b"1e400")), "bad_response"),
        "usage-negative": (Reply(with_usage(b"-5")), "bad_response"),
        "usage-huge-int": (Reply(with_usage(b"1" + b"0" * 30)), "bad_response"),
        "usage-5000-digits": (Reply(with_usage(b"7" * 5000)), "bad_response"),
        "finish-dict": (Reply(body(completion(answer_text(), finish={"a": 1}))), "bad_response"),
        "finish-long": (Reply(body(completion(answer_text(), finish="x" * 10_000))), "bad_response"),
        "finish-length": (Reply(body(completion(answer_text(), finish="length"))), "length"),
        "content-null": (Reply(body(completion(None))), "empty"),
        "content-lone-surrogate": (Reply(body(completion(answer_text()[:-2] + '\ud800"}'))), "invalid_json"),
        "answer-escaped-lone-surrogate": (
            Reply(body(completion(answer_text(explanation="A lone \ud800 surrogate in the text.")))),
            "invalid_json",
        ),
        "answer-escaped-nul": (Reply(body(completion(ODD_BUT_VALID["answer-escaped-nul"]))), None),
        "content-raw-nul": (
            Reply(body(completion(answer_text()[:30] + "\x00" + answer_text()[30:]))),
            "invalid_json",
        ),
        "answer-ansi": (Reply(body(completion(ODD_BUT_VALID["answer-ansi"]))), None),
        "answer-c1": (Reply(body(completion(ODD_BUT_VALID["answer-c1"]))), None),
        "content-raw-ansi": (Reply(body(completion("\x1b[2J\x1b[H\x1b[31mnot json\x1b[0m"))), "invalid_json"),
        "body-duplicate-keys": (Reply(good[:-1] + b', "choices": []}'), "bad_response"),
        "answer-duplicate-keys": (
            Reply(body(completion('{"explanation":"first",' + answer_text()[1:]))),
            "schema",
        ),
        "body-truncated": (Reply(good[:-7]), "bad_response"),
        "body-chunked-20mb": (
            Reply(body(completion("x" * (20 * MB))), chunked=True),
            "bad_response",
        ),
        "body-declared-100mb": (Reply(b" " * MB, declared_length=100 * MB), "bad_response"),
        "body-gzip-bomb": (
            Reply(gzip.compress(b" " * (64 * MB) + good, compresslevel=1), encoding="gzip"),
            "bad_response",
        ),
        "body-bad-gzip": (Reply(b"this is not gzip", encoding="gzip"), "bad_response"),
        "content-type-html": (Reply(good, content_type="text/html"), "bad_response"),
        "body-empty": (Reply(b""), "bad_response"),
        "body-not-utf8": (Reply(good.replace(b"Answer", b"Answ\xff\xfer")), "bad_response"),
        "body-utf16": (Reply(good.decode().encode("utf-16")), "bad_response"),
        "body-html": (Reply(b"<html>upstream says hi</html>"), "bad_response"),
        "choices-missing": (Reply(b'{"object": "chat.completion"}'), "bad_response"),
        "choices-empty": (Reply(b'{"choices": []}'), "bad_response"),
        "choices-no-message": (Reply(b'{"choices": [{"finish_reason": "stop"}]}'), "bad_response"),
        "choices-a-dict": (Reply(b'{"choices": {"0": {"message": {"content": "x"}}}}'), "bad_response"),
        "body-array": (Reply(b"[1, 2]"), "bad_response"),
        "body-null": (Reply(b"null"), "bad_response"),
        "answer-3mb": (Reply(body(completion("x" * (3 * MB)))), "invalid_json"),
        "answer-prose": (Reply(body(completion("Sure! Here is the caption you asked for."))), "invalid_json"),
        "answer-wrong-schema": (Reply(body(completion('{"a": 1}'))), "schema"),
        "answer-trailing": (Reply(body(completion(answer_text() + " and more"))), "invalid_json"),
    }
    return cases


def messages(text: str) -> list:
    return [{"role": "user", "content": text}]


def request(rid: str, text: str) -> GenerationRequest:
    return GenerationRequest(rid, messages(text), SamplingParams(max_tokens=64), published_schema())


def openai_engine(url: str, **opts) -> OpenAIEngine:
    options = {"endpoints": url, "backoff_s": "0", "max_retries": "0", **{k: str(v) for k, v in opts.items()}}
    return OpenAIEngine(EngineConfig("hostile-model", options))


@pytest.fixture(scope="module")
def by_case():
    """A server answering each request with the hostile response its text names (``CASE:<name>``)."""

    def script(n: int, raw: bytes) -> Reply:
        name = json.loads(raw)["messages"][0]["content"].removeprefix("CASE:")
        return hostile_corpus()[name][0] if name != "valid" else valid_reply(n)

    server = ScriptedServer(script)
    yield server
    server.close()


def test_each_hostile_response_is_a_named_failure_never_an_exception(by_case):
    eng = openai_engine(by_case.url, concurrency=4)
    names = [*hostile_corpus(), "valid"]
    try:
        results = eng.generate([request(f"r{i}", f"CASE:{name}") for i, name in enumerate(names)])
    finally:
        eng.close()
    tracker = AnswerTracker(RetryPolicy(max_attempts=1))
    for name, result in zip(names, results, strict=True):
        assert result.error is None, (name, result.error)  # an answer, not a transport failure
        tracker.first(request(result.request_id, name))
        final, retry = tracker.result(result)
        assert retry is None and final is not None
        if name == "valid":
            assert final.ok and final.prompt_tokens == 100 and final.completion_tokens == 40
            continue
        if name in ODD_BUT_VALID:  # a caption, its text as the model wrote it
            assert final.ok and final.raw_text == ODD_BUT_VALID[name], (name, final.reason, final.detail)
            assert json.loads(ODD_BUT_VALID[name])["explanation"] == final.annotation.explanation
            continue
        assert not final.ok and final.annotation is None, name
        assert final.reason == hostile_corpus()[name][1], (name, final.reason, final.detail)
        assert final.detail, name
        assert final.prompt_tokens in (None, 100) and final.completion_tokens in (None, 40), name
    # each response the engine could not read is counted as such (and none as a transport error)
    assert eng.stats["errors"] == 0 and eng.stats["malformed"] == sum(
        1 for _, reason in hostile_corpus().values() if reason == "bad_response"
    )


def test_the_size_cap_is_an_option_and_the_raw_text_is_kept_capped(by_case):
    eng = openai_engine(by_case.url, max_response_bytes=4096)
    try:
        over, fits = eng.generate([request("a", "CASE:answer-prose"), request("b", "CASE:answer-3mb")])
    finally:
        eng.close()
    assert over.malformed is None and over.text.startswith("Sure!")
    assert "max_response_bytes=4096" in fits.malformed and len(fits.text) <= 4096


def test_a_burst_of_hostile_answers_does_not_stop_the_stream(by_case):
    """``max_in_flight`` hostile answers in a row are answers, not a dead engine."""
    from poutine_label.pipeline.answering import AnswerStream

    got = []
    eng = openai_engine(by_case.url, concurrency=2)
    stream = AnswerStream(
        lambda: eng,
        max_in_flight=2,
        retry=RetryPolicy(max_attempts=2),
        sampling=SamplingParams(max_tokens=64),
        schema=published_schema(),
        on_answer=lambda job, final: got.append(final),
    )

    class FakeJob:  # the stream reads caption_id, messages and redo only
        def __init__(self, i: int) -> None:
            self.caption_id, self.messages, self.redo = f"c{i}", messages("CASE:content-dict"), 0

    try:
        for i in range(6):
            stream.submit(FakeJob(i))
        stream.drain()
    finally:
        stream.close()
        eng.close()
    assert len(got) == 6 and {a.reason for a in got} == {"bad_response"}
    assert all(a.attempts == 2 and a.history == ["bad_response"] * 2 for a in got)


# ------------------------------------------------------------------ a real run against a mixed server
FRAMES = 300
RSS_WRAPPER = (
    "import resource, subprocess, sys; rc = subprocess.call(sys.argv[2:]); "
    "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)); sys.exit(rc)"
)


@pytest.fixture(scope="module")
def many_frames(tmp_path_factory) -> Path:
    """``FRAMES`` frames-jsonl frames over one set of tiny images (the test is about answers)."""
    root = tmp_path_factory.mktemp("hostile-frames")
    base = write_frames_jsonl_dataset(
        root, scenarios=("straight",), frames_per_scenario=1, test_scenarios=0
    ).records[0]
    for view in base["views"]:
        Image.new("RGB", (56, 35), (90, 120, 200)).save(root / view["path"], quality=80)
    with (root / "frames.jsonl").open("w", encoding="utf-8") as fh:
        for i in range(FRAMES):
            record = {**base, "scenario_id": f"hostile-{i // 10:03d}", "frame_index": 10 * (i % 10)}
            fh.write(json.dumps(record) + "\n")
    return root


class MixedScript:
    """Every other response is a valid answer (each a different one); the others cycle the corpus."""

    def __init__(self) -> None:
        self.valid: set[str] = set()
        self.names = list(hostile_corpus())

    def __call__(self, n: int, raw: bytes) -> Reply:
        if n % 2 == 0:
            self.valid.add(answer_text(n))
            return valid_reply(n)
        name = self.names[(n // 2) % len(self.names)]
        if name in ODD_BUT_VALID:
            self.valid.add(ODD_BUT_VALID[name])
        return hostile_corpus()[name][0]


def run_measured(args: list[str], rss_file: Path) -> tuple[subprocess.CompletedProcess, int]:
    """The CLI in a child of a fresh interpreter, and that child's peak RSS in KiB."""
    env = {**os.environ, "NO_COLOR": "1", "COLUMNS": "200"}
    done = subprocess.run(
        [sys.executable, "-c", RSS_WRAPPER, str(rss_file), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return done, int(rss_file.read_text() or 0)


def table_rows(store: Path, sql: str) -> list[tuple]:
    return CaptionStore.open(store).connect().execute(sql).fetchall()


def test_a_run_against_a_hostile_server_ends_with_one_caption_or_failure_per_frame(many_frames, tmp_path):
    script = MixedScript()
    server = ScriptedServer(script)
    store = tmp_path / "store"
    args = [sys.executable, "-m", "poutine_label", "run", "-d", "frames-jsonl", "--root", str(many_frames)]
    args += ["--store", str(store), "-e", "openai", "-m", "hostile-model", "--endpoint", server.url]
    args += ["--engine-opt", "backoff_s=0", "--engine-opt", "concurrency=8", "--format", "json"]
    try:
        first, peak_kib = run_measured(args, tmp_path / "rss-1")
        requests_first = server.requests
        [record_one] = (store / "runs").glob("*.json")
        second, _ = run_measured(args, tmp_path / "rss-2")
    finally:
        server.close()
    print(
        f"\npeak RSS of the run: {peak_kib / 1024:.0f} MiB ({requests_first} responses, {server.bytes_sent / MB:.0f} MiB sent)"
    )
    assert first.returncode == 0, first.stderr[-3000:]
    assert second.returncode == 0, second.stderr[-3000:]

    [record_two] = set((store / "runs").glob("*.json")) - {record_one}
    one, two = json.loads(record_one.read_text()), json.loads(record_two.read_text())
    assert one["status"] == "completed" and two["status"] == "completed"
    # exactly one caption or failure per frame, and the report says what the tables hold
    [(captions, caption_frames)] = table_rows(
        store, "SELECT count(*), count(DISTINCT frame_key) FROM captions"
    )
    [(failures, failure_frames)] = table_rows(
        store, "SELECT count(*), count(DISTINCT frame_key) FROM failures"
    )
    [(both,)] = table_rows(
        store, "SELECT count(*) FROM captions c JOIN failures f ON c.frame_key = f.frame_key"
    )
    assert captions == caption_frames and failures == failure_frames and both == 0
    assert captions + failures == FRAMES and captions > 0 and failures > 0
    assert (one["count_captions"], one["count_failures"]) == (captions, failures)
    assert one["count_rejected"] == 0 and one["count_duplicates"] == 0 and one["count_submitted"] == FRAMES
    # the report's tokens are the sums of the stored (validated) counts
    [(prompt, completion_tokens)] = table_rows(
        store,
        "SELECT sum(p), sum(c) FROM (SELECT prompt_tokens p, completion_tokens c FROM captions "
        "UNION ALL SELECT prompt_tokens, completion_tokens FROM failures)",
    )
    assert (one["count_prompt_tokens"], one["count_completion_tokens"]) == (
        prompt or 0,
        completion_tokens or 0,
    )
    # a hostile answer is never a caption: every caption is one of the valid answers sent
    stored = {text for (text,) in table_rows(store, "SELECT answer_json FROM captions")}
    assert stored <= script.valid
    # every failure is named, with its raw text as received (capped, escaped for storage)
    for reason, detail, raw in table_rows(store, "SELECT reason, detail, raw_text FROM failures"):
        assert reason in REASONS and detail, (reason, detail)
        assert raw is not None or reason == "empty", (reason, detail)
        assert raw is None or (len(raw) <= 4 * RAW_TEXT_LIMIT and "\x00" not in raw)
    # the second run adds nothing
    assert two["count_submitted"] == 0 and two["count_already_done"] == FRAMES
    assert server.requests == requests_first
    assert table_rows(store, "SELECT count(*) FROM captions")[0][0] == captions
    assert table_rows(store, "SELECT count(*) FROM failures")[0][0] == failures
    # 16 requests in flight, bodies of 20 MB and more: bounded by max_response_bytes, not by the
    # bodies (about 300-370 MiB measured; a run that buffered whole 20 MB bodies took 1.4 GiB)
    assert peak_kib < 1024 * 1024, f"peak RSS {peak_kib} KiB"


# ------------------------------------------------------------------ any engine's result, at random
def _deep(depth: int) -> list:
    value: list = []
    for _ in range(depth):
        value = [value]
    return value


DEEP = _deep(100_000)
ANY_CHAR = st.characters(exclude_categories=())  # lone surrogates, NUL and controls included
GOOD_TEXT = answer_text("fuzz")
json_like = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(ANY_CHAR, max_size=20),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=8,
)
anything = json_like | st.binary(max_size=16) | st.just(DEEP) | st.integers(-(2**80), 2**80)
answer_texts = st.one_of(
    st.just(GOOD_TEXT),
    st.text(ANY_CHAR, max_size=200),
    st.sampled_from(
        [
            "[" * 50_000 + "]" * 50_000,
            '{"a":' * 5_000 + "1" + "}" * 5_000,
            '{"explanation":"x",' + GOOD_TEXT[1:],
        ]
    ),
    # a valid answer with one character put anywhere (into a string, between tokens, in a key)
    st.builds(lambda i, c: GOOD_TEXT[:i] + c + GOOD_TEXT[i:], st.integers(0, len(GOOD_TEXT)), ANY_CHAR),
    st.builds(lambda e: answer_text(explanation=e), st.text(ANY_CHAR, min_size=1, max_size=40)),
)
results = st.builds(
    GenerationResult,
    request_id=st.just("r"),
    text=st.none() | answer_texts | anything,
    finish_reason=st.none() | st.sampled_from(["stop", "length", "tool_calls", "x" * 65]) | anything,
    prompt_tokens=st.none() | anything | st.just(float("nan")) | st.just(INT32_MAX + 1),
    completion_tokens=st.none() | anything | st.integers(-5, 5),
    latency_s=st.none() | anything | st.sampled_from([float("nan"), float("inf"), -1.0, 0.5]),
    error=st.none() | st.none() | st.none() | anything,
    malformed=st.none() | st.none() | st.none() | anything,
)


@pytest.fixture(scope="module")
def job(demo_dataset):
    frame = next(f for f in open_reader("frames-jsonl", demo_dataset.root).iter_frames() if hasattr(f, "key"))
    return prepare_job(frame, "b2:fuzz", ImagePolicy())


PROV = Provenance("m", None, "e", "b2:s", "{}", "{}", "run-1")


# Derandomized, as the poison-record fuzz: CI sees the same examples every time
# (POUTINE_FUZZ_EXAMPLES=5000 for a longer hunt).
FUZZ = dict(derandomize=True, database=None, deadline=None)


@settings(
    max_examples=int(os.environ.get("POUTINE_FUZZ_EXAMPLES", "400")),
    suppress_health_check=[HealthCheck.function_scoped_fixture],
    **FUZZ,
)
@given(result=results)
def test_any_generation_result_becomes_a_caption_or_a_failure_the_store_takes(job, result):
    tracker = AnswerTracker(RetryPolicy(max_attempts=1))
    tracker.first(request("r", "x"))
    final, retry = tracker.result(result)
    assert retry is None and final is not None
    assert final.prompt_tokens is None or (
        type(final.prompt_tokens) is int and 0 <= final.prompt_tokens <= INT32_MAX
    )
    assert final.completion_tokens is None or 0 <= final.completion_tokens <= INT32_MAX
    assert final.latency_s is None or (math.isfinite(final.latency_s) and final.latency_s >= 0)
    assert final.finish_reason is None or (
        isinstance(final.finish_reason, str) and len(final.finish_reason) <= 64
    )
    if final.ok:
        assert isinstance(result.text, str) and result.error is None and result.malformed is None
        row = caption_row(job, final, PROV)
        pa.Table.from_pylist([row], schema=CAPTIONS)  # the writer would take it
    else:
        assert final.reason in REASONS | {"engine_error"} and final.detail
        row = failure_row(job, final, PROV)
        pa.Table.from_pylist([row], schema=FAILURES)
        assert row["raw_text"] is None or len(row["raw_text"]) <= 4 * RAW_TEXT_LIMIT


@settings(max_examples=int(os.environ.get("POUTINE_FUZZ_EXAMPLES", "300")), **FUZZ)
@given(text=answer_texts)
def test_a_caption_is_valid_unicode_and_says_what_the_answer_said(text):
    from poutine_label.answers import validate_answer

    verdict = validate_answer(text, "stop")
    if verdict.ok:
        explanation = verdict.annotation.explanation
        explanation.encode("utf-8")  # a store can hold it
        assert explanation == json.loads(text)["explanation"]  # never an edited copy
    else:
        assert verdict.reason in REASONS and verdict.detail


def test_a_failure_keeps_its_raw_text_capped_and_escaped(job):
    from poutine_label.answers import Answer

    raw = "\ud800 NUL \x00 " + "x" * (3 * RAW_TEXT_LIMIT)
    failed = Answer(
        "r", None, raw, 3, "stop", None, None, None, reason="invalid_json", detail="Expecting value"
    )
    row = failure_row(job, failed, PROV)
    assert row["raw_text"].startswith("\\ud800 NUL \\x00 x") and len(row["raw_text"]) <= RAW_TEXT_LIMIT + 8
    assert (
        row["detail"]
        == f"Expecting value [raw text of {len(raw)} characters; the first {RAW_TEXT_LIMIT} kept]"
    )
    assert pa.Table.from_pylist([row], schema=FAILURES).num_rows == 1


def test_the_report_counts_a_failure_the_store_refused_as_not_stored():
    from poutine_label.pipeline.runner import CaptionRun, RunConfig
    from poutine_label.store.writer import Rejected

    class Refusing:
        def take_rejected(self):
            return [Rejected("captions", "b2:a", "why"), Rejected("failures", "b2:a", "why")]

    run = CaptionRun(RunConfig(dataset="frames-jsonl", root=Path("."), store=Path("store")))
    run.report.captions = 1
    run._count_rejected(Refusing())
    assert (run.report.captions, run.report.failures, run.report.rejected) == (0, 0, 2)
    assert len(run.report.not_stored) == 2
