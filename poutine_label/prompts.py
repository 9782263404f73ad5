"""Prompt templates from ``prompts/`` and their rendering into chat messages.

A prompt folder holds ``prompt.toml`` (template files, decimals, named variants) and Jinja templates.
The annotation system prompt is the paper's text; a variant fills the two phrases the paper's figure
caption says were changed for CoVLA. The folder holds the ``default`` variants; a reader ships its
own (``Reader.prompt_variants``: CoVLA's ``covla``), looked up in that reader alone when the variant
is named after it. The user turn is rendered by ``user.jinja``: each image with its label
(time offset and camera), then the intent and the trajectories as fixed-decimal text.

Messages are OpenAI-style chat messages, typed in ``chat.py``. Image parts are
``{"type": "image", "image": PIL.Image, "uuid": "<ref>@WxH"}``;
each engine adapts that one part type (``image_pil`` for vLLM, a data URI for HTTP endpoints). The
fixed system prompt comes first so that engines with prefix caching share it across frames.

``PromptTemplate.hash`` covers the template sources, the variant variables and the decimals: it is
part of every caption id, so a changed prompt never silently mixes with old captions.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import jinja2
import numpy as np
from PIL import Image

from poutine_label.chat import ChatMessage, ContentPart, ImagePart, TextMessage, TextPart
from poutine_label.errors import ConfigError
from poutine_label.frames import Frame, View
from poutine_label.hashing import content_hash
from poutine_label.images import ImagePolicy, image_tokens
from poutine_label.plugins import READERS_GROUP, PluginInfo, iter_plugins, plugins
from poutine_label.resources import prompts_dir

_IMAGE_SENTINEL = "\x00image:{index}\x00"
_IMAGE_SPLIT = re.compile(r"\x00image:(\d+)\x00")


def format_xy(arr: np.ndarray | None, decimals: int) -> str:
    """``[x, y], [x, y], ...`` with fixed decimals (``none`` when there is no trajectory)."""
    if arr is None:
        return "none"
    fmt = f"[{{:.{decimals}f}}, {{:.{decimals}f}}]"
    # Rounding first and adding 0.0 turns -0.0 (and -0.001) into 0.0: the origin prints as [0.00, 0.00].
    return ", ".join(
        fmt.format(round(float(x), decimals) + 0.0, round(float(y), decimals) + 0.0)
        for x, y in np.asarray(arr)
    )


def intent_text(intent: str) -> str:
    return intent.lower().replace("_", " ")


def _environment(directory: Path) -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(directory)),
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        autoescape=False,  # plain-text prompts, never HTML
    )


@dataclass(frozen=True)
class PromptTemplate:
    """One prompt (system + user templates) with one variant's variables."""

    name: str
    variant: str
    system_source: str
    user_source: str
    variables: dict[str, str]
    decimals: int
    directory: Path = field(compare=False)

    @property
    def hash(self) -> str:
        return content_hash(
            {
                "name": self.name,
                "variant": self.variant,
                "system": self.system_source,
                "user": self.user_source,
                "variables": self.variables,
                "decimals": self.decimals,
            }
        )

    def render_system(self) -> str:
        env = _environment(self.directory)
        return env.from_string(self.system_source).render(**self.variables)

    def render_user_text(self, frame: Frame, views: list[View]) -> str:
        env = _environment(self.directory)
        env.globals["image"] = lambda index: _IMAGE_SENTINEL.format(index=index)
        return env.from_string(self.user_source).render(
            views=views,
            intent=intent_text(frame.intent),
            past=format_xy(frame.past_xy, self.decimals),
            future=format_xy(frame.future_xy, self.decimals),
            speed_mps=f"{frame.speed_mps:.{self.decimals}f}",
            **self.variables,
        )


class UnknownVariantError(ConfigError):
    """A frame or option names a prompt variant the prompt folder does not have."""


def _reader_variants(info: PluginInfo, name: str) -> dict[str, dict[str, str]]:
    """The variants of prompt ``name`` that one installed reader ships (loads that reader alone)."""
    shipped = getattr(info.load(), "prompt_variants", {}).get(name, {})
    return {str(v): {str(k): str(x) for k, x in dict(variables).items()} for v, variables in shipped.items()}


@lru_cache(maxsize=8)
def shipped_variants(name: str) -> dict[str, tuple[str, dict[str, str]]]:
    """The variants of prompt ``name`` that every installed reader ships (``Reader.prompt_variants``),
    as ``{variant: (reader, variables)}``; this loads every reader (see :func:`shipped_variant`).
    Two readers shipping one variant name differently is an error naming both."""
    found: dict[str, tuple[str, dict[str, str]]] = {}
    for info in iter_plugins(READERS_GROUP):
        for variant, values in _reader_variants(info, name).items():
            if variant in found and found[variant][1] != values:
                raise ConfigError(
                    f"prompt {name!r}: readers {found[variant][0]!r} and {info.name!r} both ship a "
                    f"variant {variant!r}, with different text",
                    hint="rename one of the variants",
                )
            found[variant] = (info.name, values)
    return found


@lru_cache(maxsize=32)
def shipped_variant(name: str, variant: str) -> dict[str, str] | None:
    """The variables of ``variant`` of prompt ``name`` as a reader ships it, or None. A variant named
    after its reader (CoVLA's ``covla``) is that reader's, and only that reader is loaded; any other
    name is looked up among every installed reader (:func:`shipped_variants`)."""
    owner = plugins(READERS_GROUP).get(variant)
    if owner is not None:
        own = _reader_variants(owner, name).get(variant)
        if own is not None:
            return own
    found = shipped_variants(name).get(variant)
    return None if found is None else dict(found[1])


def variant_variables(
    name: str, variant: str, variants: dict[str, Any], manifest_path: Path
) -> dict[str, str]:
    """A variant's variables: from the prompt folder's ``prompt.toml``, else from the reader that
    ships it (so a new reader needs no edit of the shared prompt folder). ``UnknownVariantError``
    when neither has it."""
    if variant in variants:
        return {str(k): str(v) for k, v in dict(variants[variant]).items()}
    shipped = shipped_variant(name, variant)
    if shipped is not None:
        return shipped
    raise UnknownVariantError(
        f"prompt {name!r} has no variant {variant!r}",
        hint=f"variants in {manifest_path}: {sorted(variants)}; "
        f"shipped by readers: {sorted(shipped_variants(name))}",
    )


@lru_cache(maxsize=32)
def load_prompt(
    name: str = "annotation", variant: str = "default", directory: str | None = None
) -> PromptTemplate:
    base = Path(directory) if directory else prompts_dir() / name
    manifest_path = base / "prompt.toml"
    if not manifest_path.is_file():
        raise ConfigError(f"prompt {name!r}: {manifest_path} not found", hint="check POUTINE_LABEL_PROMPTS")
    manifest = tomllib.loads(manifest_path.read_text(encoding="utf-8"))
    variables = variant_variables(name, variant, manifest.get("variants", {}), manifest_path)
    return PromptTemplate(
        name=name,
        variant=variant,
        system_source=(base / manifest["system"]).read_text(encoding="utf-8"),
        user_source=(base / manifest["user"]).read_text(encoding="utf-8"),
        variables=variables,
        decimals=int(manifest.get("decimals", 2)),
        directory=base,
    )


@dataclass(frozen=True)
class PreparedImage:
    camera: str
    t_s: float
    ref: str
    native_size: tuple[int, int]
    size: tuple[int, int]
    tokens: int

    def columns(self) -> dict[str, Any]:
        """The image as the store's ``images`` column holds it (and ``prompt`` prints it)."""
        return {
            "camera": self.camera,
            "t_s": self.t_s,
            "ref": self.ref,
            "native_width": self.native_size[0],
            "native_height": self.native_size[1],
            "width": self.size[0],
            "height": self.size[1],
            "tokens": self.tokens,
        }


@dataclass
class PreparedPrompt:
    """A frame rendered for an engine: messages with decoded images, plus what is needed to store it."""

    frame: Frame
    template: PromptTemplate
    messages: list[ChatMessage]
    images: list[PreparedImage]

    @property
    def image_tokens(self) -> int:
        # + 2 for <|vision_start|> and <|vision_end|> around each image.
        return sum(img.tokens + 2 for img in self.images)

    def text_only_messages(self) -> list[TextMessage]:
        """Messages with each image replaced by a placeholder (for display and token counting)."""
        out: list[TextMessage] = []
        for msg in self.messages:
            parts: list[TextPart] = [
                {"type": "text", "text": "<image>"} if p["type"] == "image" else p for p in msg["content"]
            ]
            out.append({"role": msg["role"], "content": parts})
        return out


def render_annotation_prompt(
    frame: Frame,
    policy: ImagePolicy | None = None,
    template: PromptTemplate | None = None,
    *,
    decode_images: bool = True,
) -> PreparedPrompt:
    """Render a frame into the annotation chat: system prompt, then images with labels and trajectories.

    With ``decode_images=False`` no pixel is decoded (sizes come from the policy): this is what the
    token budget and ``poutine-label prompt`` use.
    """
    policy = policy or ImagePolicy()
    template = template or load_prompt("annotation", frame.prompt_variant)
    views = frame.view_order()
    text = template.render_user_text(frame, views)
    pieces = _IMAGE_SPLIT.split(text)
    content: list[ContentPart] = []
    images: list[PreparedImage] = []
    used: set[int] = set()
    for i, piece in enumerate(pieces):
        if i % 2 == 0:
            if piece:
                content.append({"type": "text", "text": piece})
            continue
        index = int(piece)
        if index in used or index >= len(views):
            raise ConfigError(f"prompt {template.name!r}: image({index}) used twice or out of range")
        used.add(index)
        view = views[index]
        resize = policy.resize_for(is_current_front=view is frame.current_front)
        size = resize.output_size(view.width, view.height)
        part: ImagePart = {"type": "image", "image": None, "uuid": ""}
        if decode_images:
            img: Image.Image = view.load(resize)
            size = img.size
            part["image"] = img
        # A stable media id (the view's reference at this size) lets vLLM skip hashing the pixels
        # and reuse its processed-image cache when the same view recurs (history frames do).
        part["uuid"] = f"{view.source.ref}@{size[0]}x{size[1]}"
        content.append(part)
        images.append(
            PreparedImage(
                camera=view.camera,
                t_s=view.t_s,
                ref=view.source.ref,
                native_size=(view.width, view.height),
                size=size,
                tokens=image_tokens(*size),
            )
        )
    if len(used) != len(views):
        raise ConfigError(
            f"prompt {template.name!r} must place every image exactly once ({len(views)} views)"
        )
    messages: list[ChatMessage] = [
        {"role": "system", "content": [{"type": "text", "text": template.render_system()}]},
        {"role": "user", "content": content},
    ]
    return PreparedPrompt(frame=frame, template=template, messages=messages, images=images)
