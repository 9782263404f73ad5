"""Engine slot occupancy: the chunked hand-over against the stream, through the real run.

Run from the repository root: ``python -m bench.bench_streaming [--frames 640 --slots 64]``. The
same generated frames-jsonl frames go twice through :class:`~poutine_label.pipeline.CaptionRun`
(feeder in the run's process, answer policy, store writer, audit) into two stores:

* ``chunked_generate``: the engine seen through a ``generate(chunk)``-only wrapper, so the core's
  ``ChunkedStream`` hands it ``--chunk`` requests at a time and waits for the chunk's slowest
  answer (and then for the next chunk's preparation) before the next chunk starts: the run of
  before issue 13;
* ``stream``: the engine itself (an ``AsyncEngine``), every request submitted the moment it is
  prepared while fewer than ``--in-flight`` are in flight, every answer taken as it finishes.

The engine, :class:`~poutine_label.synthetic.batch_engine.SimulatedBatchEngine`, models a
continuous-batching server such as vLLM: one sequential preprocessing lane (``--preprocess-ms`` of
real CPU per request) before a request takes one of ``--slots`` slots, which it holds for a latency
drawn from a seeded log-normal (skewed like answer lengths; fixed per request id, so both methods
ask the same work of it). It records every slot's busy interval.

Figures, one JSON line each:

* ``engine_slot_occupancy`` per method: busy slot-seconds / (slots x seconds) over the window in
  which the run still had frames to hand over (the engine's first request arrival to its last);
  ``whole_run`` also counts the final drain (the last requests finishing), which no method avoids
  and which a real run of 100,000 frames makes negligible;
* ``speedup``: the chunked run's wall time / the stream's.

The stream can only keep the slots busy if the run prepares frames faster than the engine answers
them. The defaults keep a real run's ratio: here the run's one core prepares a frame (at small
image sizes, with its answer written and audited) in about 9 ms of CPU, 2 to 3 times the engine's
pace (64 slots / 1.7 s mean latency = 38 frames/s), as one core preparing WOD-E2E frames (~70 ms
each) is against 64 slots of a 72B model answering in ~10 s. A run starved of CPU (a loaded
machine) is measured as it is: the stream's occupancy then falls with the frames handed over.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from PIL import Image

from poutine_label.images import ImagePolicy
from poutine_label.pipeline import CaptionRun, RunConfig, RunReport
from poutine_label.plugins import Engine, EngineConfig, GenerationRequest, GenerationResult
from poutine_label.synthetic.batch_engine import SimulatedBatchEngine, max_concurrency
from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset

SMALL_IMAGES = ImagePolicy(current_front_pixels=128 * 128, other_max=(64, 64))


class ChunkOnlyEngine(Engine):
    """``engine`` behind the chunk contract alone: the run drives it through ``ChunkedStream``."""

    description = "generate(chunk)-only view of another engine (benchmarks)"

    def __init__(self, engine: Engine) -> None:
        super().__init__(EngineConfig(engine.config.model))  # the options are the wrapped engine's
        self.engine = engine

    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        return self.engine.generate(requests)

    def info(self) -> dict[str, Any]:
        return self.engine.info()

    def close(self) -> None:
        self.engine.close()


# --------------------------------------------------------------------------------------------- runs
def write_frames(root: Path, frames: int) -> None:
    """``frames`` frames-jsonl records (20 per scenario) that share one generated frame's images,
    shrunk to 160 x 100 so that preparing a frame costs the run little CPU (see the module doc)."""
    truth = write_frames_jsonl_dataset(root, scenarios=("straight",), frames_per_scenario=1, test_scenarios=0)
    base = {k: v for k, v in truth.records[0].items() if k != "calibrations"}  # they name the full size
    for view in base["views"]:
        with Image.open(root / view["path"]) as img:
            small = img.resize((160, 100))
        small.save(root / view["path"], quality=90)
    with (root / "frames.jsonl").open("w", encoding="utf-8") as fh:
        for i in range(frames):
            record = {**base, "scenario_id": f"bench-{i // 20:04d}", "frame_index": 10 * (i % 20)}
            fh.write(json.dumps(record) + "\n")


def run_method(
    method: str, dataset: Path, store: Path, options: dict[str, str], max_in_flight: int
) -> tuple[RunReport, SimulatedBatchEngine, float]:
    engine = SimulatedBatchEngine(EngineConfig("simulated-batch", options))
    config = RunConfig(
        dataset="frames-jsonl",
        root=dataset,
        store=store,
        engine="simulated",
        model="simulated-batch",
        image_policy=SMALL_IMAGES,
        max_in_flight=max_in_flight,
    )
    seen: Engine = ChunkOnlyEngine(engine) if method == "chunked_generate" else engine
    t0 = time.perf_counter()
    report = CaptionRun(config, engine=seen).execute()
    return report, engine, time.perf_counter() - t0


def emit(figure: str, method: str, value: float, unit: str, **extra: Any) -> None:
    line = {"bench": "streaming", "figure": figure, "method": method, "value": round(value, 4), "unit": unit}
    print(json.dumps(line | extra), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=640)
    parser.add_argument("--slots", type=int, default=64)
    parser.add_argument(
        "--chunk", type=int, default=64, help="the chunked method's chunk (= its in-flight bound)"
    )
    parser.add_argument("--in-flight", type=int, default=None, help="the stream's bound (default: 2 x slots)")
    parser.add_argument("--latency-median-s", type=float, default=1.5)
    parser.add_argument("--latency-sigma", type=float, default=0.5)
    parser.add_argument("--preprocess-ms", type=float, default=1.5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    options = {
        "slots": str(args.slots),
        "latency_median_s": str(args.latency_median_s),
        "latency_sigma": str(args.latency_sigma),
        "preprocess_s": str(args.preprocess_ms / 1000),
        "seed": str(args.seed),
    }
    bounds = {"chunked_generate": args.chunk, "stream": args.in_flight or 2 * args.slots}
    params = {
        "frames": args.frames,
        "slots": args.slots,
        "latency_median_s": args.latency_median_s,
        "latency_sigma": args.latency_sigma,
        "preprocess_ms": args.preprocess_ms,
    }
    walls: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        dataset = Path(tmp) / "frames"
        write_frames(dataset, args.frames)
        for method, bound in bounds.items():
            report, engine, wall = run_method(method, dataset, Path(tmp) / method, options, bound)
            if report.captions != args.frames:
                raise SystemExit(f"{method}: {report.captions} captions for {args.frames} frames ({report})")
            walls[method] = wall
            start, end = engine.window(drain=True)
            emit(
                "engine_slot_occupancy",
                method,
                engine.occupancy(),
                "busy slot-s / (slots x s)",
                whole_run=round(engine.occupancy(drain=True), 4),
                max_in_flight=bound,
                wall_s=round(wall, 2),
                engine_s=round(end - start, 2),
                most_slots_held=max_concurrency(engine.intervals),
                mean_latency_s=round(
                    sum(i.end - i.start for i in engine.intervals) / len(engine.intervals), 3
                ),
                **params,
            )
    emit(
        "speedup",
        "stream_vs_chunked",
        walls["chunked_generate"] / walls["stream"],
        "x (wall time)",
        chunked_wall_s=round(walls["chunked_generate"], 2),
        stream_wall_s=round(walls["stream"], 2),
        **params,
    )


if __name__ == "__main__":
    main()
