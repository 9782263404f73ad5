"""The training prompts as the paper trains them (``prompts/sft/``) and the turns they make.

A frame with a caption becomes the four-turn chain of thought: Task 1 critical objects (JSON),
Task 2 explanation (JSON), Task 3 meta-behaviour (JSON), Task 4 the trajectory at 1 Hz
(``[x_1, y_1], ..., [x_5, y_5]``). A frame without one becomes a trajectory-only sample whose
answer is ``Future trajectory: [x_1, y_1], ...``; the GRPO prompt is that sample without its answer.
The first user turn starts with the context: every image after its label, then (unless turned off,
as in the paper's initial phase) the intent and the 16-step past, with fixed decimals.

Everything here is string content with ``<image>`` tags (the neutral form); the format modules
turn it into each trainer's shape.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import jinja2
import numpy as np

from poutine_label.prompts import format_xy, intent_text, variant_variables
from poutine_label.resources import prompts_dir
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES

IMAGE_TAG = "<image>"
FUTURE_1HZ_INDICES = (3, 7, 11, 15, 19)  # t = 1, 2, 3, 4, 5 s on the 4 Hz grid

Message = dict[str, str]


@dataclass(frozen=True)
class SftPrompts:
    """One variant of the training prompts, rendered except for the per-frame context."""

    variant: str
    cot_system: str
    trajectory_system: str
    context_template: jinja2.Template
    turns: Mapping[str, str]
    decimals: int
    trajectory_prefix: str

    def render_context(
        self,
        labels: Sequence[str],
        intent: str,
        past: Any,
        *,
        with_intent: bool = True,
        with_past: bool = True,
    ) -> str:
        """The start of the first user turn: labelled ``<image>`` tags, then intent and past."""
        return self.context_template.render(
            views=[{"label": label} for label in labels],
            intent=intent_text(intent),
            past=format_xy(None if past is None else np.asarray(past), self.decimals),
            with_intent=with_intent,
            with_past=with_past,
        )


def _environment() -> jinja2.Environment:
    return jinja2.Environment(undefined=jinja2.StrictUndefined, keep_trailing_newline=True, autoescape=False)


@lru_cache(maxsize=8)
def load_sft_prompts(variant: str = "default") -> SftPrompts:
    """The ``prompts/sft`` templates for a reader's prompt variant (``default``, ``covla``, or one
    the reader ships: :func:`~poutine_label.prompts.variant_variables`)."""
    base = prompts_dir() / "sft"
    manifest = tomllib.loads((base / "prompt.toml").read_text(encoding="utf-8"))
    variables = variant_variables("sft", variant, manifest.get("variants", {}), base / "prompt.toml")
    env = _environment()

    def render(name: str) -> str:
        return env.from_string((base / manifest[name]).read_text(encoding="utf-8")).render(**variables)

    return SftPrompts(
        variant=variant,
        cot_system=render("cot_system"),
        trajectory_system=render("trajectory_system"),
        context_template=env.from_string((base / manifest["context"]).read_text(encoding="utf-8")),
        turns=dict(manifest["turns"]),
        decimals=int(manifest.get("decimals", 2)),
        trajectory_prefix=str(manifest.get("trajectory_prefix", "Future trajectory: ")),
    )


def future_1hz(future: Any) -> np.ndarray:
    """The 5 whole-second waypoints (t = 1 ... 5 s) of a 20-step 4 Hz future."""
    arr = np.asarray(future, dtype=np.float64)
    if arr.shape != (20, 2):
        raise ValueError(f"a future needs 20 x [x, y] at 4 Hz, got shape {arr.shape}")
    return arr[list(FUTURE_1HZ_INDICES)]


def trajectory_text(future: Any, decimals: int) -> str:
    """``[x_1, y_1], ..., [x_5, y_5]`` at 1 Hz with fixed decimals, from a 20-step 4 Hz future."""
    return format_xy(future_1hz(future), decimals)


def cot_answers(caption: Mapping[str, Any]) -> tuple[str, str, str]:
    """The Task 1-3 answers (strict JSON, as the system prompt asks) from a caption row of the store."""
    objects = {name: "yes" if caption[f"critical_{name}"] else "no" for name in CRITICAL_OBJECT_CLASSES}
    return (
        json.dumps({"critical_objects": objects}),
        json.dumps({"explanation": caption["explanation"]}, ensure_ascii=False),
        json.dumps({"meta_behaviour": {"speed": caption["speed"], "command": caption["command"]}}),
    )


def cot_messages(context: str, caption: Mapping[str, Any], future: Any, prompts: SftPrompts) -> list[Message]:
    """The four-turn chain of thought: system, then (Task k, answer k) for k = 1 ... 4."""
    a1, a2, a3 = cot_answers(caption)
    t = prompts.turns
    return [
        {"role": "system", "content": prompts.cot_system},
        {"role": "user", "content": context + t["task1"]},
        {"role": "assistant", "content": a1},
        {"role": "user", "content": t["task2"]},
        {"role": "assistant", "content": a2},
        {"role": "user", "content": t["task3"]},
        {"role": "assistant", "content": a3},
        {"role": "user", "content": t["task4"]},
        {"role": "assistant", "content": trajectory_text(future, prompts.decimals)},
    ]


def trajectory_prompt(context: str, prompts: SftPrompts) -> list[Message]:
    """The trajectory-only prompt (system + one user turn): the GRPO prompt."""
    return [
        {"role": "system", "content": prompts.trajectory_system},
        {"role": "user", "content": context + prompts.turns["trajectory"]},
    ]


def trajectory_answer(future: Any, prompts: SftPrompts) -> str:
    return prompts.trajectory_prefix + trajectory_text(future, prompts.decimals)


def trajectory_messages(context: str, future: Any, prompts: SftPrompts) -> list[Message]:
    """A trajectory-only SFT sample: the GRPO prompt plus ``Future trajectory: [x_1, y_1], ...``."""
    return [
        *trajectory_prompt(context, prompts),
        {"role": "assistant", "content": trajectory_answer(future, prompts)},
    ]
