"""``bench/gpu_check.py --tiny``: the GPU check's whole path, on the CPU with the tiny model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_tiny_runs_the_pipeline_and_reports_shares() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "bench.gpu_check", "--tiny", "--frames", "4", "--workers", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    events = {line["event"]: line for line in map(json.loads, done.stdout.splitlines())}
    assert list(events) == ["env", "model", "dataset", "warmup", "run", "baseline", "summary"]
    run, baseline, summary = events["run"], events["baseline"], events["summary"]
    assert events["model"]["size"] == "tiny" and events["dataset"]["frames"] == 4
    assert run["status"] == "completed" and run["captions"] + run["failures"] == 4
    assert run["captions_per_s"] > 0 and run["model_generate_calls"] >= 1
    for share in ("share_outside_model_generate", "share_outside_engine_generate"):
        assert 0.0 <= run[share] <= 1.0
    assert run["share_outside_model_generate"] >= run["share_outside_engine_generate"]
    assert baseline["answers"] == 4 and baseline["same_tokens_as_run"] is True
    assert summary["pipeline_efficiency"] > 0 and summary["structured"] == events["env"]["structured"]
    for figures in (run, baseline):
        assert 0.0 < figures["engine_slot_occupancy"] <= 1.0
    assert summary["engine_slot_occupancy"] == run["engine_slot_occupancy"]


def test_slot_meter_counts_at_most_n_slots_after_the_engine_is_up() -> None:
    from bench.gpu_check import SlotMeter

    meter = SlotMeter()
    # 3 requests held from t=0; one released at t=2, the rest at t=4; one more held 5..6.
    meter.events = [(0.0, 3), (2.0, -1), (4.0, -2), (5.0, 1), (6.0, -1)]
    assert meter.busy_slot_s(slots=2) == 2 * 2 + 2 * 2 + 1  # the third waits in the queue
    assert meter.busy_slot_s(slots=4) == 3 * 2 + 2 * 2 + 1
    assert meter.busy_slot_s(slots=2, since=3.0) == 2 * 1 + 1  # the engine was up at t=3
    assert meter.occupancy(slots=2, wall=6.0) == round(9 / 12, 4)
