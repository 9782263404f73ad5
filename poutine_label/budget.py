"""Token arithmetic for prompts: image tokens by the Qwen2.5-VL resize rule, text tokens by a tokenizer.

The text count renders the chat exactly as the model's chat template would (one
``<|image_pad|>`` per image), tokenizes it, and swaps each placeholder for the image's real token
count. Without a tokenizer only the image tokens are known.

``token_budget`` is ``poutine-label run --dry-run``: every prompt of a dataset rendered without an
engine (and without decoding images), with totals and a GPU-hours estimate for a throughput the
user gives.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from poutine_label.errors import MissingExtraError
from poutine_label.frames import ReaderIssue
from poutine_label.images import ImagePolicy
from poutine_label.prompts import PreparedPrompt, render_annotation_prompt


def load_tokenizer(model: str) -> Any:
    """The tokenizer (with chat template) of a local folder or cached hub model."""
    try:
        from transformers import AutoProcessor, AutoTokenizer
    except ImportError as exc:
        raise MissingExtraError("transformers", "transformers") from exc
    try:
        return AutoProcessor.from_pretrained(model)
    except Exception:  # processors are optional; a plain tokenizer also has the chat template
        return AutoTokenizer.from_pretrained(model)


def prompt_tokens(prepared: PreparedPrompt, tokenizer: Any | None = None) -> dict[str, Any]:
    images = [{k: v for k, v in i.columns().items() if k != "ref"} for i in prepared.images]
    image_tokens = prepared.image_tokens
    out: dict[str, Any] = {
        "images": images,
        "image_tokens": image_tokens,
        "text_tokens": None,
        "total_tokens": None,
    }
    if tokenizer is None:
        return out
    messages = []
    for msg in prepared.messages:
        parts = [{"type": "image"} if p["type"] == "image" else p for p in msg["content"]]
        messages.append({"role": msg["role"], "content": parts})
    text = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    tok = getattr(tokenizer, "tokenizer", tokenizer)
    ids = tok(text, add_special_tokens=False)["input_ids"]
    pad_id = tok.convert_tokens_to_ids("<|image_pad|>")
    n_pad = sum(1 for i in ids if i == pad_id)
    # The rendered chat holds <|vision_start|><|image_pad|><|vision_end|> per image: the delimiters
    # are already counted once each, so only the pads are replaced.
    text_tokens = len(ids) - n_pad
    out["text_tokens"] = text_tokens
    out["total_tokens"] = text_tokens + sum(i.tokens for i in prepared.images)
    return out


def sizes_summary(sizes: Iterable[str]) -> str:
    """``16 x 231x256 + 476x532 + 7 x 231x256``: distinct W x H sizes in first-seen order, with their counts."""
    counts: dict[str, int] = {}
    for size in sizes:
        counts[size] = counts.get(size, 0) + 1
    return " + ".join(size if n == 1 else f"{n} x {size}" for size, n in counts.items())


# A compact answer: the JSON skeleton is about 150 tokens with Qwen's tokenizer and a 100-word
# explanation about 130 more. Only the estimate uses it; --assume-completion-tokens overrides it.
DEFAULT_COMPLETION_TOKENS = 280


@dataclass
class BudgetReport:
    frames: int = 0
    skipped: int = 0
    bad_input: int = 0
    image_tokens: int = 0  # with the two delimiters of each image
    text_tokens: int | None = 0  # everything else the chat template renders, delimiters included
    prompt_tokens: int | None = 0  # what the engine reports: text tokens + the images' pad tokens
    per_frame: list[dict[str, Any]] = field(default_factory=list)

    def totals(
        self,
        *,
        completion_tokens_per_frame: int = DEFAULT_COMPLETION_TOKENS,
        tokens_per_s: float | None = None,
        gpus_per_replica: int = 1,
    ) -> dict[str, Any]:
        prompt = self.prompt_tokens
        out: dict[str, Any] = {
            "frames": self.frames,
            "skipped": self.skipped,
            "bad_input": self.bad_input,
            "image_tokens": self.image_tokens,
            "text_tokens": self.text_tokens,
            "prompt_tokens": prompt,
            "prompt_tokens_per_frame": None if prompt is None or not self.frames else prompt / self.frames,
            "completion_tokens_assumed": completion_tokens_per_frame * self.frames,
        }
        if tokens_per_s:
            known = prompt if prompt is not None else self.image_tokens
            total = known + completion_tokens_per_frame * self.frames
            hours = total / tokens_per_s / 3600.0
            out.update(
                {
                    "tokens_per_s_assumed": tokens_per_s,
                    "gpus_per_replica": gpus_per_replica,
                    "replica_hours": hours,
                    "gpu_hours": hours * gpus_per_replica,
                    "estimate_counts_text": prompt is not None,
                }
            )
        return out


def token_budget(
    frames: Iterable[Any], policy: ImagePolicy, tokenizer: Any | None = None
) -> Iterator[BudgetReport]:
    """Render every frame's prompt without decoding a pixel and add up its tokens.

    Yields the running report after each frame (the CLI prints progress from it); the last one is
    the total. Frames without a future are counted as skipped, as ``run`` would skip them.
    """
    known = 0 if tokenizer is not None else None
    report = BudgetReport(text_tokens=known, prompt_tokens=known)
    for item in frames:
        if isinstance(item, ReaderIssue):
            report.bad_input += 1
        elif item.future_xy is None:
            report.skipped += 1
        else:
            counts = prompt_tokens(render_annotation_prompt(item, policy, decode_images=False), tokenizer)
            report.frames += 1
            report.image_tokens += counts["image_tokens"]
            if report.text_tokens is not None and report.prompt_tokens is not None:
                report.text_tokens += counts["text_tokens"]
                report.prompt_tokens += counts["total_tokens"]
            report.per_frame.append(
                {
                    "key": str(item.key),
                    "images_wxh": [f"{i['width']}x{i['height']}" for i in counts["images"]],
                    "image_tokens": counts["image_tokens"],
                    "text_tokens": counts["text_tokens"],
                    "prompt_tokens": counts["total_tokens"],
                }
            )
        yield report
