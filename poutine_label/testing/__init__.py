"""The plugin contract kit: check a reader or an engine against what the core relies on.

A plugin's own tests call these on a small dataset they generate (or a small model they build);
the first-party readers under ``plugins/`` do (``plugins/*/tests``), and so does the guide's
example (``docs/plugins.md``). Each check raises :class:`ContractError` naming the first broken
rule, so a test fails with the reason rather than a later stage's symptom.

>>> from poutine_label.testing import check_reader
>>> report = check_reader("my-fleet", root)        # an installed reader, by its entry-point name
>>> report.frames, report.issues, report.scenarios

What :func:`check_reader` checks:

* it is found through its entry point and is a :class:`~poutine_label.plugins.Reader` with a
  ``dataset_id``; ``splits()`` is a list of strings;
* ``iter_frames`` yields only :class:`~poutine_label.frames.Frame` and
  :class:`~poutine_label.frames.ReaderIssue` objects, in the same order on a second pass
  (resume and sharding depend on it), with unique keys of the reader's splits; every issue names
  its file and a reason;
* every frame yields the store's input columns (``frame_inputs``) and its views decode, at their
  declared size, with the run's image policy;
* ``count_frames``, when it answers, counts what ``iter_frames`` yields;
* partitioning: when ``scenarios(split)`` lists scenarios, they are unique and cover the frames;
  reading them in two interleaved groups plus ``()`` yields every frame and every issue exactly
  once, and no group sees another's frames.

What :func:`check_engine` checks: ``generate`` returns one result per request, with its id, text
or an error; a stream of ``max_in_flight`` requests returns each exactly once; ``info()`` is JSON.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from poutine_label.frames import Frame, ReaderIssue, frame_inputs
from poutine_label.images import ImagePolicy
from poutine_label.plugins import (
    Engine,
    GenerationRequest,
    GenerationResult,
    Reader,
    ReaderOptions,
    SamplingParams,
    get_reader,
)

__all__ = ["ContractError", "EngineReport", "ReaderReport", "check_engine", "check_reader"]


class ContractError(AssertionError):
    """A plugin broke a rule of the contract (an AssertionError, so pytest shows it as a failure)."""


@dataclass
class ReaderReport:
    """What :func:`check_reader` saw."""

    frames: int = 0
    issues: int = 0
    views: int = 0
    scenarios: int | None = None  # None: the reader does not list its scenarios
    keys: list[str] = field(default_factory=list)


def _fail(who: str, message: str) -> ContractError:
    return ContractError(f"{who}: {message}")


def _issue_id(issue: ReaderIssue) -> tuple[str, str, str, str | None]:
    return (issue.file, issue.record, issue.reason, issue.key)


def _read(reader: Reader, split: str | None, scenarios: Sequence[str] | None, who: str) -> list[Any]:
    items = list(reader.iter_frames(split) if scenarios is None else reader.iter_frames(split, scenarios))
    for item in items:
        if not isinstance(item, Frame | ReaderIssue):
            raise _fail(who, f"iter_frames yielded a {type(item).__name__}, not a Frame or a ReaderIssue")
    return items


def check_reader(
    reader: str | Reader,
    root: Path | None = None,
    *,
    split: str | None = None,
    options: ReaderOptions | None = None,
    policy: ImagePolicy | None = None,
    decode_views: int = 8,
) -> ReaderReport:
    """Check a reader (an installed one by name, with ``root``; or an instance) on one split."""
    if isinstance(reader, str):
        cls = get_reader(reader)
        if root is None:
            raise TypeError("check_reader(name, root): the dataset's root is needed with a name")
        reader = cls(Path(root), options or ReaderOptions())
    who = f"reader {type(reader).__name__}"
    if not isinstance(reader, Reader):
        raise _fail(who, "is not a poutine_label.plugins.Reader")
    if not getattr(type(reader), "dataset_id", None):
        raise _fail(who, "has no dataset_id")
    splits = reader.splits()
    if not isinstance(splits, list) or not all(isinstance(s, str) for s in splits):
        raise _fail(who, f"splits() must return a list of str, got {splits!r}")

    first = _read(reader, split, None, who)
    again = _read(reader, split, None, who)
    order = [str(i.key) if isinstance(i, Frame) else _issue_id(i) for i in first]
    if order != [str(i.key) if isinstance(i, Frame) else _issue_id(i) for i in again]:
        raise _fail(who, "two passes of iter_frames disagree: the order must be deterministic")

    frames = [i for i in first if isinstance(i, Frame)]
    issues = [i for i in first if isinstance(i, ReaderIssue)]
    report = ReaderReport(frames=len(frames), issues=len(issues), keys=[str(f.key) for f in frames])
    dup = [k for k, n in Counter(report.keys).items() if n > 1]
    if dup:
        raise _fail(who, f"frame keys must be unique, {dup[0]} comes {Counter(report.keys)[dup[0]]} times")
    for issue in issues:
        if not issue.file or not issue.reason:
            raise _fail(who, f"an issue must name its file and a reason: {issue!r}")
    for frame in frames:
        if split is not None and frame.key.split != split:
            raise _fail(who, f"{frame.key} is not of split {split!r}")
        if splits and frame.key.split not in splits:
            raise _fail(who, f"{frame.key}: split {frame.key.split!r} is not in splits() {splits}")
        try:
            frame_inputs(frame)
        except Exception as exc:
            raise _fail(who, f"{frame.key}: the store's input columns fail: {exc}") from exc
    _check_views(who, frames, policy, decode_views, report)

    count = reader.count_frames(split)
    if count is not None and count < len(frames):
        raise _fail(who, f"count_frames({split!r}) = {count} but iter_frames yielded {len(frames)} frames")
    _check_partitions(reader, split, who, frames, issues, report)
    return report


def _check_views(
    who: str, frames: list[Frame], policy: ImagePolicy | None, limit: int, report: ReaderReport
) -> None:
    for frame in frames:
        for view in frame.view_order():
            report.views += 1
            if report.views > limit:
                continue
            try:
                image = view.load(None)
            except Exception as exc:
                raise _fail(who, f"{frame.key} {view.label}: the view does not decode: {exc}") from exc
            if image.size != (view.width, view.height):
                raise _fail(
                    who,
                    f"{frame.key} {view.label}: declared {view.width} x {view.height} (W x H), "
                    f"decodes to {image.size[0]} x {image.size[1]}",
                )
            if policy is not None:
                resize = policy.resize_for(is_current_front=view is frame.current_front)
                want = resize.output_size(view.width, view.height)
                sized = view.load(resize)
                if sized.size != want:
                    raise _fail(who, f"{frame.key} {view.label}: resized to {sized.size}, not {want}")


def _check_partitions(
    reader: Reader,
    split: str | None,
    who: str,
    frames: list[Frame],
    issues: list[ReaderIssue],
    report: ReaderReport,
) -> None:
    listed = reader.scenarios(split)
    if listed is None:
        return
    report.scenarios = len(listed)
    if len(set(listed)) != len(listed):
        raise _fail(who, "scenarios() lists a scenario twice")
    missing = {f.key.scenario_id for f in frames} - set(listed)
    if missing:
        raise _fail(who, f"scenarios({split!r}) misses scenarios that have frames: {sorted(missing)[:3]}")
    groups = [listed[0::2], listed[1::2]]
    seen_frames: list[str] = []
    seen_issues: list[tuple[str, str, str, str | None]] = []
    for group in [*groups, []]:
        for item in _read(reader, split, group, who):
            if isinstance(item, Frame):
                if item.key.scenario_id not in group:
                    raise _fail(who, f"iter_frames(scenarios=...) yielded {item.key} of another scenario")
                seen_frames.append(str(item.key))
            else:
                seen_issues.append(_issue_id(item))
    if sorted(seen_frames) != sorted(report.keys):
        raise _fail(who, "the frames of the scenario groups are not the frames of the whole split")
    if Counter(seen_issues) != Counter(_issue_id(i) for i in issues):
        raise _fail(
            who,
            "the issues of the scenario groups and of scenarios=() are not the issues of the whole "
            "split, each exactly once",
        )


# --------------------------------------------------------------------------------------------- engines
@dataclass
class EngineReport:
    results: list[GenerationResult]
    info: dict[str, Any]


def _text_request(request_id: str, json_schema: dict[str, Any] | None) -> GenerationRequest:
    return GenerationRequest(
        request_id,
        [{"role": "user", "content": [{"type": "text", "text": f"Say hello ({request_id})."}]}],
        SamplingParams(max_tokens=16),
        json_schema,
    )


def check_engine(
    engine: Engine,
    requests: Sequence[GenerationRequest] | None = None,
    *,
    max_in_flight: int = 2,
) -> EngineReport:
    """Check an engine: ``generate`` and a stream, on ``requests`` (default: three short text
    requests). The engine stays open; close it yourself."""
    who = f"engine {type(engine).__name__}"
    if not isinstance(engine, Engine):
        raise _fail(who, "is not a poutine_label.plugins.Engine")
    requests = list(requests or [_text_request(f"r{i}", None) for i in range(3)])
    results = engine.generate(requests)
    if [r.request_id for r in results] != [r.request_id for r in requests]:
        raise _fail(who, "generate must return one result per request, in request order")
    for result in results:
        if not isinstance(result, GenerationResult):
            raise _fail(who, f"generate returned a {type(result).__name__}, not a GenerationResult")
        if result.text is None and not result.error:
            raise _fail(who, f"{result.request_id}: a result needs text or an error")
    stream = engine.stream(max_in_flight)
    pending = list(requests)
    got: list[str] = []
    try:
        while pending or stream.in_flight:
            while pending and stream.in_flight < max_in_flight:
                stream.submit(pending.pop(0))
            got += [r.request_id for r in stream.collect(timeout=60.0, flush=not pending)]
    finally:
        stream.close()
    if sorted(got) != sorted(r.request_id for r in requests):
        raise _fail(who, f"the stream returned {sorted(got)} for {sorted(r.request_id for r in requests)}")
    info = engine.info()
    try:
        json.dumps(info)
    except TypeError as exc:
        raise _fail(who, f"info() must be JSON: {exc}") from exc
    return EngineReport(results=list(results), info=info)
