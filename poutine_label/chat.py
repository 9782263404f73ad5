"""The chat messages engines read: OpenAI-style roles and content parts, typed.

A prompt (``prompts.py``) is a list of :class:`ChatMessage`; each message's content is a list of
:class:`TextPart` and :class:`ImagePart`. An image part carries the decoded image (``None`` when
the prompt was rendered without pixels, for token budgets) and ``uuid``, a stable id of the view
at its size (the view's reference and ``WxH``): vLLM takes it as the media id, so the same view
recurring in another frame's window reuses its processed image instead of hashing the pixels.
Engines adapt these parts to their own API (``image_pil`` for vLLM, data URIs for HTTP servers).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, TypedDict

if TYPE_CHECKING:
    from PIL import Image


class TextPart(TypedDict):
    type: Literal["text"]
    text: str


class ImagePart(TypedDict):
    type: Literal["image"]
    image: Image.Image | None
    uuid: str


ContentPart = TextPart | ImagePart


class ChatMessage(TypedDict):
    role: Literal["system", "user", "assistant"]
    content: list[ContentPart]


class TextMessage(TypedDict):
    """A :class:`ChatMessage` whose images were replaced by text placeholders (for display)."""

    role: Literal["system", "user", "assistant"]
    content: list[TextPart]
