"""The two exports: SFT samples as the paper trains them, and GRPO prompts with RFS references.

Both walk a dataset scenario by scenario (:mod:`~poutine_label.export.source`), build neutral
samples (:mod:`~poutine_label.export.samples`), validate them, and hand them to one trainer
format (:mod:`~poutine_label.export.formats`). Files appear only when every record passed; then
the format writes the files its trainer needs beside them (a reward module, a dataset registry:
:meth:`FormatWriter.extra_files`). Nothing here names a format: the format is the caller's
choice (the CLI's default) and everything format-specific lives in its writer. A summary of what
was selected is returned and recorded in the export folder's ``export.json``.

Every file is written to a temporary and renamed into place; an exception removes the
temporaries, and an export first removes those a killed one left in its folder (listed in the
summary's ``stale_temporaries_removed``; :mod:`~poutine_label.export.tmpfiles`).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from poutine_label.errors import ConfigError
from poutine_label.export.captions import CaptionIndex, matches_future
from poutine_label.export.formats import FormatWriter, writer_class
from poutine_label.export.images import EXPORT_MAX_SIZE, ImageWriter
from poutine_label.export.lengths import LengthMeter
from poutine_label.export.reviewed import ReviewPolicy, apply_reviews, count_used, reviews_line
from poutine_label.export.samples import Sample, SampleBuilder, rater_reference, validate_sample
from poutine_label.export.selection import PAPER_CAPTION_SHARE, held_out_scenarios, select_scenario
from poutine_label.export.source import TRAIN_SPLITS, DatasetSpec, WalkStats, choose_splits, scenario_groups
from poutine_label.export.spool import SampleSpool
from poutine_label.export.tmpfiles import is_output_error, remove_stale_temporaries, write_atomic
from poutine_label.frames import Frame
from poutine_label.plugins import Reader
from poutine_label.store import CaptionStore

MANIFEST = "export.json"


@dataclass(frozen=True)
class Conditioning:
    """Which text inputs the prompt carries (the paper removes both in an initial SFT phase)."""

    intent: bool = True
    past: bool = True


def _check_unit(name: str, value: float, *, open_low: bool) -> None:
    ok = (0 < value <= 1) if open_low else (0 <= value <= 1)
    if not ok:
        raise ConfigError(f"{name} must be in {'(0' if open_low else '[0'}, 1], got {value}")


def _record_manifest(out_dir: Path, entry: str, summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Record ``summary`` in the folder's manifest; every recorded export of the same format."""
    path = out_dir / MANIFEST
    manifest: dict[str, Any] = {}
    if path.is_file():
        try:
            manifest = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            manifest = {}
    if not isinstance(manifest.get("exports"), dict):
        manifest = {"exports": {}}
    manifest["exports"][entry] = summary
    text = json.dumps(manifest, indent=2, ensure_ascii=False) + "\n"
    write_atomic(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    return [e for e in manifest["exports"].values() if e.get("format") == summary["format"]]


def _clear_stale(out_dir: Path) -> list[str]:
    """Remove the temporaries a killed export left in ``out_dir``; their relative paths."""
    return remove_stale_temporaries(out_dir) if out_dir.is_dir() else []


def _write_all(
    make: Callable[[str], FormatWriter], parts: dict[str, Iterable[Sample]]
) -> dict[str, FormatWriter]:
    """A writer per part (``make(split)``): write every part, then move all files into place; a
    failure on the way leaves no temporary behind (files already moved in place are complete)."""
    writers: dict[str, FormatWriter] = {}
    try:
        for split in parts:
            writers[split] = make(split)
        for split, writer in writers.items():
            for sample in parts[split]:
                writer.add(sample)
            writer.finish()
        for writer in writers.values():
            writer.commit()
    except BaseException:
        for writer in writers.values():
            writer.abort()
        raise
    return writers


def _extra_files(
    writer_cls: type[FormatWriter], out_dir: Path, task: str, written: list[FormatWriter], taken: set[str]
) -> dict[str, str]:
    """The format's files beside the records, by role; a role may not hide a record file's entry."""
    extras = writer_cls.extra_files(out_dir, task, written)
    clash = sorted(set(extras) & taken)
    if clash:
        raise TypeError(f"{writer_cls.__name__}.extra_files returned the roles {clash} of record files")
    return extras


def _built(stats: WalkStats, frame: Frame, build: Callable[..., Sample], *args: Any) -> Sample | None:
    """A sample, or None when one of its images does not decode (named in the summary's issues);
    a full or read-only export disk ends the export."""
    try:
        return build(frame, *args)
    except Exception as exc:  # a decoder may raise anything on bad bytes: one frame is lost
        if is_output_error(exc):
            raise
        file, record = frame.where()
        where = f"{file} [{record}]" if record else file
        stats.add_issue(f"{where}: image preparation failed: {type(exc).__name__}: {exc}")
        return None


@dataclass
class _SftWalk:
    """One SFT export's walk over the pool, scenario by scenario: what each selected and wrote."""

    captions: CaptionIndex
    builder: SampleBuilder
    lengths: LengthMeter
    writer: FormatWriter
    stats: WalkStats
    fraction: float
    share: float | None  # None: the default share (selection.default_caption_share)
    seed: int
    reviewed: dict[str, Any]  # what the reviews did to the captions (export.reviewed)
    counts: Counter[str] = field(default_factory=Counter)
    pool_captioned: int = 0  # pool frames with a caption (counted, not kept: the pool can be millions)
    datasets: set[str] = field(default_factory=set)

    def _usable(self, eligible: list[Frame]) -> dict[str, Any]:
        """The captions of ``eligible`` frames that still describe their frame's future, by key."""
        usable: dict[str, Any] = {}
        found = self.captions.get_many([str(f.key) for f in eligible])  # one scenario's lookups at once
        for f in eligible:
            self.datasets.add(f.key.dataset)
            caption = found.get(str(f.key))
            if caption is None:
                continue
            self.pool_captioned += 1
            if matches_future(caption, f.future_xy):
                usable[str(f.key)] = caption
            else:
                self.counts["captions_stale"] += 1
        return usable

    def scenario(self, scenario: str, frames: list[Frame]) -> None:
        """Select ``scenario``'s samples and write them."""
        counts = self.counts
        counts["scenarios"] += 1
        eligible = [f for f in frames if f.future_xy is not None]
        counts["no_future"] += len(frames) - len(eligible)
        usable = self._usable(eligible)
        counts["eligible"] += len(eligible)
        counts["captioned"] += len(usable)
        selection = select_scenario(
            scenario, eligible, usable, fraction=self.fraction, caption_share=self.share, seed=self.seed
        )
        counts["captions_short"] += selection.captions_short
        counts["scenarios_short"] += 1 if selection.captions_short else 0
        counts["trajectory_at_captioned"] += selection.trajectory_at_captioned
        counts["all_captioned"] += 1 if self.share is None and selection.caption_share == 1 else 0
        for choice in selection:
            if choice.use_caption:
                caption = usable[str(choice.frame.key)]
                sample = _built(self.stats, choice.frame, self.builder.cot, caption)
                count_used(self.reviewed, caption, sample)
            else:
                sample = _built(self.stats, choice.frame, self.builder.trajectory)
            if sample is None:
                continue
            validate_sample(sample)
            self.lengths.add(sample)
            self.writer.add(sample)
            counts[sample.kind] += 1

    def per_dataset(self, pool_stride: float, chosen_splits: list[str]) -> dict[str, Any]:
        """The summary's entry of the dataset: its pool, what was selected and the captions' use."""
        counts = self.counts
        selected = counts["cot"] + counts["trajectory"]
        return {
            "pool_frames": counts["eligible"],
            "pool_stride_s": pool_stride,
            "selected": selected,
            "fraction": self.fraction,
            "fraction_reached": round(selected / counts["eligible"], 6) if counts["eligible"] else 0.0,
            "cot": counts["cot"],
            "captions_used": counts["cot"],
            "captions_available": counts["captioned"],
            "captions_short": counts["captions_short"],
            "scenarios_short": counts["scenarios_short"],
            "captions_outside_pool": self.captions.count_outside(
                self.datasets, chosen_splits, self.pool_captioned
            ),
            "trajectory": counts["trajectory"],
            "trajectory_at_captioned": counts["trajectory_at_captioned"],
            "scenarios_all_captioned": counts["all_captioned"],  # the default share took every caption
        }

    def summary(
        self,
        files: list[str],
        spec: DatasetSpec,
        chosen_splits: list[str],
        pool_stride: float,
        stale: list[str],
        has_store: bool,
    ) -> dict[str, Any]:
        """The export summary's body (between its name and its settings), once the walk is over."""
        per_dataset = self.per_dataset(pool_stride, chosen_splits)
        counts = self.counts
        selected = per_dataset["selected"]
        return {
            "files": files,
            "dataset": spec.dataset,
            "root": str(spec.root),
            "splits": chosen_splits,
            "samples": selected,
            "cot": counts["cot"],
            "trajectory": counts["trajectory"],
            "caption_share": round(counts["cot"] / selected, 6) if selected else 0.0,
            "datasets": {spec.dataset: per_dataset},
            "scenarios": counts["scenarios"],
            "frames": self.stats.frames,
            "frames_with_future": counts["eligible"],
            "frames_without_future": counts["no_future"],
            "frames_captioned": counts["captioned"],
            "captions_stale": counts["captions_stale"],
            "caption_source": self.captions.source,
            "captions_superseded": self.captions.duplicates,
            "reviews": self.reviewed,
            "images": len(self.builder.images.paths),
            "reader_issues": self.stats.reader_issues,
            "issues": self.stats.issues,  # the first 20, each naming its file and record
            "stale_temporaries_removed": stale,
            "lengths": self.lengths.to_json(),
            "warnings": _sft_warnings(
                per_dataset, PAPER_CAPTION_SHARE if self.share is None else self.share, has_store
            ),
        }


def export_sft(
    out_dir: Path,
    spec: DatasetSpec,
    store: CaptionStore | None = None,
    *,
    format: str,
    name: str = "sft",
    splits: list[str] | None = None,
    fraction: float | None = None,
    caption_share: float | None = None,
    seed: int = 0,
    conditioning: Conditioning = Conditioning(),
    max_size: tuple[int, int] = EXPORT_MAX_SIZE,
    drop_flagged: bool = False,
    tokenizer: str | None = None,
    reviews: ReviewPolicy = ReviewPolicy(),
) -> dict[str, Any]:
    """SFT samples: chain of thought where a selected frame uses its caption, trajectory-only otherwise.

    The pool is every frame of the training scenarios at the dataset's native rate that has the
    SFT inputs (:meth:`DatasetSpec.open_training_pool`). ``fraction`` of each scenario's pool is
    selected (default: the reader's ``sft_fraction``, the paper's 0.2 for WOD-E2E and 0.1 for
    CoVLA) and ``caption_share`` of those carry their caption (default: the paper's 0.5, or every
    caption in a scenario whose every pool frame has one: ``selection.default_caption_share``), the others are
    trajectory-only samples of frames without one (:mod:`~poutine_label.export.selection`). With
    no store every sample is trajectory-only. Only the reader's training split is walked unless
    ``splits`` says otherwise. ``drop_flagged`` leaves out captions the audit flagged;
    ``reviews`` drops captions reviewers rejected or uses their corrections (:mod:`~.reviewed`).
    ``tokenizer`` (a local tokenizer or model folder) counts the samples' text tokens
    (:mod:`~poutine_label.export.lengths`).
    """
    reader, pool_stride = spec.open_training_pool(max_size)
    if fraction is None:
        fraction = float(type(reader).sft_fraction)
    _check_unit("fraction", fraction, open_low=True)
    if caption_share is not None:
        _check_unit("caption share", caption_share, open_low=False)
    out_dir = Path(out_dir)
    writer_cls = writer_class(format, "sft")
    stale = _clear_stale(out_dir)
    captions = (
        CaptionIndex.load(store, drop_flagged=drop_flagged) if store is not None else CaptionIndex.empty()
    )
    reviewed = apply_reviews(captions, store, reviews)
    share = caption_share if store is not None else 0.0
    chosen_splits = choose_splits(reader, splits, TRAIN_SPLITS)
    builder = SampleBuilder(ImageWriter(out_dir, max_size), conditioning.intent, conditioning.past)
    stats = WalkStats()
    writer = writer_cls(out_dir, name, "sft")
    walk = _SftWalk(
        captions,
        builder,
        LengthMeter.for_images(builder.images, tokenizer),
        writer,
        stats,
        fraction,
        share,
        seed,
        reviewed,
    )
    try:
        for scenario, frames in scenario_groups(reader, chosen_splits, stats):
            walk.scenario(scenario, frames)
    except BaseException:
        writer.abort()
        raise
    path = writer.close()
    extras = _extra_files(writer_cls, out_dir, "sft", [writer], set())
    summary = {
        "task": "sft",
        "format": format,
        "name": name,
        **walk.summary(
            [path.name, *extras.values()], spec, chosen_splits, pool_stride, stale, store is not None
        ),
        "settings": {
            "fraction": fraction,
            "caption_share": PAPER_CAPTION_SHARE if share is None else share,
            "caption_share_all_captioned": 1.0 if share is None else share,
            "seed": seed,
            "drop_flagged": drop_flagged,
            "intent": conditioning.intent,
            "past": conditioning.past,
            "max_size": list(max_size),
        },
    }
    summary["recipe"] = writer_cls.write_recipe(
        out_dir, _record_manifest(out_dir, f"{name}.{format}", summary)
    )
    return summary


def _sft_warnings(d: dict[str, Any], share: float, has_store: bool) -> list[str]:
    """What a user must know about the mix: captions that could not fill their share, or were unused."""
    out = []
    if not has_store:
        out.append("no --store: every sample is trajectory-only")
    if d["captions_short"]:
        out.append(
            f"captions could not fill their share ({share:g} of the selected frames) in "
            f"{d['scenarios_short']} scenarios: {d['captions_short']} chain-of-thought samples short, "
            "the trajectory-only count follows the share (captions missing, or captioned at another stride)"
        )
    if d["captions_outside_pool"]:
        out.append(
            f"{d['captions_outside_pool']} captions of these splits name no frame of the pool "
            "(another stride or reader options than the export's reader)"
        )
    unused = d["captions_available"] - d["captions_used"]
    if has_store and unused and share > 0:
        out.append(
            f"{unused} of {d['captions_available']} captions are not used: the selection asks for fewer "
            "chain-of-thought samples than there are captions ("
            + ("raise --fraction to use them" if d["fraction"] < 1 else "raise --caption-share to use them")
            + ")"
        )
    return out


def sft_summary_line(summary: dict[str, Any]) -> str:
    """One human line per dataset for stderr."""
    lines = []
    for name, d in summary["datasets"].items():
        lines.append(
            f"{name}: {d['pool_frames']} frames in the pool (every {d['pool_stride_s']:g} s), "
            f"{d['selected']} selected ({d['fraction_reached']:.1%}), "
            f"{d['cot']} chain of thought ({d['captions_used']} / {d['captions_available']} captions used), "
            f"{d['trajectory']} trajectory-only; longest sample "
            f"{summary['lengths']['longest_sample_tokens']} tokens, longest prompt "
            f"{summary['lengths']['longest_prompt_tokens']} ({summary['lengths']['text_tokens']}"
            + (
                ""
                if summary["lengths"]["text_tokens"].startswith("tokenizer")
                else "; --tokenizer DIR counts exactly"
            )
            + ")"
        )
    return "\n".join(lines + reviews_line(summary) + [f"warning: {w}" for w in summary.get("warnings", [])])


def _grpo_walk(
    reader: Reader,
    splits: Sequence[str],
    stats: WalkStats,
    builder: SampleBuilder,
    lengths: LengthMeter,
    spool: SampleSpool,
) -> Counter[str]:
    """Build, check and measure the GRPO sample of every rated frame into ``spool``; the samples'
    categories."""
    categories: Counter[str] = Counter()
    for scenario, frames in scenario_groups(reader, splits, stats):
        for frame in frames:
            ref = rater_reference(frame)
            if ref is None:
                continue
            sample = _built(stats, frame, builder.grpo, ref)
            if sample is None:
                continue
            validate_sample(sample)
            lengths.add(sample)
            spool.add(scenario, sample)
            categories[sample.category or "uncategorised"] += 1
    return categories


def export_grpo(
    out_dir: Path,
    spec: DatasetSpec,
    *,
    format: str,
    name: str = "grpo",
    splits: list[str] | None = None,
    held_out: int = 0,
    seed: int = 0,
    conditioning: Conditioning = Conditioning(),
    max_size: tuple[int, int] = EXPORT_MAX_SIZE,
    tokenizer: str | None = None,
) -> dict[str, Any]:
    """GRPO prompts of every frame with valid rated trajectories, with the RFS reward inputs.

    ``held_out`` whole scenarios (seeded) go to a separate file (the paper: 416 train / 63 held
    out of the 479 rated WOD-E2E validation frames, one per sequence).
    """
    if held_out < 0:
        raise ConfigError(f"--held-out must be >= 0, got {held_out}")
    out_dir = Path(out_dir)
    writer_cls = writer_class(format, "grpo")
    stale = _clear_stale(out_dir)
    reader = spec.open(max_size)
    chosen_splits = choose_splits(reader, splits, None)
    builder = SampleBuilder(ImageWriter(out_dir, max_size), conditioning.intent, conditioning.past)
    lengths = LengthMeter.for_images(builder.images, tokenizer)
    stats = WalkStats()
    spool = SampleSpool()  # the samples wait on disk for the held-out draw (export.spool)
    try:
        categories = _grpo_walk(reader, chosen_splits, stats, builder, lengths, spool)
        if not spool.scenario_count:
            raise ConfigError(
                f"no frame of {spec.dataset} ({', '.join(chosen_splits)}) has rated trajectories",
                hint="GRPO needs WOD-E2E validation frames (the reader keeps them unless rated_frames=0)",
            )
        if held_out >= spool.scenario_count:
            raise ConfigError(
                f"--held-out {held_out} leaves no training scenario: "
                f"{spool.scenario_count} scenarios have rated frames"
            )
        held = held_out_scenarios(spool.scenarios(), held_out, seed)
        parts: dict[str, Iterable[Sample]] = {"train": spool.samples(held, inside=False)}
        if held:
            parts["heldout"] = spool.samples(held, inside=True)
        writers = _write_all(lambda split: writer_cls(out_dir, f"{name}-{split}", "grpo", split), parts)
        n_scenarios = spool.scenario_count
    finally:
        spool.close()
    files = {split: writer.path.name for split, writer in writers.items()}
    files |= _extra_files(writer_cls, out_dir, "grpo", list(writers.values()), set(files))
    summary = {
        "task": "grpo",
        "format": format,
        "name": name,
        "files": files,
        "dataset": spec.dataset,
        "root": str(spec.root),
        "splits": chosen_splits,
        "samples": {split: writer.count for split, writer in writers.items()},
        "scenarios": {"train": n_scenarios - len(held), "heldout": len(held)},
        "categories": dict(sorted(categories.items())),
        "frames": stats.frames,
        "images": len(builder.images.paths),
        "reader_issues": stats.reader_issues,
        "issues": stats.issues,  # the first 20, each naming its file and record
        "stale_temporaries_removed": stale,
        "lengths": lengths.to_json(),
        "settings": {
            "held_out": held_out,
            "seed": seed,
            "intent": conditioning.intent,
            "past": conditioning.past,
            "max_size": list(max_size),
        },
    }
    summary["recipe"] = writer_cls.write_recipe(
        out_dir, _record_manifest(out_dir, f"{name}.{format}", summary)
    )
    return summary
