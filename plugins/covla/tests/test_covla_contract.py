"""The covla reader against the core's contract kit (``poutine_label.testing.check_reader``)."""

from __future__ import annotations

import pytest
from poutine_label_covla.synthetic import write_covla_dataset

from poutine_label.images import ImagePolicy
from poutine_label.plugins import ReaderOptions
from poutine_label.testing import check_reader


@pytest.mark.parametrize(
    ("layout", "purpose"), [("full", "annotation"), ("full", "training"), ("mini", "annotation")]
)
def test_the_reader_keeps_the_contract(tmp_path, layout, purpose):
    truth = write_covla_dataset(tmp_path / layout, layout=layout)
    stride = 1.0 if purpose == "annotation" else 0.25  # the training pool is denser
    report = check_reader(
        "covla", truth.root, options=ReaderOptions(stride_s=stride, purpose=purpose), policy=ImagePolicy()
    )
    assert report.frames > 0 and report.issues == 0
    assert report.scenarios == len(truth.clips)  # the clips, listed from their files


def test_partitions_report_a_damaged_clip_once(tmp_path):
    truth = write_covla_dataset(tmp_path / "full")
    states = sorted((truth.root / "states").glob("*.jsonl"))
    states[0].write_text("{not json\n", encoding="utf-8")
    report = check_reader("covla", truth.root)  # the kit checks every issue comes exactly once
    assert report.issues >= 1 and report.scenarios == len(truth.clips)
