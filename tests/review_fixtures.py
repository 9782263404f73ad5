"""Factories of reviews in the real store layout (the tests of ``poutine_label.review`` share them)."""

from __future__ import annotations

import json
import shutil
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from poutine_label.review.records import Review
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES, Annotation
from poutine_label.store import CaptionStore

T0 = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)


def answer(yes: tuple[str, ...] = (), speed: str = "keep", command: str = "straight") -> Annotation:
    return Annotation.model_validate(
        {
            "critical_objects": {c: "yes" if c in yes else "no" for c in CRITICAL_OBJECT_CLASSES},
            "explanation": "The ego vehicle keeps its lane behind a slow car.",
            "meta_behaviour": {"speed": speed, "command": command},
        }
    )


def review(caption_id: str, reviewer: str, minutes: int = 0, **over: Any) -> Review:
    data: dict[str, Any] = {
        "caption_id": caption_id,
        "frame_key": f"covla/train/s/{caption_id[-1]}",
        "dataset": "covla",
        "split": "train",
        "category": "straight",
        "reviewer": reviewer,
        "session_id": f"review-test-{reviewer}",
        "reviewed_at": T0 + timedelta(minutes=minutes),
        "verdicts": {"speed": "right"},
        "answer": answer(),
        "caption_model": "m",
        "caption_run_id": "r1",
        "prompt_hash": "b2:p",
        "schema_hash": "b2:s",
    }
    return Review.model_validate({**data, **over})


SCRIPT_PAYLOAD = (
    "<script>document.title='PWNED';window.__pwned='script';"
    "document.documentElement.setAttribute('data-pwned','script')</script>"
)
IMG_PAYLOAD = (
    "<img src=x onerror=\"window.__pwned='img';document.documentElement.setAttribute('data-pwned','img')\">"
)
HOSTILE_EXPLANATION = (
    f"A pedestrian waits at the crossing. {SCRIPT_PAYLOAD} {IMG_PAYLOAD} The ego keeps its lane."
)
HOSTILE_CATEGORY = (
    "<svg onload=\"window.__pwned='category'\"></svg><script>window.__pwned='category'</script>"
)


def hostile_demo_store(
    demo_dataset: Any,
    tmp_path: Path,
    *,
    category: str = HOSTILE_CATEGORY,
    explanation: str = HOSTILE_EXPLANATION,
) -> CaptionStore:
    """The demo data captioned by the scripted engine (a ``scripted_engine`` test), with markup in
    every explanation and in the dataset's category strings, audited as a run audits."""
    from poutine_label.pipeline import RunConfig, run

    root = tmp_path / "data"
    shutil.copytree(demo_dataset.root, root)
    records = [json.loads(line) for line in (root / "frames.jsonl").read_text().splitlines()]
    for rec in records:
        rec["category"] = category
    (root / "frames.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    store_dir = tmp_path / "store"
    run(
        RunConfig(
            dataset="frames-jsonl",
            root=root,
            store=store_dir,
            engine="scripted",
            model="scripted-model",
            engine_options={"explanation": explanation, "yes": "pedestrian,traffic_element"},
        )
    )
    return CaptionStore.open(store_dir)
