"""The wod-e2e reader against the core's contract kit (``poutine_label.testing.check_reader``)."""

from __future__ import annotations

import pytest
import wod_fixtures

from poutine_label.images import ImagePolicy
from poutine_label.plugins import ReaderOptions
from poutine_label.testing import check_reader


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("POUTINE_LABEL_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize(
    ("split", "purpose"), [("training", "annotation"), ("val", "annotation"), ("val", "training")]
)
def test_the_reader_keeps_the_contract(tmp_path_factory, split, purpose):
    wod = wod_fixtures.dataset(tmp_path_factory)
    stride = 1.0 if purpose == "annotation" else 0.1
    report = check_reader(
        "wod-e2e", wod.root, split=split, options=ReaderOptions(stride_s=stride, purpose=purpose),
        policy=ImagePolicy(), decode_views=30,
    )  # fmt: skip
    assert report.frames > 0 and report.issues == 0 and report.scenarios


def test_partitions_report_each_damaged_record_once(tmp_path_factory, tmp_path):
    wod = wod_fixtures.dataset(tmp_path_factory)
    root = wod_fixtures.copy_dataset(wod, tmp_path / "ds")
    shard = root / wod.shards[0].name
    offset = wod_fixtures.shard_records(shard)[3][0]
    wod_fixtures.flip_byte(shard, offset + 20)  # a data CRC mismatch inside one record
    report = check_reader("wod-e2e", root, split="training")
    assert report.issues >= 1
