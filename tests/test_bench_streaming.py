"""The streaming benchmark's simulated engine: its slot accounting, its answers, its figures.

No timing is asserted: the accounting is checked on hand-made intervals, and the engine's real
intervals only for what holds however slow the machine is (one per request, never more slots
held than it has, occupancy within (0, 1]).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from poutine_label.answers import validate_answer
from poutine_label.errors import ConfigError
from poutine_label.plugins import EngineConfig, GenerationRequest, SamplingParams
from poutine_label.plugins.streaming import AsyncStream
from poutine_label.synthetic.batch_engine import (
    SimulatedBatchEngine,
    SlotInterval,
    max_concurrency,
    occupancy,
)

ROOT = Path(__file__).resolve().parents[1]


def engine(**options: str) -> SimulatedBatchEngine:
    base = {"slots": "2", "latency_median_s": "0.01", "latency_sigma": "0", "preprocess_s": "0"}
    return SimulatedBatchEngine(EngineConfig("sim", base | options))


def request(i: int) -> GenerationRequest:
    return GenerationRequest(f"r{i}", [{"role": "user", "content": "x"}], SamplingParams())


def test_occupancy_counts_busy_slot_seconds_inside_the_window() -> None:
    # 2 slots over [0, 4]: slot A busy 0..4, slot B busy 1..2 and 3..4 -> 6 of 8 slot-seconds.
    intervals = [SlotInterval("a", 0, 4), SlotInterval("b", 1, 2), SlotInterval("c", 3, 4)]
    assert occupancy(intervals, 2, 0, 4) == pytest.approx(6 / 8)
    # A window clips the intervals: [1, 2] has both slots busy.
    assert occupancy(intervals, 2, 1, 2) == pytest.approx(1.0)
    # 4 slots over the same work: half as busy.
    assert occupancy(intervals, 4, 0, 4) == pytest.approx(6 / 16)
    with pytest.raises(ValueError, match="empty window"):
        occupancy(intervals, 2, 3, 3)


def test_max_concurrency_frees_a_slot_released_at_the_instant_of_a_take() -> None:
    assert max_concurrency([SlotInterval("a", 0, 1), SlotInterval("b", 1, 2)]) == 1
    assert max_concurrency([SlotInterval("a", 0, 2), SlotInterval("b", 1, 3), SlotInterval("c", 1.5, 4)]) == 3
    assert max_concurrency([]) == 0


def test_latency_is_fixed_per_request_id_and_skewed() -> None:
    a, b = (
        engine(latency_sigma="0.5", latency_median_s="1"),
        engine(latency_sigma="0.5", latency_median_s="1"),
    )
    assert a.latency_for("r1") == b.latency_for("r1")
    assert a.latency_for("r1") != a.latency_for("r2")
    assert engine(latency_sigma="0.5", seed="1").latency_for("r1") != engine(latency_sigma="0.5").latency_for(
        "r1"
    )
    draws = [a.latency_for(f"r{i}") for i in range(2000)]
    assert statistics.median(draws) == pytest.approx(1.0, rel=0.05)
    assert statistics.mean(draws) > 1.05 * statistics.median(draws)  # a long right tail
    assert engine(latency_sigma="0").latency_for("r1") == pytest.approx(0.01)


def test_bad_options_are_refused() -> None:
    with pytest.raises(ConfigError, match="engine SimulatedBatchEngine: option slots='0' must be >= 1"):
        engine(slots="0")


def test_every_request_holds_one_slot_and_never_more_than_the_slots() -> None:
    sim = engine(preprocess_s="0.001")
    try:
        results = sim.generate([request(i) for i in range(7)])
    finally:
        sim.close()
    assert [r.request_id for r in results] == [f"r{i}" for i in range(7)]
    for result in results:
        assert result.error is None
        assert validate_answer(result.text, result.finish_reason).ok
    assert sorted(i.request_id for i in sim.intervals) == sorted(f"r{i}" for i in range(7))
    assert all(i.end > i.start for i in sim.intervals)
    assert 1 <= max_concurrency(sim.intervals) <= 2
    assert len(sim.arrivals) == 7
    # Every request arrives before it takes a slot; the window runs from the first arrival.
    first, last_release = sim.window(drain=True)
    assert first <= min(i.start for i in sim.intervals)
    assert last_release == max(i.end for i in sim.intervals)
    assert 0 < sim.occupancy(drain=True) <= 1


def test_the_window_ends_at_the_last_arrival_or_after_the_drain() -> None:
    sim = engine()
    sim.arrivals = [0.0, 0.5, 2.0]
    sim.intervals = [SlotInterval("a", 0.0, 2.0), SlotInterval("b", 0.5, 1.5), SlotInterval("c", 2.0, 4.0)]
    assert sim.window() == (0.0, 2.0)
    assert sim.occupancy() == pytest.approx(3.0 / 4.0)  # 2 slots x 2 s, 3 slot-seconds busy
    assert sim.window(drain=True) == (0.0, 4.0)
    assert sim.occupancy(drain=True) == pytest.approx(5.0 / 8.0)


def test_the_engine_streams_and_keeps_its_record_across_streams() -> None:
    sim = engine()
    try:
        for round_ in range(2):
            stream = sim.stream(8)
            assert isinstance(stream, AsyncStream)
            for i in range(3):
                stream.submit(request(10 * round_ + i))
            got = []
            while stream.in_flight:
                got += stream.collect(5)
            stream.close()
            assert sorted(r.request_id for r in got) == sorted(f"r{10 * round_ + i}" for i in range(3))
    finally:
        sim.close()
    assert len(sim.intervals) == 6
    assert sim.default_in_flight() == 4


def test_an_engine_that_answered_nothing_has_no_window() -> None:
    sim = engine()
    with pytest.raises(ValueError, match="answered nothing"):
        sim.occupancy()
    sim.close()


@pytest.mark.slow
def test_the_bench_prints_both_methods_and_the_speedup_through_real_runs() -> None:
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "bench.bench_streaming",
            *("--frames", "12", "--slots", "2", "--chunk", "4"),
            *("--latency-median-s", "0.02", "--preprocess-ms", "0.1"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert [(d["figure"], d["method"]) for d in lines] == [
        ("engine_slot_occupancy", "chunked_generate"),
        ("engine_slot_occupancy", "stream"),
        ("speedup", "stream_vs_chunked"),
    ]
    chunked, stream, speedup = lines
    assert chunked["max_in_flight"] == 4 and stream["max_in_flight"] == 4
    for d in (chunked, stream):
        assert 0 < d["value"] <= 1 and 0 < d["whole_run"] <= 1
        assert d["most_slots_held"] <= 2
    assert speedup["value"] > 0
