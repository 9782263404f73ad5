"""Caption store: round trip, idempotence, views, format version, atomic parts."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import pyarrow.parquet as pq
import pytest

from poutine_label.errors import StoreError
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore
from poutine_label.store.layout import FORMAT_FILE, FORMAT_VERSION


def caption(cid: str, key: str = "demo/train/s0/0", **over):
    row = {
        "caption_id": cid,
        "frame_key": key,
        "dataset": "demo",
        "split": "train",
        "scenario_id": key.split("/")[2],
        "frame_index": int(key.split("/")[3]),
        **{f"critical_{c}": c == "pedestrian" for c in CRITICAL_OBJECT_CLASSES},
        "yes_classes": ["pedestrian"],
        "explanation": "A pedestrian crosses.",
        "speed": "decelerate",
        "command": "yield",
        "answer_json": "{}",
        "intent": "GO_STRAIGHT",
        "speed_mps": 3.0,
        "past": [[0.0, 0.0]] * 16,
        "future": [[1.0, 0.0]] * 20,
        "preference": [],
        "front_camera": "FRONT",
        "images": [
            {
                "camera": "FRONT",
                "t_s": 0.0,
                "ref": "a.jpg",
                "native_width": 10,
                "native_height": 10,
                "width": 10,
                "height": 10,
                "tokens": 1,
            }
        ],
        "calibrations_json": "{}",
        "model": "m",
        "engine": "scripted",
        "prompt_name": "annotation",
        "prompt_variant": "default",
        "prompt_hash": "b2:p",
        "schema_hash": "b2:s",
        "sampling_json": "{}",
        "image_policy_json": "{}",
        "run_id": "r1",
        "created_at": datetime.now(UTC),
        "attempts": 1,
    }
    row.update(over)
    return row


def test_round_trip_and_views(tmp_path):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1")
    assert w.add("captions", caption("b2:1"))
    assert w.add("captions", caption("b2:2", "demo/train/s0/10"))
    w.add(
        "failures",
        {
            **{
                k: v
                for k, v in caption("b2:3", "demo/train/s1/0").items()
                if k
                in (
                    "caption_id",
                    "frame_key",
                    "dataset",
                    "split",
                    "scenario_id",
                    "frame_index",
                    "model",
                    "run_id",
                    "created_at",
                )
            },
            "reason": "schema",
            "raw_text": "{bad",
        },
    )
    w.close()
    reopened = CaptionStore.open(tmp_path / "s")
    rows = list(reopened.iter_captions())
    assert [r["caption_id"] for r in rows] == ["b2:1", "b2:2"]
    assert rows[0]["future"] == [[1.0, 0.0]] * 20 and rows[0]["critical_pedestrian"] is True
    con = reopened.connect()
    assert con.execute("SELECT count(*) FROM captions").fetchone()[0] == 2
    assert con.execute("SELECT raw_text FROM failures").fetchall() == [("{bad",)]
    assert reopened.done_ids() == {"b2:1", "b2:2", "b2:3"}
    assert [r["caption_id"] for r in reopened.iter_captions(frame_key="demo/train/s0/10")] == ["b2:2"]


def test_writing_the_same_caption_twice_is_a_no_op(tmp_path):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1")
    assert w.add("captions", caption("b2:1"))
    assert not w.add("captions", caption("b2:1"))
    w.close()
    w2 = CaptionStore.open(tmp_path / "s").writer("r2")
    assert not w2.add("captions", caption("b2:1"))
    w2.close()
    assert CaptionStore.open(tmp_path / "s").count("captions") == 1
    assert len(store.parts("captions")) == 1


def test_captions_view_deduplicates_ids_written_by_two_writers(tmp_path):
    # Two shards that did not see each other's parts may both write an id; the view shows it once.
    store = CaptionStore.create(tmp_path / "s")
    writers = [store.writer(run) for run in ("r1", "r2")]  # both open before either flushes
    for run, w in zip(("r1", "r2"), writers, strict=True):
        w.add("captions", caption("b2:same", run_id=run))
        w.close()
    assert len(store.parts("captions")) == 2
    assert store.count("captions") == 1


def test_empty_store_has_all_views(tmp_path):
    store = CaptionStore.create(tmp_path / "s")
    con = store.connect()
    for view in ("captions", "failures", "failure_log", "frames", "runs"):
        assert con.execute(f"SELECT count(*) FROM {view}").fetchone()[0] == 0
    assert "explanation" in [d[0] for d in con.execute("SELECT * FROM captions").description]


def test_parts_are_complete_parquet_files_and_no_temporaries_remain(tmp_path):
    store = CaptionStore.create(tmp_path / "s")
    w = store.writer("r1", flush_rows=2)
    for i in range(5):
        w.add("captions", caption(f"b2:{i}", f"demo/train/s0/{i}"))
    w.close()
    parts = store.parts("captions")
    assert len(parts) == 3
    assert sum(pq.read_metadata(p).num_rows for p in parts) == 5
    assert not list((tmp_path / "s").rglob("*.tmp"))


def test_store_errors_name_the_problem(tmp_path):
    with pytest.raises(StoreError, match="no caption store"):
        CaptionStore.open(tmp_path / "missing")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x").write_text("x")
    with pytest.raises(StoreError, match="not a caption store") as info:
        CaptionStore.open(tmp_path / "other")
    assert "store init --adopt" in info.value.hint
    store = CaptionStore.create(tmp_path / "s")
    meta = json.loads((store.root / FORMAT_FILE).read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    (store.root / FORMAT_FILE).write_text(json.dumps(meta))
    with pytest.raises(StoreError, match="newer") as info:
        CaptionStore.open(store.root)
    assert "upgrade" in info.value.hint
