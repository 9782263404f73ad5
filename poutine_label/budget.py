"""Token arithmetic for prompts: image tokens by the Qwen2.5-VL resize rule, text tokens by a tokenizer.

The text count renders the chat exactly as the model's chat template would (one
``<|image_pad|>`` per image), tokenizes it, and swaps each placeholder for the image's real token
count. Without a tokenizer (no ``--model``, or one that is not available here) the text is
counted as its UTF-8 bytes plus Qwen's chat-template tokens: an upper bound for any byte-level
BPE tokenizer (each token covers at least one byte), labelled as such.

``token_budget`` is ``poutine-label run --dry-run``: every prompt of a dataset rendered without an
engine (and without decoding images), with totals and a GPU-hours estimate for a throughput the
user gives.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from poutine_label.chat import ChatMessage
from poutine_label.errors import ConfigError, MissingExtraError, ModelUnavailableError
from poutine_label.frames import ReaderIssue
from poutine_label.images import ImagePolicy
from poutine_label.plugins.engines.common import model_unavailable, require_model
from poutine_label.prompts import PreparedPrompt, render_annotation_prompt

# Qwen's chat template around the text: per turn <|im_start|>, the role, a newline, <|im_end|> and a
# newline; the generation prompt <|im_start|>assistant and a newline; <|vision_start|> and
# <|vision_end|> around each image's pads.
TURN_OVERHEAD = 5
GENERATION_PROMPT = 3
IMAGE_DELIMITERS = 2
BYTE_BOUND = "upper bound (UTF-8 bytes)"


def load_tokenizer(model: str) -> Any:
    """The tokenizer (with chat template) of a local folder or cached hub model; a
    :class:`ModelUnavailableError` when the model is not there (``engines/common.py``)."""
    try:
        from transformers import AutoProcessor, AutoTokenizer
    except ImportError as exc:
        raise MissingExtraError("transformers", "transformers") from exc
    require_model(model)
    try:
        return AutoProcessor.from_pretrained(model)
    except Exception as exc:  # processors are optional; a plain tokenizer also has the chat template
        unavailable = model_unavailable(model, exc)
        if unavailable is not None:
            raise unavailable from exc
    try:
        return AutoTokenizer.from_pretrained(model)
    except Exception as exc:
        unavailable = model_unavailable(model, exc)
        first = (str(exc).strip().splitlines() or [""])[0]
        raise unavailable or ConfigError(
            f"{model}: no tokenizer could be loaded ({type(exc).__name__}: {first})",
            hint="pass a checkpoint folder or hub id that has its tokenizer files (tokenizer.json, tokenizer_config.json)",
        ) from exc


def text_token_bound(messages: list[ChatMessage]) -> int:
    """The text tokens of ``messages`` (images' delimiters and the generation prompt included, the
    images' pads not) as at most a byte-level BPE tokenizer with Qwen's chat template makes them."""
    total = GENERATION_PROMPT
    for message in messages:
        total += TURN_OVERHEAD
        for part in message["content"]:
            if part["type"] == "image":
                total += IMAGE_DELIMITERS
            else:
                total += len(part["text"].encode("utf-8"))
    return total


def budget_tokenizer(model: str | None) -> tuple[Any | None, str, str | None]:
    """What ``run --dry-run`` counts text with: the tokenizer (None: the byte bound), its label,
    and one line for stderr when the count is the bound (the reason, and how to count exactly)."""
    if not model:
        return (
            None,
            BYTE_BOUND,
            f"text tokens are an {BYTE_BOUND}: --model with a local tokenizer counts them exactly",
        )
    try:
        return load_tokenizer(model), f"tokenizer {model}", None
    except ModelUnavailableError as exc:
        line = f"text tokens are an {BYTE_BOUND}: {exc}; to count them exactly, {exc.hint}"
        return None, BYTE_BOUND, line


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
    text_counted: str = BYTE_BOUND  # "tokenizer NAME", or the byte bound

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
            "text_tokens_counted": self.text_counted,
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
    frames: Iterable[Any], policy: ImagePolicy, tokenizer: Any | None = None, text_counted: str = BYTE_BOUND
) -> Iterator[BudgetReport]:
    """Render every frame's prompt without decoding a pixel and add up its tokens.

    Yields the running report after each frame (the CLI prints progress from it); the last one is
    the total. Frames without a future are counted as skipped, as ``run`` would skip them. Without
    a tokenizer the text is counted by :func:`text_token_bound`.
    """
    report = BudgetReport(text_counted=text_counted if tokenizer is not None else BYTE_BOUND)
    for item in frames:
        if isinstance(item, ReaderIssue):
            report.bad_input += 1
        elif item.future_xy is None:
            report.skipped += 1
        else:
            prepared = render_annotation_prompt(item, policy, decode_images=False)
            counts = prompt_tokens(prepared, tokenizer)
            if tokenizer is None:
                counts["text_tokens"] = text_token_bound(prepared.messages)
                counts["total_tokens"] = counts["text_tokens"] + sum(i.tokens for i in prepared.images)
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
