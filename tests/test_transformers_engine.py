"""The transformers engine on the tiny random Qwen2.5-VL: constrained JSON, batching, counts, errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("xgrammar")
from PIL import Image

from poutine_label.answers import RetryPolicy, answer_requests, validate_answer
from poutine_label.errors import ConfigError, EngineError, MissingExtraError, ModelUnavailableError
from poutine_label.frames import Frame, FrameKey, View
from poutine_label.hashing import bytes_hash
from poutine_label.images import DecodedImage, ImagePolicy, image_tokens
from poutine_label.plugins import EngineConfig, GenerationRequest, SamplingParams, get_engine
from poutine_label.plugins.engines.transformers_engine import (
    TransformersEngine,
    TransformersOptions,
)
from poutine_label.prompts import load_prompt, render_annotation_prompt
from poutine_label.schemas import EXPLANATION_MAX_CHARS, published_schema

# Greedy answers of the random model take about 230 tokens (the JSON skeleton is most of it).
MAX_TOKENS = 512
SCHEMA = published_schema()
SYSTEM = load_prompt("annotation").render_system()


def _image(width: int, height: int, seed: int) -> Image.Image:
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return Image.fromarray(pixels)


def _messages(index: int, sizes: list[tuple[int, int]]) -> list[dict[str, Any]]:
    """Messages shaped like prompts.render_annotation_prompt: a system text part, then labels and images."""
    content: list[dict[str, Any]] = []
    for k, (w, h) in enumerate(sizes):
        content.append(
            {"type": "text", "text": f"Image {k + 1} of {len(sizes)} (t = -0.5 s, camera front): "}
        )
        content.append({"type": "image", "image": _image(w, h, seed=100 * index + k)})
        content.append({"type": "text", "text": "\n"})
    content.append({"type": "text", "text": f"Current high-level intent: go straight\nframe {index}\n"})
    return [
        {"role": "system", "content": [{"type": "text", "text": SYSTEM}]},
        {"role": "user", "content": content},
    ]


def _request(index: int, sizes: list[tuple[int, int]], **sampling: Any) -> GenerationRequest:
    sampling.setdefault("max_tokens", MAX_TOKENS)
    return GenerationRequest(f"req-{index}", _messages(index, sizes), SamplingParams(**sampling), SCHEMA)


SIZES = [
    [(56, 56), (84, 112)],
    [(140, 84)],
    [(112, 112), (56, 84)],
    [(84, 56), (168, 112)],
]


@pytest.fixture(scope="module")
def engine(tiny_model_dir: Path):
    eng = TransformersEngine(EngineConfig(str(tiny_model_dir), {"batch_size": "2", "device": "cpu"}))
    yield eng
    eng.close()


@pytest.fixture(scope="module")
def greedy_results(engine):
    requests = [_request(i, sizes) for i, sizes in enumerate(SIZES)]
    return requests, engine.generate(requests)


def _prompt_tokens(engine: TransformersEngine, request: GenerationRequest) -> int:
    """Prompt length of one request rendered alone (no padding)."""
    inputs = engine.processor.apply_chat_template(
        request.messages, tokenize=True, return_dict=True, return_tensors="pt", add_generation_prompt=True
    )
    return int(inputs["input_ids"].shape[1])


def test_constrained_answers_validate(greedy_results, engine) -> None:
    requests, results = greedy_results
    assert [r.request_id for r in results] == [r.request_id for r in requests]
    for request, result in zip(requests, results, strict=True):
        verdict = validate_answer(result.text, result.finish_reason)
        assert verdict.ok, (verdict.reason, verdict.detail, result.text)
        assert result.finish_reason == "stop"
        assert result.error is None
        assert 0 < result.completion_tokens < request.sampling.max_tokens
        assert result.latency_s is not None and result.latency_s > 0
        # Compact JSON: any_whitespace=False leaves single spaces after ':' and ','.
        assert "\n" not in result.text and "  " not in result.text
        assert len(engine.tokenizer.encode(result.text, add_special_tokens=False)) > 0


def test_prompt_tokens_count_images(greedy_results, engine) -> None:
    requests, results = greedy_results
    lengths = [_prompt_tokens(engine, r) for r in requests]
    assert [r.prompt_tokens for r in results] == lengths
    # Rendered without pixels, each image is <|vision_start|><|image_pad|><|vision_end|>; the
    # processor expands the one pad to the Qwen rule's count.
    for request, sizes, length in zip(requests, SIZES, lengths, strict=True):
        text = engine.tokenizer.apply_chat_template(
            request.messages, tokenize=False, add_generation_prompt=True
        )
        unexpanded = len(engine.tokenizer.encode(text, add_special_tokens=False))
        assert length == unexpanded + sum(image_tokens(w, h) - 1 for w, h in sizes)


def test_messages_are_not_mutated(engine) -> None:
    request = _request(0, SIZES[1], max_tokens=4)
    contents = [msg["content"] for msg in request.messages]
    parts = [list(c) for c in contents]
    engine.generate([request])
    assert [msg["content"] for msg in request.messages] == parts
    assert all(msg["content"] is c for msg, c in zip(request.messages, contents, strict=True))


def test_greedy_is_deterministic(greedy_results, engine) -> None:
    requests, first = greedy_results
    again = engine.generate(requests[:2])
    assert [r.text for r in again] == [r.text for r in first[:2]]


def test_sampling_is_seeded_and_valid(engine) -> None:
    # Sampling at temperature 1 is what the retry policy ends with; with random weights it produces
    # control bytes and special tokens, which the engine keeps out of constrained answers.
    requests = [
        _request(i, SIZES[i % 2], temperature=1.0, top_p=0.95, seed=3, max_tokens=1536) for i in range(2)
    ]
    first = engine.generate(requests)
    second = engine.generate(requests)
    assert [r.text for r in first] == [r.text for r in second]
    for result in first:
        verdict = validate_answer(result.text, result.finish_reason)
        assert verdict.ok, (verdict.reason, verdict.detail, result.text)
        assert len(json.loads(result.text)["explanation"]) <= EXPLANATION_MAX_CHARS


def test_max_tokens_gives_length_per_request(greedy_results, engine) -> None:
    _, greedy = greedy_results
    short = _request(0, SIZES[0], max_tokens=6)
    full = _request(1, SIZES[1])
    results = engine.generate([short, full])  # one batch (as in greedy_results), decoded to 512 tokens
    assert results[0].finish_reason == "length"
    assert results[0].completion_tokens == 6
    assert greedy[0].text.startswith(results[0].text) and len(results[0].text) < len(greedy[0].text)
    assert validate_answer(results[0].text, results[0].finish_reason).reason == "length"
    assert results[1].finish_reason == "stop"
    assert results[1].text == greedy[1].text


def test_stop_counts_eos_against_max_tokens(engine) -> None:
    messages = _messages(7, SIZES[1])
    pair = [GenerationRequest(name, messages, SamplingParams(max_tokens=MAX_TOKENS), SCHEMA) for name in "ab"]
    n = engine.generate(pair)[0].completion_tokens
    exact = GenerationRequest("exact", messages, SamplingParams(max_tokens=n + 1), SCHEMA)  # n tokens + EOS
    short = GenerationRequest("short", messages, SamplingParams(max_tokens=n), SCHEMA)
    got = engine.generate([exact, short])
    assert (got[0].finish_reason, got[0].completion_tokens) == ("stop", n)
    assert validate_answer(got[0].text, got[0].finish_reason).ok
    assert (got[1].finish_reason, got[1].completion_tokens) == ("length", n)
    assert got[1].text == got[0].text  # the whole answer, but its EOS did not fit


def test_render_annotation_prompt_end_to_end(engine) -> None:
    views = tuple(
        View(camera, t_s, 320, 240, DecodedImage(_image(320, 240, seed=k), f"img-{k}"))
        for k, (camera, t_s) in enumerate([("front", -0.5), ("front", 0.0), ("front_left", 0.0)])
    )
    frame = Frame(
        key=FrameKey("synthetic", "val", "scene-0", 0),
        views=views,
        past_xy=np.stack([np.linspace(-7.5, 0.0, 16), np.zeros(16)], axis=1),
        future_xy=np.stack([np.linspace(0.5, 10.0, 20), np.zeros(20)], axis=1),
        intent="GO_STRAIGHT",
        speed_mps=2.0,
        front_camera="front",
    )
    prepared = render_annotation_prompt(frame, ImagePolicy(current_front_pixels=112 * 84, other_max=(56, 56)))
    request = GenerationRequest("frame", prepared.messages, SamplingParams(max_tokens=MAX_TOKENS), SCHEMA)
    answers = answer_requests(engine, [request], RetryPolicy(max_attempts=2))
    assert answers[0].ok, (answers[0].reason, answers[0].detail)
    assert answers[0].attempts == 1
    assert answers[0].prompt_tokens == _prompt_tokens(engine, request)


def test_unstructured_runs(tiny_model_dir: Path) -> None:
    eng = TransformersEngine(EngineConfig(str(tiny_model_dir), {"structured": "false", "batch_size": 2}))
    try:
        requests = [_request(i, SIZES[i], max_tokens=24) for i in range(3)]
        results = eng.generate(requests)
    finally:
        eng.close()
    for result in results:
        assert isinstance(result.text, str)
        assert result.finish_reason in {"stop", "length"}
        assert 0 <= result.completion_tokens <= 24
        assert validate_answer(result.text, result.finish_reason).reason is not None  # not JSON


def test_info(engine, tiny_model_dir: Path) -> None:
    info = engine.info()
    assert info["model"] == str(tiny_model_dir)
    assert info["revision"] == bytes_hash((tiny_model_dir / "config.json").read_bytes())
    assert info["dtype"] == "float32"
    assert info["device"] == "cpu"
    assert set(info["versions"]) == {"torch", "transformers", "xgrammar"}
    assert all(info["versions"].values())


def test_batch_failure_raises_engine_error(engine, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("out of memory (simulated)")

    monkeypatch.setattr(engine.model, "generate", broken)
    with pytest.raises(EngineError, match=r"req-0.*out of memory \(simulated\)"):
        engine.generate([_request(0, SIZES[0])])


def test_registered_as_plugin() -> None:
    assert get_engine("transformers") is TransformersEngine


def test_missing_extra(monkeypatch: pytest.MonkeyPatch, tiny_model_dir: Path) -> None:
    monkeypatch.setitem(sys.modules, "xgrammar", None)
    with pytest.raises(MissingExtraError) as info:
        TransformersEngine(EngineConfig(str(tiny_model_dir)))
    assert info.value.package == "xgrammar" and info.value.extra == "transformers"


def test_missing_model_is_one_line_naming_it(tmp_path: Path) -> None:
    missing = tmp_path / "nothing-here"
    with pytest.raises(ModelUnavailableError, match="no such folder") as info:
        TransformersEngine(EngineConfig(str(missing), {"device": "cpu"}))
    assert str(missing) in str(info.value) and "\n" not in str(info.value)


def test_options_are_coerced() -> None:
    opts = TransformersOptions.parse(
        {"batch_size": "8", "structured": "no", "min_pixels": "3136", "max_pixels": 12544, "dtype": "BF16"}
    )
    assert (opts.batch_size, opts.structured, opts.min_pixels, opts.max_pixels) == (8, False, 3136, 12544)
    assert opts.dtype == "bfloat16" and opts.device == "auto" and opts.revision is None
    assert TransformersOptions.parse({}) == TransformersOptions()
    for bad in ({"batch_size": "0"}, {"structured": "maybe"}, {"dtype": "int8"}, {"batch_sise": 2}):
        with pytest.raises(ConfigError):
            TransformersOptions.parse(bad)
    with pytest.raises(ConfigError):
        TransformersOptions.parse({"min_pixels": 20000, "max_pixels": 10000})


def test_max_pixels_reaches_the_image_processor(tiny_model_dir: Path) -> None:
    eng = TransformersEngine(EngineConfig(str(tiny_model_dir), {"max_pixels": "12544"}))
    try:
        request = _request(0, [(532, 476)], max_tokens=2)
        result = eng.generate([request])[0]
        small = image_tokens(532, 476, max_pixels=12544)
        assert small < image_tokens(532, 476)
        inputs = eng.processor.apply_chat_template(
            request.messages, tokenize=True, return_dict=True, return_tensors="pt", add_generation_prompt=True
        )
        pad_id = eng.tokenizer.convert_tokens_to_ids("<|image_pad|>")
        assert int((inputs["input_ids"] == pad_id).sum()) == small
        assert result.prompt_tokens == inputs["input_ids"].shape[1]
    finally:
        eng.close()
