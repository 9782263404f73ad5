"""``export sft --drop-rejected`` and ``--use-corrections`` honour the reviews; the summary counts them."""

from __future__ import annotations

import shutil

import pytest
from export_fixtures import export, read_jsonl, wod_store

from poutine_label.export.captions import CaptionIndex
from poutine_label.review.records import caption_of, caption_review, corrected_answer, write_review
from poutine_label.store import CaptionStore

FIXED = "REVIEWED: the ego vehicle slows behind a stopped truck and keeps its lane."


@pytest.fixture(scope="module")
def reviewed_store(tmp_path_factory):
    """A copy of the export tests' store with three verdicts: one right, one rejected, one corrected."""
    root = tmp_path_factory.mktemp("reviewed") / "store"
    shutil.copytree(wod_store(tmp_path_factory), root)
    store = CaptionStore.open(root)
    keys = sorted(k for k in CaptionIndex.load(store).by_key if "/training/" in k)
    index = CaptionIndex.load(store).by_key
    right, rejected, corrected = (caption_of(store, index[k]["caption_id"]) for k in keys[:3])
    write_review(store, caption_review(right, reviewer="alice", session_id="s1", verdicts={"speed": "right"}))
    write_review(
        store, caption_review(rejected, reviewer="alice", session_id="s1", verdicts={"command": "wrong"})
    )
    verdicts = {"explanation": "wrong", "speed": "right"}
    answer = caption_review(corrected, reviewer="bob", session_id="s2", verdicts=verdicts).answer
    fixed = corrected_answer(answer, verdicts, explanation=FIXED)
    write_review(
        store,
        caption_review(corrected, reviewer="bob", session_id="s2", verdicts=verdicts, corrected=fixed),
    )
    return store, keys[:3]


def _cot_keys(records: list[dict]) -> set[str]:
    """The frames exported as chain of thought (four turns: the answer's three parts follow the prompt)."""
    return {r["frame_key"] for r in records if len(r["messages"]) > 3}


def _sft(store: CaptionStore, tmp_path_factory, *flags: str) -> tuple[dict, list[dict]]:
    out = tmp_path_factory.mktemp("sft-reviewed")
    summary = export("sft", "--store", str(store.root), "--out", str(out), "--fraction", "1", *flags)
    records = read_jsonl(out / summary["files"][0])
    return summary, records


def test_without_options_the_reviews_change_nothing(reviewed_store, tmp_path_factory):
    store, _ = reviewed_store
    summary, records = _sft(store, tmp_path_factory)
    text = str(records)
    assert summary["reviews"]["reviewed"] == 3 and summary["reviews"]["rejected"] == 2
    assert summary["reviews"]["rejected_dropped"] == 0 and summary["reviews"]["corrections_used"] == 0
    assert FIXED not in text


def test_drop_rejected_leaves_the_rejected_captions_out(reviewed_store, tmp_path_factory):
    store, keys = reviewed_store
    base, base_records = _sft(store, tmp_path_factory)
    summary, records = _sft(store, tmp_path_factory, "--drop-rejected")
    text = str(records)
    assert set(keys) <= _cot_keys(base_records)
    cot = _cot_keys(records)
    assert (
        keys[0] in cot and keys[1] not in cot and keys[2] not in cot
    )  # the rejected: trajectory-only or out
    reviews = summary["reviews"]
    assert reviews["rejected_dropped"] == 2 and reviews["drop_rejected"] is True
    available = base["frames_captioned"]
    assert summary["frames_captioned"] == available - 2
    assert FIXED not in text


def test_use_corrections_trains_on_the_corrected_answer(reviewed_store, tmp_path_factory):
    store, keys = reviewed_store
    flags = ("--drop-rejected", "--use-corrections", "--caption-share", "1")
    summary, records = _sft(store, tmp_path_factory, *flags)
    reviews = summary["reviews"]
    assert reviews["corrected"] == 1 and reviews["corrections_used"] == 1 and reviews["rejected_dropped"] == 1
    fixed = [r for r in records if r["frame_key"] == keys[2]]
    assert len(fixed) == 1 and FIXED in str(fixed[0]["messages"])
    assert str(records).count(FIXED) == 1 and keys[1] not in _cot_keys(records)
