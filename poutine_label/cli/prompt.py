"""``poutine-label prompt``: render the annotation prompt of one frame, with its token count."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from poutine_label.budget import load_tokenizer, prompt_tokens
from poutine_label.cli.options import (
    CURRENT_FRONT_PIXELS_HELP,
    OTHER_MAX_SIZE_HELP,
    image_policy_options,
    parse_kv,
)
from poutine_label.cli.output import OutputFormat, emit_json, stdout
from poutine_label.errors import ConfigError
from poutine_label.frames import Frame, FrameKey
from poutine_label.plugins import ReaderOptions, open_reader
from poutine_label.prompts import render_annotation_prompt


def prompt_command(
    dataset: Annotated[str, typer.Option("--dataset", "-d", help="reader name")],
    root: Annotated[Path, typer.Option("--root", help="dataset folder")],
    key: Annotated[str | None, typer.Option("--key", help="frame key; default: the first frame")] = None,
    split: Annotated[str | None, typer.Option("--split")] = None,
    model: Annotated[
        str | None, typer.Option("--model", help="count text tokens with this model's tokenizer")
    ] = None,
    reader_opt: Annotated[
        list[str] | None, typer.Option("--reader-opt", help="reader option KEY=VALUE")
    ] = None,
    current_front_pixels: Annotated[
        str, typer.Option("--current-front-pixels", help=CURRENT_FRONT_PIXELS_HELP)
    ] = "512x512",
    other_max_size: Annotated[str, typer.Option("--other-max-size", help=OTHER_MAX_SIZE_HELP)] = "256x256",
    fmt: Annotated[OutputFormat, typer.Option("--format", help="table (text) or json")] = OutputFormat.table,
) -> None:
    """Print the system prompt and user turn of one frame, each image's token count and the total."""
    wanted = FrameKey.parse(key) if key else None
    reader = open_reader(dataset, root, ReaderOptions(extra=parse_kv(reader_opt, "--reader-opt")))
    frame = None
    for item in reader.iter_frames(split or (wanted.split if wanted else None)):
        if isinstance(item, Frame) and (wanted is None or item.key == wanted):
            frame = item
            break
    if frame is None:
        raise ConfigError(
            f"no frame {key or ''} in {root}".strip(), hint="list keys with `poutine-label datasets dump`"
        )
    policy = image_policy_options(current_front_pixels, other_max_size)
    prepared = render_annotation_prompt(frame, policy, decode_images=False)
    counts = prompt_tokens(prepared, load_tokenizer(model) if model else None)
    system_turn, user_turn = prepared.text_only_messages()
    system = system_turn["content"][0]["text"]
    user = "".join(p["text"] for p in user_turn["content"])
    if fmt is OutputFormat.json:
        emit_json(
            {
                "key": str(frame.key),
                "system": system,
                "user": user,
                "prompt_hash": prepared.template.hash,
                **counts,
            }
        )
        return
    out = stdout()
    out.rule(f"system ({prepared.template.name}/{prepared.template.variant})")
    out.print(system, markup=False, highlight=False)
    out.rule(f"user ({frame.key})")
    out.print(user, markup=False, highlight=False)
    out.rule("tokens")
    for img in counts["images"]:
        out.print(
            f"t={img['t_s']:+.1f} s {img['camera']}: {img['native_width']}x{img['native_height']} -> "
            f"{img['width']}x{img['height']} px (W x H) -> {img['tokens']} tokens",
            markup=False,
            highlight=False,
        )
    out.print(f"image tokens (with 2 delimiters each): {counts['image_tokens']}", markup=False)
    if counts["total_tokens"] is not None:
        out.print(
            f"text tokens: {counts['text_tokens']}   total prompt tokens: {counts['total_tokens']}",
            markup=False,
        )
    else:
        out.print("text tokens: pass --model to count them with the model's tokenizer", markup=False)
