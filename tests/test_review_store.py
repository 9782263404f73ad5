"""Reviews are data in the store: append-only parts, a strict model on the way in and out, views."""

from __future__ import annotations

import json

import pytest
from review_fixtures import answer, review
from typer.testing import CliRunner

from poutine_label.cli.main import app
from poutine_label.errors import StoreError
from poutine_label.review.records import corrected_answer, load_reviews, review_row, write_review
from poutine_label.store import CaptionStore
from poutine_label.store.writer import StoreWriter


def test_each_verdict_is_its_own_part_and_the_view_shows_the_latest(tmp_path):
    store = CaptionStore.create(tmp_path / "store")
    first = write_review(store, review("b2:c1", "alice", 0, verdicts={"speed": "wrong"}))
    second = write_review(
        store, review("b2:c1", "alice", 5, verdicts={"speed": "right"}, note="on second look")
    )
    write_review(store, review("b2:c1", "bob", 1, verdicts={"command": "wrong"}))
    assert first != second and first.parent == second.parent == tmp_path / "store/reviews/review-test-alice"
    assert all(p.is_file() for p in (first, second))
    latest = {(r.reviewer, r.caption_id): r for r in load_reviews(store)}
    assert len(latest) == 2
    assert latest["alice", "b2:c1"].verdicts == {"speed": "right"}
    assert latest["alice", "b2:c1"].note == "on second look"
    assert len(load_reviews(store, every=True)) == 3
    con = store.connect()
    assert con.execute("SELECT count(*) FROM review_log").fetchone()[0] == 3
    assert con.execute("SELECT verdict_command FROM reviews WHERE reviewer = 'bob'").fetchone()[0] == "wrong"


def test_store_check_counts_reviews_and_refuses_a_part_of_another_schema(tmp_path):
    store = CaptionStore.create(tmp_path / "store")
    write_review(store, review("b2:c1", "alice"))
    runner = CliRunner()
    out = runner.invoke(app, ["store", "check", "--store", str(store.root)])
    report = json.loads(out.stdout)
    assert report["rows"]["reviews"] == 1 and report["ok"], out.output
    import pyarrow as pa
    import pyarrow.parquet as pq

    bad = store.root / "reviews/review-x/part-000000.parquet"
    bad.parent.mkdir()
    pq.write_table(pa.table({"review_id": [1]}), bad)
    out = runner.invoke(app, ["store", "check", "--store", str(store.root)])
    assert out.exit_code != 0 and "reviews/review-x/part-000000.parquet" in out.stdout


def test_a_stored_row_the_model_refuses_is_an_error_naming_the_review(tmp_path):
    store = CaptionStore.create(tmp_path / "store")
    row = review_row(review("b2:c9", "alice"))
    row["verdict_speed"] = "maybe"
    writer = StoreWriter(store.root, "review-hostile", store_id=store.store_id)
    writer.add("reviews", row)
    writer.close()
    with pytest.raises(StoreError, match=r"review b2:.* of caption b2:c9 refused: verdicts.speed"):
        load_reviews(store)


def test_a_reviewer_name_and_unknown_parts_are_checked():
    with pytest.raises(ValueError, match="reviewer"):
        review("b2:c1", "<script>")
    with pytest.raises(ValueError, match="unknown answer part 'colour'"):
        review("b2:c1", "alice", verdicts={"colour": "wrong"})
    with pytest.raises(ValueError, match="verdicts"):
        review("b2:c1", "alice", verdicts={"speed": "yes"})


def test_the_corrected_answer_flips_wrong_classes_and_takes_given_labels():
    given = answer(yes=("pedestrian",), speed="keep", command="straight")
    fixed = corrected_answer(
        given,
        {"pedestrian": "wrong", "cyclist": "wrong", "speed": "wrong", "command": "right"},
        speed="decelerate",
    )
    assert fixed is not None
    assert fixed.critical_objects.pedestrian == "no" and fixed.critical_objects.cyclist == "yes"
    assert fixed.meta_behaviour.speed == "decelerate" and fixed.meta_behaviour.command == "straight"
    # a wrong speed without the right one says nothing of the truth: no corrected answer
    assert corrected_answer(given, {"speed": "wrong"}) is None
    assert corrected_answer(given, {"speed": "right"}) is None
    with pytest.raises(ValueError, match="not a valid answer"):
        corrected_answer(given, {"speed": "wrong"}, speed="warp")
