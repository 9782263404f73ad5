"""The SFT export over the native-rate pool: speed, and memory flat in the dataset's size.

Run from the repository root: ``python -m bench.bench_export [--sequences 2] [--seconds 10]``.
Generated WOD-E2E training sequences at 10 Hz (real TFRecord shards, 8 JPEG cameras per record)
are exported with ``export sft`` (no store: trajectory-only samples, the same walk and images as
with captions) in subprocesses, so each figure is one process's own:

* ``pool_frames_per_s``: frames of the native-rate pool walked per second with the paper's WOD-E2E
  fraction (0.2), against the same export restricted to the 1 Hz annotation grid of before
  (``--reader-opt`` cannot express that, so the baseline opens the reader at ``stride_s`` 1.0 in
  annotation mode through the library): the pool has 10x the frames, and the figure says what
  walking them costs;
* ``samples_per_s`` for both;
* ``peak_rss_ratio_4x_sequences``: peak resident set of the export over 4x the sequences / over
  the base set (flat memory: about 1).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from poutine_label_wod_e2e.synthetic import SequenceSpec, write_wod_e2e_dataset

PROFILES = ("straight", "left_turn", "decelerate", "accelerate", "right_turn")

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
from poutine_label.export import export_sft
from poutine_label.export.source import DatasetSpec

root, out, mode = sys.argv[1:4]
spec = DatasetSpec("wod-e2e", Path(root))
if mode == "grid":  # the 1 Hz annotation grid, every frame selected: the pool of before
    object.__setattr__(spec, "open_training_pool", lambda max_size: (spec.open(max_size, stride_s=1.0), 1.0))
t0 = time.perf_counter()
summary = export_sft(Path(out), spec, None, format="swift", fraction=0.2 if mode == "native" else 1.0)
elapsed = time.perf_counter() - t0
d = summary["datasets"]["wod-e2e"]
print(json.dumps({"elapsed_s": elapsed, "pool": d["pool_frames"], "samples": summary["samples"],
                  "images": summary["images"],
                  "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def export(root: Path, out: Path, mode: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", CHILD, str(root), str(out), mode],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ},
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def line(figure: str, value: float, unit: str, **extra) -> None:
    print(
        json.dumps({"bench": "export", "figure": figure, "value": value, "unit": unit, **extra}), flush=True
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sequences", type=int, default=2, help="training sequences of the base set")
    parser.add_argument("--seconds", type=int, default=10, help="length of each sequence")
    args = parser.parse_args()
    frames = 10 * args.seconds
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        os.environ.setdefault("POUTINE_LABEL_CACHE", str(tmp_path / "cache"))
        roots = {}
        for label, n in (("base", args.sequences), ("4x", 4 * args.sequences)):
            specs = tuple(
                SequenceSpec("training", PROFILES[i % len(PROFILES)], 0, frames - 1) for i in range(n)
            )
            roots[label] = write_wod_e2e_dataset(tmp_path / label, sequences=specs, seed=n).root
        native = export(roots["base"], tmp_path / "out-native", "native")
        grid = export(roots["base"], tmp_path / "out-grid", "grid")
        for name, r in (("native_pool", native), ("annotation_grid_baseline", grid)):
            line(
                "pool_frames_per_s",
                round(r["pool"] / r["elapsed_s"], 1),
                "frames/s",
                method=name,
                pool=r["pool"],
            )
            line(
                "samples_per_s",
                round(r["samples"] / r["elapsed_s"], 1),
                "samples/s",
                method=name,
                samples=r["samples"],
                images=r["images"],
            )
        big = export(roots["4x"], tmp_path / "out-4x", "native")
        line(
            "peak_rss_ratio_4x_sequences",
            round(big["rss_kib"] / native["rss_kib"], 3),
            "4x/base",
            rss_mib=[round(native["rss_kib"] / 1024, 1), round(big["rss_kib"] / 1024, 1)],
            pool=[native["pool"], big["pool"]],
        )


if __name__ == "__main__":
    main()
