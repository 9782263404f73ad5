"""Benchmark: what checking every frame against the store's column model costs the feeder.

Run as ``python -m bench.bench_validation``. On WOD-E2E frames (24 views each) it measures, in the
same run on the same frames, the feeder's per-frame work with and without the two checks
(``frames.validate_frame``, which every ``Frame`` runs on construction, and
``columns.validate_job_columns``, which the feeder runs on each prepared job):

* ``frame_checks_us``: microseconds per frame of ``validate_frame``;
* ``job_checks_us``: microseconds per frame of ``validate_job_columns``;
* ``prepare_ms``: milliseconds per frame of the baseline, ``prepare_job`` (decode 24 views to the
  paper's sizes, render the prompt);
* ``overhead``: (frame + job checks) / prepare: the share the checks add to a frame's preparation.

CPU time of this thread, median over every frame of every round. One JSON line per figure.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from poutine_label_wod_e2e import WodE2EReader
from poutine_label_wod_e2e.synthetic import SequenceSpec, write_wod_e2e_dataset

from poutine_label.columns import validate_job_columns
from poutine_label.frames import Frame, validate_frame
from poutine_label.images import ImagePolicy
from poutine_label.pipeline.jobs import prepare_job
from poutine_label.plugins import ReaderOptions

BENCH = "validation"


def _cpu_us(fn) -> float:
    t0 = time.thread_time_ns()
    fn()
    return (time.thread_time_ns() - t0) / 1_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--sequences", type=int, default=2)
    args = parser.parse_args()
    policy = ImagePolicy()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "wod"
        profiles = ("straight", "left_turn", "decelerate")
        specs = tuple(SequenceSpec("training", profiles[i % 3], 0, 60) for i in range(args.sequences))
        write_wod_e2e_dataset(root, sequences=specs)
        reader = WodE2EReader(root, ReaderOptions(cache_dir=Path(tmp) / "cache"))
        frames = [f for f in reader.iter_frames("training") if isinstance(f, Frame)]
        frame_us, job_us, prepare_us = [], [], []
        for _ in range(args.rounds):
            for frame in frames:
                frame_us.append(_cpu_us(lambda f=frame: validate_frame(f)))
                holder = {}
                prepare_us.append(
                    _cpu_us(lambda f=frame, h=holder: h.setdefault("job", prepare_job(f, "id", policy)))
                )
                job = holder["job"]
                job_us.append(_cpu_us(lambda j=job: validate_job_columns(j.key, j.inputs)))
    frame_med, job_med, prep_med = (statistics.median(v) for v in (frame_us, job_us, prepare_us))
    common = {"bench": BENCH, "frames": len(frames), "views_per_frame": len(frames[0].views), "clock": "cpu"}
    for figure, value in (
        ("frame_checks_us", round(frame_med, 1)),
        ("job_checks_us", round(job_med, 1)),
        ("prepare_ms", round(prep_med / 1_000, 2)),
        ("overhead", round((frame_med + job_med) / prep_med, 4)),
    ):
        print(json.dumps({**common, "figure": figure, "value": value}))


if __name__ == "__main__":
    main()
