"""The answer writer on its own (no run around it), and one request per frame listed twice.

``pipeline/writing.py``'s :class:`AnswerWriter` is what both executors write answers with: a caption
and its audit checks in one group, a failure, the tokens, a caption id the store holds already. A
reader that lists a frame twice gets it answered once, and counted once, by the local run (the
Ray executor's test is in ``test_ray_executor.py``).
"""

from __future__ import annotations

import json
from pathlib import Path

from poutine_label.answers import Answer, AnswerTracker, RetryPolicy
from poutine_label.images import ImagePolicy
from poutine_label.pipeline import AnswerWriter, RunConfig, RunReport, run
from poutine_label.pipeline.jobs import prepare_job
from poutine_label.pipeline.rows import Provenance
from poutine_label.plugins import GenerationRequest, GenerationResult, SamplingParams, open_reader
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES, published_schema
from poutine_label.store import CaptionStore
from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset

PROV = Provenance("m", None, "scripted", "b2:schema", "{}", "{}", "run-w")
ANSWER = {
    "critical_objects": {name: "no" for name in CRITICAL_OBJECT_CLASSES},
    "explanation": "The road ahead is clear, so the expert keeps its lane at its speed.",
    "meta_behaviour": {"speed": "keep", "command": "lane_follow"},
}


def _jobs(root: Path, n: int):
    write_frames_jsonl_dataset(root, scenarios=("straight",), frames_per_scenario=n, test_scenarios=0)
    frames = [f for f in open_reader("frames-jsonl", root).iter_frames("train")][:n]
    return [prepare_job(frame, f"b2:cid-{i}", ImagePolicy()) for i, frame in enumerate(frames)]


def _valid_answer(caption_id: str) -> Answer:
    tracker = AnswerTracker(RetryPolicy(max_attempts=1))
    tracker.first(GenerationRequest(caption_id, [], SamplingParams(), published_schema()))
    answer, retry = tracker.result(
        GenerationResult(caption_id, json.dumps(ANSWER), "stop", prompt_tokens=30, completion_tokens=7)
    )
    assert answer is not None and answer.ok and retry is None
    return answer


def test_the_writer_alone_stores_a_caption_with_its_checks_and_a_failure(tmp_path):
    ok_job, bad_job = _jobs(tmp_path / "frames", 2)
    store = CaptionStore.open(tmp_path / "store", create=True)
    report, changes = RunReport("run-w"), []
    writer = store.writer("run-w")
    answers = AnswerWriter(writer, report, lambda: PROV, on_change=lambda: changes.append(report.captions))
    answers.answer(ok_job, _valid_answer(ok_job.caption_id))
    failed = Answer(bad_job.caption_id, None, "not json", 1, "stop", 11, 3, 0.1, reason="invalid_json")
    answers.answer(bad_job, failed)
    answers.answer(ok_job, _valid_answer(ok_job.caption_id))  # the same caption id again
    writer.close()
    answers.count_rejected()

    assert (report.captions, report.failures, report.duplicates, report.rejected) == (1, 1, 1, 0)
    assert (report.prompt_tokens, report.completion_tokens) == (30 + 11 + 30, 7 + 3 + 7)
    assert report.image_tokens == 2 * ok_job.image_tokens + bad_job.image_tokens
    assert changes == [1, 1, 1]  # progress after each answer
    con = store.connect()
    assert con.sql("SELECT caption_id, run_id FROM captions").fetchall() == [(ok_job.caption_id, "run-w")]
    checks = con.sql("SELECT DISTINCT caption_id FROM checks").fetchall()
    assert checks == [(ok_job.caption_id,)]
    assert con.sql("SELECT caption_id, reason FROM failures").fetchall() == [
        (bad_job.caption_id, "invalid_json")
    ]
    assert store.done_ids() == {ok_job.caption_id, bad_job.caption_id}


def test_a_frame_listed_twice_is_answered_once_and_counted_once(tmp_path, scripted_engine):
    root = tmp_path / "frames"
    write_frames_jsonl_dataset(
        root, scenarios=("straight", "left_turn"), frames_per_scenario=2, test_scenarios=0
    )
    lines = (root / "frames.jsonl").read_text(encoding="utf-8").splitlines()
    # the first frame again, after the others (its answer is written by then), and the second at once
    (root / "frames.jsonl").write_text("\n".join([*lines, lines[0], lines[1]]) + "\n", encoding="utf-8")
    config = RunConfig(
        dataset="frames-jsonl", root=root, store=tmp_path / "store", engine="scripted", model="s"
    )
    report = run(config)
    assert (report.frames_seen, report.submitted, report.captions, report.duplicates) == (4, 4, 4, 2)
    con = CaptionStore.open(tmp_path / "store").connect()
    assert con.sql("SELECT count(*), count(DISTINCT frame_key) FROM captions").fetchall() == [(4, 4)]
    assert con.sql("SELECT count(*) FROM frames WHERE status = 'queued'").fetchall() == [(4,)]


def _reaches(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for dep in graph[todo.pop()] - seen:
            seen.add(dep)
            todo.append(dep)
    return seen


def test_the_two_executors_never_import_each_other():
    from test_layers import _graph  # every import counted, lazy and type-only ones too

    graph = _graph()
    local, ray = "poutine_label.pipeline.runner", "poutine_label.pipeline.ray_executor"
    assert ray not in _reaches(graph, local) and local not in _reaches(graph, ray)
    assert {local, ray} <= graph["poutine_label.pipeline.executors"]
