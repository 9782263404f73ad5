"""Executor overhead: the same frames through the same test engine, ``--executor local`` vs ``ray``.

Run from the repository root: ``python -m bench.bench_executors [--frames 640 --slots 64]``. The
frames (``bench_streaming.write_frames``: small shared images, so preparation is cheap) go through
:class:`~poutine_label.synthetic.batch_engine.SimulatedBatchEngine` (a 64-slot continuous-batching
engine with log-normal answer times), registered as the ``simulated`` engine plugin through a
throwaway distribution that the Ray workers import too. Both runs go through ``pipeline.run``:

* ``local``: the feeder in the run's process, the engine in the run's process;
* ``ray``: a local Ray cluster started before the clock (``ray.init``, its start-up is reported
  apart), ``--ray-partitions`` reader tasks, one engine actor (``--engine-actors``), batches of
  ``--ray-batch-size`` frames each drained and flushed before the actor returns it.

Figures, one JSON line each: the wall time of each executor, and ``overhead``: ray's wall time /
local's (what moving the same work into Ray Data costs on one machine: serialising the prompts,
the per-batch drain, the scheduling). Ray's gain is elsewhere: more engines than one process can
hold, on more nodes.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.bench_streaming import SMALL_IMAGES, write_frames
from poutine_label.pipeline import RunConfig, run
from poutine_label.testing.distributions import install_distribution


def register_simulated_engine(site: Path) -> None:
    """``simulated`` = SimulatedBatchEngine, through an entry point every process on ``site`` sees."""
    install_distribution(
        site,
        "poutine-label-bench-engines",
        {"poutine_label.engines": {"simulated": "poutine_label.synthetic.batch_engine:SimulatedBatchEngine"}},
    )


def emit(figure: str, method: str, value: float, unit: str, **extra: Any) -> None:
    line = {"bench": "executors", "figure": figure, "method": method, "value": round(value, 4), "unit": unit}
    print(json.dumps(line | extra), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=640)
    parser.add_argument("--slots", type=int, default=64)
    parser.add_argument("--in-flight", type=int, default=None, help="default: 2 x slots")
    parser.add_argument("--latency-median-s", type=float, default=0.5)
    parser.add_argument("--latency-sigma", type=float, default=0.5)
    parser.add_argument("--ray-partitions", type=int, default=2)
    parser.add_argument("--ray-batch-size", type=int, default=None, help="default: the in-flight bound")
    parser.add_argument("--engine-actors", type=int, default=1)
    parser.add_argument("--ray-cpus", type=int, default=4, help="logical CPUs of the local Ray cluster")
    args = parser.parse_args()
    import ray

    in_flight = args.in_flight or 2 * args.slots
    options = {
        "slots": str(args.slots),
        "latency_median_s": str(args.latency_median_s),
        "latency_sigma": str(args.latency_sigma),
        "preprocess_s": "0.0015",
        "seed": "0",
    }
    params = {
        "frames": args.frames,
        "slots": args.slots,
        "max_in_flight": in_flight,
        "latency_median_s": args.latency_median_s,
        "engine_actors": args.engine_actors,
        "ray_partitions": args.ray_partitions,
        "ray_batch_size": args.ray_batch_size or in_flight,
        "cpu_count": os.cpu_count(),
    }
    walls: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        site = Path(tmp) / "site"
        register_simulated_engine(site)
        dataset = Path(tmp) / "frames"
        write_frames(dataset, args.frames)
        t0 = time.perf_counter()
        path = os.pathsep.join(filter(None, [str(site), os.getcwd(), os.environ.get("PYTHONPATH", "")]))
        ray.init(
            num_cpus=args.ray_cpus,
            include_dashboard=False,
            runtime_env={"env_vars": {"PYTHONPATH": path}},
            logging_level="warning",
            log_to_driver=False,
        )
        ray_start_s = time.perf_counter() - t0
        try:
            for executor in ("local", "ray"):
                config = RunConfig(
                    dataset="frames-jsonl",
                    root=dataset,
                    store=Path(tmp) / executor,
                    engine="simulated",
                    model="simulated-batch",
                    engine_options=options,
                    image_policy=SMALL_IMAGES,
                    max_in_flight=in_flight,
                    workers=0,
                    executor=executor,
                    engine_actors=args.engine_actors,
                    ray_partitions=args.ray_partitions,
                    ray_batch_size=args.ray_batch_size,
                )
                t0 = time.perf_counter()
                report = run(config)
                walls[executor] = time.perf_counter() - t0
                if report.captions != args.frames:
                    raise SystemExit(f"{executor}: {report.captions} captions for {args.frames} frames")
                emit("wall_time", executor, walls[executor], "s", **params)
        finally:
            ray.shutdown()
    emit(
        "overhead",
        "ray_vs_local",
        walls["ray"] / walls["local"],
        "x (wall time)",
        ray_start_s=round(ray_start_s, 2),
        **params,
    )


if __name__ == "__main__":
    main()
