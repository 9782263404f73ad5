"""A tiny, randomly initialised Qwen2.5-VL checkpoint for tests and the offline demo.

:func:`build_tiny_qwen25vl` writes a folder that ``transformers.AutoProcessor.from_pretrained`` and
``Qwen2_5_VLForConditionalGeneration.from_pretrained`` (and vLLM) load like a real Qwen2.5-VL
checkpoint: the same architecture, special tokens, chat template and image processor, at a size
that builds in well under a second. Nothing is downloaded.

- The tokenizer is a byte-level BPE trained here, with Qwen2's pre-tokenizer, on a small built-in
  corpus (the annotation system prompt, the schema's keys and labels, digits, driving words). Qwen's
  special tokens come after the learned vocabulary, as in the real tokenizer.
- The chat template is the official Qwen2-VL / Qwen2.5-VL one.
- The model has two text layers of width 128 with two attention heads (head dim 64, which vLLM's
  CPU attention needs) and a two-block vision tower of width 32.

The weights are random: the model's answers are meaningless. It exists so that the whole engine
path (processor, image tokens, constrained decoding) runs on a CPU in seconds.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

# The official Qwen2-VL / Qwen2.5-VL chat template (chat_template.json of Qwen/Qwen2.5-VL-*-Instruct).
QWEN2_VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

ENDOFTEXT = "<|endoftext|>"
IM_START = "<|im_start|>"
IM_END = "<|im_end|>"
VISION_START = "<|vision_start|>"
VISION_END = "<|vision_end|>"
IMAGE_PAD = "<|image_pad|>"
VIDEO_PAD = "<|video_pad|>"
SPECIAL_TOKENS = (ENDOFTEXT, IM_START, IM_END, VISION_START, VISION_END, IMAGE_PAD, VIDEO_PAD)

# Qwen2's pre-tokenizer split (tokenizer.json of Qwen/Qwen2.5-VL-*): digits are split one by one.
QWEN2_SPLIT_PATTERN = (
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"
    r"|\s*[\r\n]+|\s+(?!\S)|\s+"
)

BPE_VOCAB_SIZE = 640  # 256 byte symbols + merges; the special tokens come on top

TEXT_HIDDEN = 128
TEXT_LAYERS = 2
TEXT_HEADS = 2  # head dim 128 / 2 = 64 (vLLM's CPU attention rejects 16)
TEXT_KV_HEADS = 1
TEXT_INTERMEDIATE = 256
MROPE_SECTION = [16, 8, 8]  # sums to head_dim / 2
VISION_HIDDEN = 32

_DRIVING_TEXT = """\
The ego vehicle keeps its lane and speed on a clear road.
The ego vehicle slows down because a pedestrian is crossing at the intersection ahead.
A cyclist rides in the bike lane on the right, so the ego vehicle keeps a safe distance.
The traffic light turns red and the ego vehicle decelerates to stop at the stop line.
A parked car opens its door, so the ego vehicle shifts left within the lane.
Construction cones close the right lane; the ego vehicle changes lanes to the left.
An emergency vehicle with its siren on approaches from behind; the ego vehicle yields and pulls over.
Heavy rain and fog reduce visibility, so the ego vehicle drives slowly.
A truck merges from the left lane and conflicts with the ego path; the ego vehicle brakes.
The ego vehicle turns left at the junction after oncoming traffic clears.
The ego vehicle turns right onto the side street and follows the lane.
A bus stops at the bus stop; the ego vehicle waits behind it, then passes.
A dog runs onto the road; the ego vehicle brakes hard to avoid the animal.
Road debris and a pothole ahead: the ego vehicle steers around the hazard.
The ego vehicle accelerates on the highway entrance ramp to merge with traffic.
The ego vehicle reverses out of a parking space in the parking lot.
No critical objects affect the trajectory; the ego vehicle goes straight at constant speed.
Image 1 of 3 (t = -1.0 s, camera front): Image 2 of 3 (t = -0.5 s, camera front_left):
Image 3 of 3 (t = +0.0 s, camera front_right): camera side_left, side_right, rear, rear_left, rear_right.
Current high-level intent: go straight. Current high-level intent: go left. Current high-level intent: go right.
4-second past trajectory (16 steps at 4 Hz, t = -3.75 ... 0.00 s; [x, y] in metres):
[-12.50, 0.25], [-9.75, 0.10], [-6.00, -0.05], [-3.25, 0.00], [0.00, 0.00]
Expert 5-second future trajectory (20 steps at 4 Hz, t = 0.25 ... 5.00 s; same frame):
[1.25, 0.00], [2.50, 0.01], [3.75, -0.02], [5.00, -0.08], [6.25, 0.12], [7.50, 0.35], [8.75, 0.64]
0 1 2 3 4 5 6 7 8 9 10 25 50 75 100 0.0 0.5 -0.5 1.0 -1.0 +1.0 { } [ ] ( ) , : " ' . ; - + =
speed ego vehicle pedestrian cyclist car truck bus motorcyclist scooter van lane road intersection
traffic light sign crosswalk stop yield merge brake slow fast ahead behind left right front rear
"""


def _schema_strings() -> list[str]:
    """Keys and labels of the answer schema, and example answers in the compact JSON xgrammar emits."""
    from poutine_label.schemas import COMMAND_LABELS, CRITICAL_OBJECT_CLASSES, SPEED_LABELS

    lines = [" ".join(CRITICAL_OBJECT_CLASSES), " ".join(SPEED_LABELS), " ".join(COMMAND_LABELS)]
    for i, command in enumerate(COMMAND_LABELS):
        speed = SPEED_LABELS[i % len(SPEED_LABELS)]
        answer = {
            "critical_objects": {
                name: "yes" if (j + i) % 3 == 0 else "no" for j, name in enumerate(CRITICAL_OBJECT_CLASSES)
            },
            "explanation": "The ego vehicle keeps its lane because a pedestrian is crossing ahead.",
            "meta_behaviour": {"speed": speed, "command": command},
        }
        lines.append(json.dumps(answer))
        lines.append(json.dumps(answer, separators=(",", ":")))
        lines.append(json.dumps(answer, indent=2))
    return lines


def training_corpus() -> list[str]:
    """The text the tiny tokenizer is trained on (fixed, so that the tokenizer is deterministic)."""
    from poutine_label.prompts import load_prompt

    corpus = [load_prompt("annotation").render_system()]
    corpus.extend(_schema_strings())
    corpus.extend(_DRIVING_TEXT.splitlines())
    corpus.append("You are a helpful assistant.")
    return corpus


def _build_tokenizer() -> Any:
    from tokenizers import (
        AddedToken,
        Regex,
        Tokenizer,
        decoders,
        models,
        normalizers,
        pre_tokenizers,
        trainers,
    )
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token=None, fuse_unk=False, byte_fallback=False))
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(QWEN2_SPLIT_PATTERN), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False),
        ]
    )
    # The ByteLevel decoder takes no options (tokenizers ignores keyword arguments to it).
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=BPE_VOCAB_SIZE,
        min_frequency=2,
        show_progress=False,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        special_tokens=[],
    )
    tok.train_from_iterator(training_corpus(), trainer=trainer)
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])

    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token=IM_END,
        pad_token=ENDOFTEXT,
        # As in Qwen's tokenizer_config.json ("additional_special_tokens"; transformers 5 renames it).
        extra_special_tokens=[t for t in SPECIAL_TOKENS if t != ENDOFTEXT],
        unk_token=None,
        bos_token=None,
        model_max_length=32768,
        padding_side="left",
        clean_up_tokenization_spaces=False,
        errors="replace",
        split_special_tokens=False,
    )
    tokenizer.chat_template = QWEN2_VL_CHAT_TEMPLATE
    return tokenizer


def _model_card(vocab_size: int, n_params: int, seed: int) -> str:
    return f"""\
---
library_name: transformers
pipeline_tag: image-text-to-text
tags:
- test-fixture
- random-weights
---

# tiny-qwen2.5-vl (random weights)

**This model has random weights. It is for testing and demos only: its outputs are meaningless.**

It was generated by `poutine_label.synthetic.tiny_qwen.build_tiny_qwen25vl(seed={seed})` without any
download or training. It has the Qwen2.5-VL architecture (`Qwen2_5_VLForConditionalGeneration`), the
official Qwen2-VL chat template, Qwen's special tokens and the Qwen2-VL image processor, at a tiny
size, so that loading, prompting, image tokens and constrained decoding can be tested on a CPU:

- text: {TEXT_LAYERS} layers, hidden {TEXT_HIDDEN}, {TEXT_HEADS} attention heads (head dim {TEXT_HIDDEN // TEXT_HEADS}), {TEXT_KV_HEADS} KV head(s), M-RoPE sections {MROPE_SECTION};
- vision: 2 blocks, hidden {VISION_HIDDEN}, patch 14, spatial merge 2, temporal patch 2;
- tokenizer: byte-level BPE trained locally on a few kilobytes of driving text, {vocab_size} tokens;
- {n_params:,} parameters in all.

Do not use it to label data, evaluate anything, or train on its outputs.
"""


def build_tiny_qwen25vl(out_dir: Path, *, seed: int = 0) -> Path:
    """Write a tiny randomly initialised Qwen2.5-VL checkpoint (model, processor, card) into ``out_dir``.

    The same ``seed`` gives the same weights and tokenizer, hence the same outputs. Returns ``out_dir``.
    """
    import torch
    from transformers import (
        GenerationConfig,
        Qwen2_5_VLConfig,
        Qwen2_5_VLForConditionalGeneration,
        Qwen2_5_VLProcessor,
        Qwen2VLImageProcessor,
        Qwen2VLVideoProcessor,
    )
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    tokenizer = _build_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    vocab_size = len(tokenizer)

    config = Qwen2_5_VLConfig(
        text_config={
            "vocab_size": vocab_size,
            "hidden_size": TEXT_HIDDEN,
            "intermediate_size": TEXT_INTERMEDIATE,
            "num_hidden_layers": TEXT_LAYERS,
            "num_attention_heads": TEXT_HEADS,
            "num_key_value_heads": TEXT_KV_HEADS,
            "max_position_embeddings": 32768,
            "max_window_layers": TEXT_LAYERS,
            # M-RoPE, in transformers 5's form (a hub config's rope_scaling {"type": "mrope"} loads as this).
            "rope_parameters": {
                "rope_type": "default",
                "mrope_section": list(MROPE_SECTION),
                "rope_theta": 1000000.0,
            },
            "bos_token_id": ids[ENDOFTEXT],
            "eos_token_id": ids[IM_END],
            "pad_token_id": ids[ENDOFTEXT],
        },
        vision_config={
            "depth": 2,
            "hidden_size": VISION_HIDDEN,
            "intermediate_size": 2 * VISION_HIDDEN,
            "num_heads": 2,
            "in_channels": 3,
            "out_hidden_size": TEXT_HIDDEN,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 112,
            "tokens_per_second": 2,
            "fullatt_block_indexes": [1],
        },
        image_token_id=ids[IMAGE_PAD],
        video_token_id=ids[VIDEO_PAD],
        vision_start_token_id=ids[VISION_START],
        vision_end_token_id=ids[VISION_END],
        tie_word_embeddings=False,
    )

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = Qwen2_5_VLForConditionalGeneration(config).eval()
    model.generation_config = GenerationConfig(
        bos_token_id=ids[ENDOFTEXT],
        eos_token_id=ids[IM_END],
        pad_token_id=ids[ENDOFTEXT],
        do_sample=False,
    )
    model.save_pretrained(out, safe_serialization=True)

    processor = Qwen2_5_VLProcessor(
        image_processor=Qwen2VLImageProcessor(),
        tokenizer=tokenizer,
        video_processor=Qwen2VLVideoProcessor(),
        chat_template=QWEN2_VL_CHAT_TEMPLATE,
    )
    processor.save_pretrained(out)

    n_params = sum(p.numel() for p in model.parameters())
    (out / "README.md").write_text(_model_card(vocab_size, n_params, seed), encoding="utf-8")
    return out
