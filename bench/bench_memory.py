"""Peak memory of a run over N frames against a run over 10 N frames (must be about equal).

Run from the repository root: ``python -m bench.bench_memory [--frames 30]``. Each run is a real
``poutine-label run`` subprocess over a generated frames-jsonl dataset, with one feeder worker and
an engine that answers instantly (the scripted test engine, registered through a throwaway
distribution), so the figure is the pipeline's own memory: reader, feeder queue, writer. The peak
resident set of the main process and of the largest child come from ``getrusage``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from poutine_label.synthetic.frames_jsonl import write_frames_jsonl_dataset
from poutine_label.testing.distributions import FAKE_ENGINE_SOURCE, install_distribution

SCENARIOS = ("straight", "left_turn", "decelerate", "accelerate", "right_turn")


def peak_rss_mib(root: Path, store: Path, site: Path) -> tuple[float, float]:
    """(main process, largest feeder worker) peak RSS in MiB of one run."""
    code = (
        "import resource, runpy, sys, json\n"
        "sys.argv = ['poutine-label'] + sys.argv[1:]\n"
        "try:\n"
        "    runpy.run_module('poutine_label', run_name='__main__')\n"
        "except SystemExit:\n"
        "    pass\n"
        "me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n"
        "print(json.dumps({'self_kib': me, 'children_kib': kids}), file=sys.stderr)\n"
    )
    args = [
        sys.executable,
        "-c",
        code,
        "run",
        "-d",
        "frames-jsonl",
        "--root",
        str(root),
        "--store",
        str(store),
        "-e",
        "scripted",
        "-m",
        "scripted-model",
        "--workers",
        "1",
        "--max-in-flight",
        "8",
        "--log-format",
        "text",
        "--format",
        "json",
    ]
    env = {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    done = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    usage = json.loads(done.stderr.strip().splitlines()[-1])
    return usage["self_kib"] / 1024, usage["children_kib"] / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--frames", type=int, default=30, help="frames of the small run (the large one has 10x)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        site = tmp_path / "site"
        install_distribution(
            site,
            "poutine-label-benchplugins",
            {"poutine_label.engines": {"scripted": "scripted_engine_mod:ScriptedEngine"}},
            {"scripted_engine_mod": FAKE_ENGINE_SOURCE},
        )
        results = {}
        for label, frames in (("small", args.frames), ("large", 10 * args.frames)):
            per = max(1, frames // len(SCENARIOS))
            scenarios = tuple(SCENARIOS[i % len(SCENARIOS)] for i in range(max(1, frames // per)))
            root = tmp_path / label
            truth = write_frames_jsonl_dataset(
                root, scenarios=scenarios, frames_per_scenario=per, test_scenarios=0
            )
            main_mib, child_mib = peak_rss_mib(root, tmp_path / f"{label}-store", site)
            results[label] = (len(truth.records), main_mib, child_mib)
            print(
                json.dumps(
                    {
                        "bench": "memory",
                        "figure": "peak_rss_main_mib",
                        "value": round(main_mib, 1),
                        "unit": "MiB",
                        "run": label,
                        "frames": len(truth.records),
                    }
                ),
                flush=True,
            )
            print(
                json.dumps(
                    {
                        "bench": "memory",
                        "figure": "peak_rss_worker_mib",
                        "value": round(child_mib, 1),
                        "unit": "MiB",
                        "run": label,
                        "frames": len(truth.records),
                    }
                ),
                flush=True,
            )
        ratio = results["large"][1] / results["small"][1]
        print(
            json.dumps(
                {
                    "bench": "memory",
                    "figure": "peak_rss_ratio_10x_frames",
                    "value": round(ratio, 3),
                    "unit": "large/small",
                    "frames": [results["small"][0], results["large"][0]],
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
