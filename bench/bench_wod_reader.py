"""Benchmark: preparing WOD-E2E annotation frames on one core, against full-size decoding.

Run as ``python -m bench.bench_wod_reader``. Prints one JSON line per figure:

* ``prepare_frames_per_s`` for ``method = "dct_scaled"``: the reader's path. Read the three records of a
  frame (CRC-checked, parsed), then decode the 24 views straight to the paper's sizes (current front
  476 x 532 W x H under the 512 x 512 pixel budget, others within 256 x 256) with JPEG DCT scaling;
* ``prepare_frames_per_s`` for ``method = "full_decode_then_resize"``: the baseline, measured in the
  same run on the same frames. The same records are read, every JPEG is decoded at full size and
  then resized to the same target size with the same filter;
* ``speedup``: the ratio (the issue's target is at least 2.5x);
* ``index_scan_records_per_s`` and ``index_open_s``: building the index, and re-opening it from the
  cache.

Frame rates and the speedup are per CPU second of the benchmark's thread (``clock = "cpu"``: what
one core delivers, and robust to other processes on a shared machine), and again per wall-clock
second (the ``*_wall`` figures); each is the median over every frame of every round.

The process is pinned to one core (``os.sched_setaffinity``, before any work starts) and decoding
is single-threaded (Pillow's JPEG decoder is; nothing here uses a thread pool). The dataset is
generated with camera-like texture so that JPEG sizes (``jpeg_kb_mean``) come close to the real
release (~2.27 MB per 8-camera frame, ~280 KB per image): entropy decoding costs the same at any DCT
scale, so flat synthetic images would flatter the draft path. Rounds alternate between the methods.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import PIL
from poutine_label_wod_e2e import WodE2EReader
from poutine_label_wod_e2e.synthetic import SequenceSpec, write_wod_e2e_dataset

from poutine_label.frames import Frame
from poutine_label.images import ImagePolicy, apply_resize
from poutine_label.plugins import ReaderOptions

BENCH = "wod_reader"


def pin_one_core() -> int | None:
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def prepare_frames(
    reader: WodE2EReader, policy: ImagePolicy, *, draft: bool
) -> Iterator[tuple[float, float]]:
    """Prepare every frame (read its records, decode + resize its 24 views); yield (CPU s, wall s) per frame."""
    frames = iter(reader.iter_frames())
    while True:
        cpu, wall = time.thread_time(), time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            return
        if not isinstance(frame, Frame):
            raise RuntimeError(f"unexpected bad input in the benchmark dataset: {frame}")
        current = frame.current_front
        for view in frame.view_order():
            resize = policy.resize_for(is_current_front=view is current)
            img = view.load(resize) if draft else apply_resize(view.load(None), resize)
            assert img.size == resize.output_size(view.width, view.height)
        yield time.thread_time() - cpu, time.perf_counter() - wall


def timed_round(root: Path, cache: Path, policy: ImagePolicy, *, draft: bool) -> list[tuple[float, float]]:
    reader = WodE2EReader(root, ReaderOptions(cache_dir=cache))  # a fresh record cache: records are re-read
    return list(prepare_frames(reader, policy, draft=draft))


def emit(figure: str, value: float, **extra: Any) -> None:
    print(json.dumps({"bench": BENCH, "figure": figure, "value": round(value, 4), **extra}), flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5, help="rounds per method (median reported)")
    parser.add_argument(
        "--sequences", type=int, default=2, help="generated sequences of 31 frames (3 annotation frames each)"
    )
    parser.add_argument("--texture", type=float, default=20.0, help="camera-like detail added to the images")
    parser.add_argument("--quality", type=int, default=90, help="JPEG quality of the generated images")
    parser.add_argument(
        "--dir", type=Path, default=None, help="where to write the dataset (default: a temp folder)"
    )
    args = parser.parse_args(argv)

    core = pin_one_core()
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        root, cache = Path(tmp) / "download", Path(tmp) / "cache"
        specs = tuple(SequenceSpec("training", "straight", 0, 30) for _ in range(args.sequences))
        truth = write_wod_e2e_dataset(
            root,
            sequences=specs,
            shards_per_split={"training": 1},
            texture=args.texture,
            quality=args.quality,
        )
        jpeg_kb = statistics.mean(r.length for r in truth.records.values()) / 8 / 1024
        common = {
            "unit": "frames/s",
            "cores": 1,
            "pinned_core": core,
            "images_per_frame": 24,
            "jpeg_kb_mean": round(jpeg_kb, 1),
            "record_mb_mean": round(jpeg_kb * 8 / 1024, 2),
            "python": platform.python_version(),
            "pillow": PIL.__version__,
        }

        WodE2EReader(root, ReaderOptions(cache_dir=Path(tmp) / "warm-up")).index()  # imports, page cache
        start = time.perf_counter()
        WodE2EReader(root, ReaderOptions(cache_dir=cache)).index()
        scan_s = time.perf_counter() - start
        start = time.perf_counter()
        WodE2EReader(root, ReaderOptions(cache_dir=cache)).index()
        open_s = time.perf_counter() - start

        policy = ImagePolicy()
        timed_round(root, cache, policy, draft=True)  # warm the page cache and the imports
        samples: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
        for _ in range(args.rounds):
            for draft in (True, False):
                samples[draft].extend(timed_round(root, cache, policy, draft=draft))
        rates = {}
        for draft, method in ((True, "dct_scaled"), (False, "full_decode_then_resize")):
            cpu = 1.0 / statistics.median(c for c, _ in samples[draft])
            wall = 1.0 / statistics.median(w for _, w in samples[draft])
            rates[draft] = (cpu, wall)
            emit(
                "prepare_frames_per_s", cpu, method=method, clock="cpu", samples=len(samples[draft]), **common
            )
            emit(
                "prepare_frames_per_s_wall",
                wall,
                method=method,
                clock="wall",
                samples=len(samples[draft]),
                **common,
            )
        emit(
            "speedup",
            rates[True][0] / rates[False][0],
            unit="x",
            clock="cpu",
            baseline="full_decode_then_resize",
            target=2.5,
        )
        emit(
            "speedup_wall",
            rates[True][1] / rates[False][1],
            unit="x",
            clock="wall",
            baseline="full_decode_then_resize",
            target=2.5,
        )
        emit(
            "index_scan_records_per_s",
            len(truth.records) / scan_s,
            unit="records/s",
            records=len(truth.records),
            cores=1,
        )
        emit("index_open_s", open_s, unit="s", records=len(truth.records), cores=1)


if __name__ == "__main__":
    main()
