"""Benchmark of the CoVLA reader: video decoding rate, decode ratio, prepared annotation frames.

Run as ``python -m bench.bench_covla_reader`` (options: ``--clips``, ``--duration-s``, ``--root``
to reuse a generated or real release). Prints one JSON line per figure:

* ``decode_fps``: video frames decoded per second by the reader's single pass over a clip (all
  frames, the kept ones converted to the paper's sizes on the way);
* ``decode_ratio``: frames decoded / frames in the clips: 1.0 means each frame was decoded exactly
  once (no seeking, no second pass);
* ``prepared_fps``: annotation frames per second through ``iter_frames`` and
  ``render_annotation_prompt`` (states parsing, trajectory chaining, decoding, image preparation).

Each figure has a baseline line (``method: "seek_per_frame"``) measured in the same run: the
common approach of seeking to every needed frame (``get_batch``-style random access), which
decodes from the previous keyframe for each of them.

The clips are the synthetic generator's (1928 x 1208 H.264, 20 fps, a scrolling rendered scene):
their pictures are simpler than real dash-cam video, so real clips decode slower.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from poutine_label.frames import Frame
from poutine_label.images import ImagePolicy
from poutine_label.plugins import ReaderOptions, open_reader
from poutine_label.prompts import render_annotation_prompt


def _emit(figure: str, value: float, unit: str, **context: object) -> None:
    print(
        json.dumps(
            {"bench": "covla_reader", "figure": figure, "value": round(value, 4), "unit": unit, **context}
        )
    )


def run(root: Path, repeats: int) -> None:
    context = {"cpu_count": os.cpu_count()}
    best_prepared = 0.0
    for _ in range(repeats):
        reader = open_reader("covla", root, ReaderOptions(image_policy=ImagePolicy()))
        started = time.perf_counter()
        prepared = issues = 0
        for item in reader.iter_frames():
            if isinstance(item, Frame):
                render_annotation_prompt(item, ImagePolicy())
                prepared += 1
            else:
                issues += 1
        elapsed = time.perf_counter() - started
        best_prepared = max(best_prepared, prepared / elapsed)
    stats = reader.decode_stats
    context |= {
        "clips": stats.clips,
        "clip_frames": stats.frames_in_clips,
        "annotation_frames": prepared,
        "issues": issues,
    }
    _emit("decode_fps", stats.frames_decoded / stats.seconds, "frames/s", method="single_pass", **context)
    _emit(
        "decode_ratio",
        stats.frames_decoded / max(1, stats.frames_in_clips),
        "decoded/frames",
        method="single_pass",
        **context,
    )
    _emit(
        "prepared_fps", best_prepared, "annotation frames/s", method="single_pass", repeats=repeats, **context
    )
    seek_baseline(root, context)


def seek_baseline(root: Path, context: dict[str, object]) -> None:
    """Seek to each needed frame and decode forward to it (the usual random-access path)."""
    import av

    from poutine_label.images import apply_resize

    policy = ImagePolicy()
    needed: dict[Path, dict[int, bool]] = {}  # video -> frame index -> is it some frame's current front
    frames = 0
    for item in open_reader("covla", root, ReaderOptions(image_policy=policy)).iter_frames():
        if not isinstance(item, Frame):
            continue
        frames += 1
        for view in item.views:
            rel, _, fragment = view.source.ref.partition("#")
            index = int(fragment.split("=", 1)[1])
            current = needed.setdefault(root / rel, {}).get(index, False)
            needed[root / rel][index] = current or view.t_s == 0.0
    decoded = total = 0
    started = time.perf_counter()
    for video, indices in needed.items():
        with av.open(str(video)) as container:
            stream = container.streams.video[0]
            fps = float(stream.average_rate)
            total += stream.frames
            for index, is_current in sorted(indices.items()):
                target_pts = round(index / fps / stream.time_base)
                container.seek(target_pts, stream=stream, backward=True, any_frame=False)
                for frame in container.decode(stream):
                    decoded += 1
                    if frame.pts is not None and frame.pts >= target_pts:
                        apply_resize(frame.to_image(), policy.resize_for(is_current_front=is_current))
                        break
    elapsed = time.perf_counter() - started
    needed_frames = sum(len(v) for v in needed.values())
    _emit("decode_fps", decoded / elapsed, "frames/s", method="seek_per_frame", **context)
    _emit(
        "decode_ratio",
        decoded / max(1, total),
        "decoded/frames",
        method="seek_per_frame",
        needed_frames=needed_frames,
        **context,
    )
    _emit(
        "prepared_fps",
        frames / elapsed,
        "annotation frames/s",
        method="seek_per_frame",
        note="decoding only: no states parsing or prompt rendering",
        **context,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, help="an existing CoVLA release (default: generate one)")
    parser.add_argument("--clips", type=int, default=2, help="clips to generate (default 2)")
    parser.add_argument("--duration-s", type=float, default=30.0, help="generated clip length (default 30 s)")
    parser.add_argument(
        "--repeats",
        type=int,
        default=2,
        help="passes over the data: prepared_fps is the best one, the decode figures the last",
    )
    args = parser.parse_args(argv)
    if args.root is not None:
        run(args.root, args.repeats)
        return
    from poutine_label_covla.synthetic import SCENARIOS, write_covla_dataset

    scenarios = tuple(list(SCENARIOS)[i % len(SCENARIOS)] for i in range(args.clips))
    with tempfile.TemporaryDirectory(prefix="bench-covla-") as tmp:
        write_covla_dataset(Path(tmp), scenarios=scenarios, duration_s=args.duration_s)
        run(Path(tmp), args.repeats)


if __name__ == "__main__":
    main()
