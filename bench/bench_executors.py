"""Executor overhead: the same frames through the same test engine, ``--executor local`` vs ``ray``.

Run from the repository root: ``python -m bench.bench_executors [--frames 640 --slots 64]``. The
frames (``bench_streaming.write_frames``: small shared images, so preparation is cheap) go through
:class:`TracedBatchEngine` (:class:`~poutine_label.synthetic.batch_engine.SimulatedBatchEngine`, a
64-slot continuous-batching engine with log-normal answer times, that also appends every slot
hold to a trace file of its process), registered as the ``simulated`` engine plugin through a
throwaway distribution that the Ray workers import too. Every run goes through ``pipeline.run``,
for 1 and for 2 engine actors (``--actors``):

* ``local``: the feeder and one engine in the run's process, with the same total engine slots and
  in-flight bound as the Ray actors together (2 actors: one engine of 2 x ``--slots``);
* ``ray``: a local Ray cluster started before the clock (``ray.init``, its start-up is reported
  apart), ``--ray-partitions`` reader tasks, ``actors`` engine actors of ``--slots`` slots each,
  each holding ``BATCHES_PER_ACTOR`` batches at once in one engine stream.

Figures, one JSON line each, with an ``actors`` key: ``wall_time`` of each executor, with its
``startup_s`` (from ``run()`` to the engine's first request: for Ray, starting the actors and
the reader tasks' processes, which import the package) and ``steady_s`` (the rest);
``overhead``: ray's ``steady_s`` / local's (what moving the same work into Ray Data costs on one
machine: serialising the prompts, the scheduling; ``with_startup``: the whole wall times' ratio);
``engine_slot_occupancy`` of each executor
(method ``local`` or ``ray``): busy slot-seconds / (all slots x seconds) from the first request's
arrival to the last's, as ``bench_streaming`` measures it (the final drain apart, ``whole_run``).
Ray's gain is elsewhere: more engines than one process can hold, on more nodes.

The default answer time (median 1.5 s, as ``bench_streaming``) keeps the engine slower than the
preparation, as a real run is: 64 slots then need about 38 frames/s, a third of a quiet core. At
0.5 s they need 112 frames/s, a whole core of preparation, and the figures then measure how much
CPU the machine has left (the local executor's own occupancy falls first), not the executor.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, ClassVar

from bench.bench_streaming import SMALL_IMAGES, write_frames
from poutine_label.pipeline import RunConfig, run
from poutine_label.plugins import GenerationRequest, GenerationResult
from poutine_label.plugins.options import PluginOptions
from poutine_label.synthetic.batch_engine import (
    SimulatedBatchEngine,
    SimulatedBatchOptions,
    SlotInterval,
    occupancy,
)
from poutine_label.testing.distributions import install_distribution


class TracedOptions(SimulatedBatchOptions):
    trace_dir: str = ""  # where each engine process appends its slot holds (one JSON line each)


class TracedBatchEngine(SimulatedBatchEngine):
    """The simulated engine, writing each slot hold and arrival to ``trace_dir/<pid>.jsonl`` as it
    happens (a Ray actor's engine is in another process, and may be killed rather than closed)."""

    Options: ClassVar[type[PluginOptions]] = TracedOptions
    options: TracedOptions

    async def agenerate(self, request: GenerationRequest) -> GenerationResult:
        arrived = time.monotonic()  # CLOCK_MONOTONIC: one clock for every process of the machine
        result = await super().agenerate(request)
        hold = next(i for i in reversed(self.intervals) if i.request_id == request.request_id)
        line = {"id": request.request_id, "arrived": arrived, "start": hold.start, "end": hold.end}
        with open(Path(self.options.trace_dir) / f"{os.getpid()}.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(line) + "\n")
        return result


def register_simulated_engine(site: Path) -> None:
    """``simulated`` = TracedBatchEngine, through an entry point every process on ``site`` sees."""
    install_distribution(
        site,
        "poutine-label-bench-engines",
        {"poutine_label.engines": {"simulated": "bench.bench_executors:TracedBatchEngine"}},
    )


def read_trace(trace_dir: Path, slots: int, started: float) -> dict[str, float]:
    """The slot occupancy of every engine that wrote to ``trace_dir``, ``slots`` in all, and the
    start-up of the run that began at ``started`` (``time.monotonic``): until its first request."""
    lines = [json.loads(line) for path in trace_dir.glob("*.jsonl") for line in path.read_text().splitlines()]
    holds = [SlotInterval(x["id"], x["start"], x["end"]) for x in lines]
    first, last = min(x["arrived"] for x in lines), max(x["arrived"] for x in lines)
    return {
        "occupancy": occupancy(holds, slots, first, last),
        "whole_run": occupancy(holds, slots, first, max(x["end"] for x in lines)),
        "engine_s": max(x["end"] for x in lines) - first,
        "startup_s": first - started,
        "requests": len(lines),
    }


def emit(figure: str, method: str, value: float, unit: str, **extra: Any) -> None:
    line = {"bench": "executors", "figure": figure, "method": method, "value": round(value, 4), "unit": unit}
    print(json.dumps(line | extra), flush=True)


def run_once(
    args: argparse.Namespace, tmp: Path, executor: str, actors: int, dataset: Path
) -> dict[str, Any]:
    """One run of every frame; its wall time and its engines' slot occupancy."""
    engines = 1 if executor == "local" else actors
    slots = args.slots * actors // engines  # the same slots in all
    in_flight = (args.in_flight or 2 * args.slots) * actors // engines
    trace = tmp / f"trace-{executor}-{actors}"
    trace.mkdir()
    options = {
        "slots": str(slots),
        "latency_median_s": str(args.latency_median_s),
        "latency_sigma": str(args.latency_sigma),
        "preprocess_s": "0.0015",
        "seed": "0",
        "trace_dir": str(trace),
    }
    config = RunConfig(
        dataset="frames-jsonl",
        root=dataset,
        store=tmp / f"{executor}-{actors}",
        engine="simulated",
        model="simulated-batch",
        engine_options=options,
        image_policy=SMALL_IMAGES,
        max_in_flight=in_flight,
        workers=0,
        executor=executor,
        engine_actors=actors,
        ray_partitions=args.ray_partitions,
        ray_batch_size=args.ray_batch_size,
    )
    t0 = time.monotonic()
    report = run(config)
    wall = time.monotonic() - t0
    if report.captions != args.frames:
        raise SystemExit(f"{executor}: {report.captions} captions for {args.frames} frames")
    figures = read_trace(trace, args.slots * actors, t0)
    return {"wall": wall, "max_in_flight": in_flight, **figures, "steady_s": wall - figures["startup_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=640)
    parser.add_argument("--slots", type=int, default=64, help="slots per engine actor")
    parser.add_argument("--in-flight", type=int, default=None, help="per engine actor; default: 2 x slots")
    parser.add_argument("--latency-median-s", type=float, default=1.5)
    parser.add_argument("--latency-sigma", type=float, default=0.5)
    parser.add_argument("--ray-partitions", type=int, default=2)
    parser.add_argument("--ray-batch-size", type=int, default=None, help="default: a quarter of the bound")
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2], help="engine actor counts")
    parser.add_argument("--ray-cpus", type=int, default=4, help="logical CPUs of the local Ray cluster")
    args = parser.parse_args()
    import ray

    from poutine_label.pipeline.ray_executor import BATCHES_PER_ACTOR, batch_size

    params = {
        "frames": args.frames,
        "slots_per_actor": args.slots,
        "latency_median_s": args.latency_median_s,
        "ray_partitions": args.ray_partitions,
        "batches_per_actor": BATCHES_PER_ACTOR,
        "cpu_count": os.cpu_count(),
        "load_1m": round(os.getloadavg()[0], 2),
    }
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
            for actors in args.actors:
                got = {ex: run_once(args, Path(tmp), ex, actors, dataset) for ex in ("local", "ray")}
                bound = got["ray"]["max_in_flight"]
                batch = batch_size(
                    RunConfig("", Path(), Path(), max_in_flight=bound, ray_batch_size=args.ray_batch_size)
                )
                for executor, figures in got.items():
                    extra = {"actors": actors, "max_in_flight": figures["max_in_flight"], **params}
                    emit(
                        "wall_time",
                        executor,
                        figures["wall"],
                        "s",
                        startup_s=round(figures["startup_s"], 2),
                        steady_s=round(figures["steady_s"], 2),
                        **extra,
                    )
                    emit(
                        "engine_slot_occupancy",
                        executor,
                        figures["occupancy"],
                        "busy slot-s / (slots x s)",
                        whole_run=round(figures["whole_run"], 4),
                        engine_s=round(figures["engine_s"], 2),
                        **extra,
                    )
                emit(
                    "overhead",
                    "ray_vs_local",
                    got["ray"]["steady_s"] / got["local"]["steady_s"],
                    "x (wall time, start-up excluded)",
                    with_startup=round(got["ray"]["wall"] / got["local"]["wall"], 4),
                    ray_pipeline_startup_s=round(got["ray"]["startup_s"], 2),
                    actors=actors,
                    ray_start_s=round(ray_start_s, 2),
                    ray_batch_size=batch,
                    max_in_flight_per_actor=bound,
                    **params,
                )
        finally:
            ray.shutdown()


if __name__ == "__main__":
    main()
