"""The compact id set a resume reads (``store/idset.py``) and the store methods that build it."""

from __future__ import annotations

import hashlib
import pickle

import pyarrow as pa
import pytest
from test_store import caption

from poutine_label.store import CaptionStore, IdSet
from poutine_label.store.idset import DIGEST_BYTES, digest_of
from poutine_label.store.tables import REASON_ENGINE


def b2(text: str) -> str:
    return "b2:" + hashlib.blake2b(text.encode(), digest_size=32).hexdigest()


ODD = ["b2:1", "b2:good", "", "plain", "b2:" + "A" * 64, "b2:" + "0" * 63 + "g", "b2:" + "0" * 65, "é" * 67]


def test_b2_ids_are_hits_and_other_b2_ids_misses():
    stored = [b2(f"in-{i}") for i in range(5000)]
    ids = IdSet.from_arrow([pa.array(stored[:1234]), pa.chunked_array([stored[1234:3000], stored[3000:]])])
    assert len(ids) == 5000
    assert all(cid in ids for cid in stored)
    assert not any(b2(f"out-{i}") in ids for i in range(5000))
    window = IdSet.from_arrow([pa.array(stored).slice(10, 20)])  # an array with an offset
    assert len(window) == 20 and all(cid in window for cid in stored[10:30])
    assert stored[9] not in window and stored[30] not in window


def test_ids_of_another_shape_are_kept_exactly():
    ids = IdSet.from_arrow([pa.array([*ODD, None, b2("x")])])
    assert len(ids) == len(ODD) + 1  # a null is no id
    assert all(cid in ids for cid in ODD)
    for near in ("b2:2", "b2:goo", "b2:" + "a" * 64, "b2:" + "0" * 63 + "h", "plain ", None, 3):
        assert near not in ids


def test_only_the_first_128_bits_of_a_b2_digest_are_kept():
    # two ids that differ past their first 16 bytes are one id to the set: the documented truncation
    first, second = "b2:" + "ab" * 16 + "00" * 16, "b2:" + "ab" * 16 + "ff" * 16
    assert digest_of(first) == digest_of(second) == bytes.fromhex("ab" * DIGEST_BYTES)
    ids = IdSet.from_arrow([pa.array([first])])
    assert second in ids and "b2:" + "ab" * 15 + "ac" + "00" * 16 not in ids


def test_trailing_zero_bytes_and_duplicates():
    zeros = ["b2:" + "00" * 32, "b2:" + "01" + "00" * 31, "b2:" + "00" * 15 + "01" + "00" * 16]
    ids = IdSet.from_arrow([pa.array(zeros + zeros[:2])])  # written twice: counted once
    assert len(ids) == 3 and all(cid in ids for cid in zeros)
    assert "b2:" + "00" * 15 + "02" + "00" * 16 not in ids and "b2:" + "02" + "00" * 31 not in ids


def test_add_union_and_comparison_with_a_set():
    ids = IdSet.from_arrow([pa.array([b2("a"), "b2:odd"])])
    assert b2("b") not in ids
    ids.add(b2("b"))
    ids.add(b2("a"))  # already there
    ids.add("also-odd")
    assert len(ids) == 4 and b2("b") in ids and "also-odd" in ids
    assert ids == {b2("a"), b2("b"), "b2:odd", "also-odd"} == ids
    assert ids != {b2("a"), b2("b"), "b2:odd", "other"}
    assert {b2("a"), b2("c"), "b2:odd"} & ids == {b2("a"), "b2:odd"}
    union = ids | IdSet([b2("c"), "b2:odd"])
    assert len(union) == 5 and all(cid in union for cid in (b2("a"), b2("b"), b2("c"), "also-odd"))
    assert IdSet() == set() and len(IdSet()) == 0 and b2("a") not in IdSet()


def test_pickling_round_trip_keeps_the_added_ids():
    ids = IdSet.from_arrow([pa.array([b2(str(i)) for i in range(100)])])
    ids.add(b2("late"))
    ids.add("b2:odd")
    back = pickle.loads(pickle.dumps(ids))
    assert back == ids and len(back) == 102 and b2("late") in back and "b2:odd" in back
    assert len(pickle.dumps(ids)) < 100 * 40  # its 16-byte digests, not 67-character strings


FAILURE_COLUMNS = ("caption_id", "frame_key", "dataset", "split", "scenario_id", "frame_index", "model")


def failure(cid: str, reason: str | None) -> dict:
    row = {k: v for k, v in caption(cid).items() if k in (*FAILURE_COLUMNS, "run_id", "created_at")}
    return row | {"reason": reason, "raw_text": "{bad"}


def test_done_ids_are_read_in_batches_across_many_parts(tmp_path, monkeypatch):
    monkeypatch.setattr("poutine_label.store.ID_BATCH_ROWS", 5)
    store = CaptionStore.create(tmp_path / "store")
    captions = [b2(f"caption-{i}") for i in range(60)]
    writer = store.writer("run-1", flush_rows=7)
    writer.add_many("captions", [caption(cid) for cid in captions])
    writer.add_many("failures", [failure(b2(f"bad-{i}"), "invalid_json") for i in range(9)])
    writer.add_many("failures", [failure(b2(f"down-{i}"), REASON_ENGINE) for i in range(4)])
    writer.add("failures", failure("b2:odd", "schema"))
    writer.close()
    assert len(store.parts("captions")) > 5  # many parts, many batches
    done = store.done_ids()
    assert isinstance(done, IdSet) and len(done) == 60 + 9 + 1
    assert all(cid in done for cid in captions) and b2("bad-3") in done and "b2:odd" in done
    assert b2("down-0") not in done and b2("caption-60") not in done
    assert store.caption_ids() == set(captions)
    assert len(store.failure_ids()) == 10 and b2("down-0") not in store.failure_ids()
    everything = store.failure_ids(final_only=False)
    assert len(everything) == 14 and b2("down-0") in everything
    # the writer of a next run drops a caption the store holds (its known ids are an IdSet too)
    writer = store.writer("run-2")
    assert not writer.add("captions", caption(captions[7]))
    assert writer.add("captions", caption(b2("new"))) and not writer.add("captions", caption(b2("new")))
    writer.close()
    assert writer.duplicates == 2 and b2("new") in store.caption_ids()


@pytest.mark.parametrize("table", ["captions", "failures"])
def test_an_empty_table_gives_an_empty_set(tmp_path, table):
    store = CaptionStore.create(tmp_path / "store")
    assert len(store.done_ids()) == 0 and store.caption_ids() == set() and store.failure_ids() == set()
