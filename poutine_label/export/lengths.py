"""Token lengths of exported samples, so that a trainer's length limits can be set from them.

Trainers cut or drop what exceeds their limits, often silently or with defaults far below these
samples (verl's ``data.max_prompt_length`` is 512 and filters every GRPO prompt of about 1.4 K
tokens; its SFT ``max_length`` of 1024 with ``truncation="error"`` rejects a 2.7 K-token chain of
thought). The export therefore measures every sample as Qwen2.5-VL sees it and reports the longest:

* image tokens by the Qwen2.5-VL resize rule on the written image's size, plus the two delimiters;
* text tokens with a tokenizer when one is given (``--tokenizer``) or the trained model's is in the
  local Hugging Face cache, plus 5 tokens per turn for the
  chat template (``<|im_start|>``, role, newline, ``<|im_end|>``, newline) and 3 for the generation
  prompt; without one, the UTF-8 byte count, an upper bound for any byte-level BPE tokenizer (each
  token covers at least one byte), labelled as such.

``prompt`` is the trajectory-only prompt of a trajectory-only or GRPO sample (system and user turn,
with the generation prompt: what GRPO's prompt length limit must cover); ``sample`` is the whole
conversation of any sample (what SFT's ``max_length`` or ``cutoff_len`` must cover).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from poutine_label.budget import (
    BYTE_BOUND,
    GENERATION_PROMPT,
    IMAGE_DELIMITERS,
    TURN_OVERHEAD,
    load_tokenizer,
)
from poutine_label.export.images import ImageWriter
from poutine_label.export.samples import Sample
from poutine_label.export.sft import IMAGE_TAG
from poutine_label.images import image_tokens

TRAINED_MODEL = "Qwen/Qwen2.5-VL-3B-Instruct"  # the paper's base model, counted with when it is cached


@dataclass
class Longest:
    tokens: int = 0
    key: str | None = None

    def offer(self, tokens: int, key: str) -> None:
        if tokens > self.tokens:
            self.tokens, self.key = tokens, key


@dataclass
class LengthMeter:
    """Measures each sample; ``image_size`` maps an export image path to its (width, height)."""

    image_size: Callable[[str], tuple[int, int]]
    tokenizer: Any | None = None
    tokenizer_name: str | None = None
    prompt: Longest = field(default_factory=Longest)
    sample: Longest = field(default_factory=Longest)

    @classmethod
    def for_images(cls, images: ImageWriter, tokenizer: str | None = None) -> LengthMeter:
        """A meter for the images ``images`` writes; text counted with ``tokenizer`` if given, else
        with the trained model's tokenizer when it is in the local Hugging Face cache."""
        tokenizer = tokenizer or cached_model(TRAINED_MODEL)
        if tokenizer is None:
            return cls(images.size)
        return cls(images.size, load_tokenizer(tokenizer), tokenizer)

    def _text_tokens(self, text: str) -> int:
        if self.tokenizer is None:
            return len(text.encode("utf-8"))
        tok = getattr(self.tokenizer, "tokenizer", self.tokenizer)
        return len(tok(text, add_special_tokens=False)["input_ids"])

    def _turn(self, content: str, images: list[str]) -> int:
        pieces = content.split(IMAGE_TAG)
        tokens = TURN_OVERHEAD + sum(self._text_tokens(p) for p in pieces if p)
        for path in images[: len(pieces) - 1]:
            tokens += IMAGE_DELIMITERS + image_tokens(*self.image_size(path))
        return tokens

    def add(self, sample: Sample) -> None:
        images = list(sample.images)
        total = 0
        for i, message in enumerate(sample.messages):
            n_images = message["content"].count(IMAGE_TAG)
            total += self._turn(message["content"], images[:n_images])
            images = images[n_images:]
            if i == 1 and sample.kind in ("trajectory", "grpo"):  # system + the user turn
                self.prompt.offer(total + GENERATION_PROMPT, sample.key)
        if sample.kind == "grpo":
            total += GENERATION_PROMPT
        self.sample.offer(total, sample.key)

    def to_json(self) -> dict[str, Any]:
        counted = f"tokenizer {self.tokenizer_name}" if self.tokenizer is not None else BYTE_BOUND
        return {
            "longest_prompt_tokens": self.prompt.tokens,
            "longest_prompt_key": self.prompt.key,
            "longest_sample_tokens": self.sample.tokens,
            "longest_sample_key": self.sample.key,
            "text_tokens": counted,
            "tokenizer": self.tokenizer_name if self.tokenizer is not None else None,
        }


def cached_model(repo_id: str) -> str | None:
    """The local snapshot folder of a hub model whose tokenizer is cached, or None (no download)."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    found = try_to_load_from_cache(repo_id, "tokenizer_config.json")
    return str(Path(found).parent) if isinstance(found, str) else None
