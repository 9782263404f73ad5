"""The offline vLLM engine.

Two kinds of tests:

- Unit tests that run in the main environment without vLLM: option and preset resolution, message
  and sampling conversion, the xgrammar grammar fix, and the engine's generate/close logic against
  a small fake ``vllm`` package (``fake_vllm``) whose ``AsyncLLM`` finishes requests out of order.
- ``vllm_cpu`` integration tests: the real engine on the tiny random Qwen2.5-VL. They are skipped
  unless ``vllm`` is importable, i.e. they run in the environment ``.ci/vllm_cpu.sh`` builds
  around the community ``vllm-cpu`` package (or on a GPU machine with ``poutine-label[vllm]``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
import threading
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from poutine_label.answers import RetryPolicy, answer_requests, validate_answer
from poutine_label.errors import ConfigError, EngineError, MissingExtraError, ModelUnavailableError
from poutine_label.plugins import (
    EngineConfig,
    GenerationRequest,
    GenerationResult,
    SamplingParams,
    get_engine,
)
from poutine_label.plugins.engines.vllm_engine import (
    PRESETS,
    QWEN_IMAGE_SIZE,
    VLLM_DEFAULT_MAX_NUM_SEQS,
    VllmEngine,
    VllmOptions,
    checkpoint_image_size,
    count_images,
    result_from_output,
    sampling_kwargs,
    to_vllm_messages,
    xgrammar_json_grammar,
)
from poutine_label.prompts import load_prompt
from poutine_label.schemas import (
    CRITICAL_OBJECT_CLASSES,
    EXPLANATION_MAX_CHARS,
    answer_token_budget,
    published_schema,
)

SCHEMA = published_schema()
SYSTEM = load_prompt("annotation").render_system()
HAVE_VLLM = importlib.util.find_spec("vllm") is not None
requires_vllm = pytest.mark.skipif(not HAVE_VLLM, reason="needs vllm (run .ci/vllm_cpu.sh, or a GPU node)")


def _image(width: int, height: int, seed: int) -> Image.Image:
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return Image.fromarray(pixels)


def _messages(index: int, sizes: list[tuple[int, int]]) -> list[dict[str, Any]]:
    """Shaped like prompts.render_annotation_prompt: a system text part, then labels and images."""
    content: list[dict[str, Any]] = []
    for k, (w, h) in enumerate(sizes):
        content.append({"type": "text", "text": f"Image {k + 1} of {len(sizes)} (camera front): "})
        content.append({"type": "image", "image": _image(w, h, seed=100 * index + k)})
        content.append({"type": "text", "text": "\n"})
    content.append({"type": "text", "text": f"Current high-level intent: go straight\nframe {index}\n"})
    return [
        {"role": "system", "content": [{"type": "text", "text": SYSTEM}]},
        {"role": "user", "content": content},
    ]


def _request(index: int, sizes: list[tuple[int, int]], **sampling: Any) -> GenerationRequest:
    sampling.setdefault("max_tokens", answer_token_budget())
    return GenerationRequest(f"req-{index}", _messages(index, sizes), SamplingParams(**sampling), SCHEMA)


def _answer_json(explanation: str) -> str:
    """A compact answer with a raw (unescaped) explanation: what a decoder emits token by token."""
    objects = ",".join(f'"{name}":"no"' for name in CRITICAL_OBJECT_CLASSES)
    return (
        f'{{"critical_objects":{{{objects}}},"explanation":"{explanation}",'
        '"meta_behaviour":{"speed":"keep","command":"straight"}}'
    )


# ============================================================================ options and presets
def test_presets_name_the_reference_checkpoints() -> None:
    assert PRESETS["72b-bf16-4x80gb"]["model"] == "Qwen/Qwen2.5-VL-72B-Instruct"
    assert PRESETS["72b-awq-1x80gb"]["model"] == "Qwen/Qwen2.5-VL-72B-Instruct-AWQ"
    assert PRESETS["72b-fp8-2xh100"]["model"] == "RedHatAI/Qwen2.5-VL-72B-Instruct-FP8-dynamic"
    bf16 = VllmOptions.parse({"preset": "72b-bf16-4x80gb"})
    assert (bf16.tensor_parallel_size, bf16.mm_encoder_tp_mode, bf16.dtype) == (4, "data", "bfloat16")
    assert VllmOptions.parse({"preset": "72b-fp8-2xh100"}).tensor_parallel_size == 2
    awq = VllmOptions.parse({"preset": "72b-awq-1x80gb"})
    # vLLM reads the quantisation from the checkpoint (awq_marlin); forcing "awq" would be slower.
    assert awq.tensor_parallel_size == 1 and awq.quantization is None
    for name in PRESETS:
        kwargs = VllmOptions.parse({"preset": name}).llm_kwargs(PRESETS[name]["model"], 9)
        assert kwargs["max_model_len"] >= 8192 and 0 < kwargs["gpu_memory_utilization"] <= 0.92


def test_explicit_options_override_the_preset_and_cli_strings_are_coerced() -> None:
    opts = VllmOptions.parse(
        {
            "preset": "72b-bf16-4x80gb",
            "tensor_parallel_size": "8",
            "gpu_memory_utilization": "0.8",
            "mm_encoder_tp_mode": "WEIGHTS",
            "enforce_eager": "yes",
            "enable_prefix_caching": "false",
            "dtype": "bf16",
            "seed": "7",
            "max_pixels": "401408",
        }
    )
    assert opts.preset == "72b-bf16-4x80gb" and opts.model == "Qwen/Qwen2.5-VL-72B-Instruct"
    assert opts.tensor_parallel_size == 8 and opts.gpu_memory_utilization == 0.8
    assert opts.mm_encoder_tp_mode == "weights" and opts.enforce_eager is True
    assert opts.enable_prefix_caching is False and opts.dtype == "bfloat16" and opts.seed == 7
    assert opts.max_model_len == 16384  # from the preset
    # An empty value from the CLI does not erase a preset value.
    assert VllmOptions.parse({"preset": "72b-bf16-4x80gb", "max_model_len": ""}).max_model_len == 16384


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"batch_size": "4"}, "engine vllm: unknown option 'batch_size'"),
        ({"preset": "72b-int3"}, "not a known preset"),
        ({"tensor_parallel_size": "two"}, "not an integer"),
        ({"tensor_parallel_size": "0"}, ">= 1"),
        ({"gpu_memory_utilization": "1.5"}, "between"),
        ({"min_pixels": "9000", "max_pixels": "3000"}, "min_pixels=9000 > max_pixels=3000"),
        ({"structured_backend": "auto"}, "not supported"),
        ({"mm_encoder_tp_mode": "pipeline"}, "not supported"),
        ({"enforce_eager": "maybe"}, "not a boolean"),
        ({"dtype": "int4"}, "not supported"),
    ],
)
def test_bad_options_are_config_errors(options: dict[str, str], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        VllmOptions.parse(options)


def test_llm_kwargs() -> None:
    opts = VllmOptions.parse({"max_model_len": "4096", "min_pixels": "3136", "max_pixels": "401408"})
    kwargs = opts.llm_kwargs("/models/tiny", 3)
    assert kwargs == {
        "model": "/models/tiny",
        "limit_mm_per_prompt": {"image": 3, "video": 0},
        "structured_outputs_config": {"backend": "xgrammar", "disable_any_whitespace": True},
        "max_model_len": 4096,
        "mm_processor_kwargs": {"size": {"shortest_edge": 3136, "longest_edge": 401408}},
    }
    # Unset options are left to vLLM; an explicit image limit wins over the chunk's count.
    limited = VllmOptions.parse({"limit_images": "9", "structured_backend": "guidance"}).llm_kwargs("m", 2)
    assert limited["limit_mm_per_prompt"] == {"image": 9, "video": 0}
    assert limited["structured_outputs_config"]["backend"] == "guidance"
    assert "mm_processor_kwargs" not in limited and "tensor_parallel_size" not in limited
    assert VllmOptions.parse({"load_format": "dummy"}).llm_kwargs("m", 1)["load_format"] == "dummy"


def test_one_pixel_bound_is_completed_from_the_checkpoint(tiny_model_dir: Path) -> None:
    """The Qwen2-VL image processor rejects a size with one edge (seen with vllm-cpu 0.32)."""
    assert checkpoint_image_size(str(tiny_model_dir)) == {"shortest_edge": 3136, "longest_edge": 1003520}
    assert checkpoint_image_size("Qwen/Qwen2.5-VL-72B-Instruct") == QWEN_IMAGE_SIZE
    only_max = VllmOptions.parse({"max_pixels": "100352"}).mm_processor_kwargs(str(tiny_model_dir))
    assert only_max == {"size": {"shortest_edge": 3136, "longest_edge": 100352}}
    only_min = VllmOptions.parse({"min_pixels": "12544"}).mm_processor_kwargs(str(tiny_model_dir))
    assert only_min == {"size": {"shortest_edge": 12544, "longest_edge": 1003520}}
    with pytest.raises(ConfigError, match="image size bounds 2000000 > 1003520"):
        VllmOptions.parse({"min_pixels": "2000000"}).mm_processor_kwargs(str(tiny_model_dir))


# ============================================================================ conversions
def test_messages_become_image_pil_parts_without_touching_ours() -> None:
    messages = _messages(0, [(56, 56), (84, 112)])
    messages[1]["content"][1]["uuid"] = "frame-7/front@56x56"
    before = json.dumps(messages, default=lambda o: id(o))
    converted = to_vllm_messages(messages)
    assert json.dumps(messages, default=lambda o: id(o)) == before
    assert converted[0] == messages[0] and converted[0] is not messages[0]
    images = [p for p in converted[1]["content"] if p["type"] == "image_pil"]
    assert [p["image_pil"] for p in images] == [
        p["image"] for p in messages[1]["content"] if p["type"] == "image"
    ]
    assert images[0]["uuid"] == "frame-7/front@56x56" and "uuid" not in images[1]
    assert [p["type"] for p in converted[1]["content"]].count("text") == 5
    assert count_images(messages) == count_images(converted) == 2
    # A prompt rendered without pixels (decode_images=False) cannot be sent.
    messages[1]["content"][1]["image"] = None
    with pytest.raises(ValueError, match="no decoded image"):
        to_vllm_messages(messages)


def test_sampling_kwargs() -> None:
    greedy = sampling_kwargs(_request(0, [], temperature=0.0, top_p=0.5, seed=3, max_tokens=99))
    assert greedy["temperature"] == 0.0 and greedy["top_p"] == 1.0 and "seed" not in greedy
    assert greedy["max_tokens"] == 99 and greedy["n"] == 1 and greedy["top_k"] == 0
    hot = sampling_kwargs(_request(0, [], temperature=0.7, top_p=0.9, seed=3))
    assert (hot["temperature"], hot["top_p"], hot["seed"]) == (0.7, 0.9, 3)
    assert hot["max_tokens"] == answer_token_budget() and hot["repetition_penalty"] == 1.0


def test_request_outputs_map_to_results() -> None:
    def output(finish: str, text: str = "{}", tokens: int = 5) -> Any:
        completion = types.SimpleNamespace(text=text, token_ids=list(range(tokens)), finish_reason=finish)
        return types.SimpleNamespace(prompt_token_ids=list(range(40)), outputs=[completion])

    done = result_from_output("a", output("stop"), 0.5)
    assert done == GenerationResult("a", "{}", "stop", prompt_tokens=40, completion_tokens=5, latency_s=0.5)
    assert result_from_output("b", output("length"), 0.5).finish_reason == "length"
    aborted = result_from_output("c", output("abort", text=""), 0.5)
    assert aborted.error is not None and "abort" in aborted.error
    assert result_from_output("d", types.SimpleNamespace(outputs=[]), 0.1).error is not None


# ============================================================================ the control-character fix
@pytest.fixture(scope="module")
def xgr_matcher(tiny_model_dir: Path):
    """Compiles an EBNF grammar the way vLLM's xgrammar backend does (grammar cache on)."""
    xgr = pytest.importorskip("xgrammar")
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(tiny_model_dir)
    info = xgr.TokenizerInfo.from_huggingface(tokenizer, vocab_size=len(tokenizer))
    compiler = xgr.GrammarCompiler(info, cache_enabled=True)

    def accepts(compiled: Any, text: str) -> bool:
        matcher = xgr.GrammarMatcher(compiled)
        return matcher.accept_string(text) and matcher.is_completed()

    return xgr, compiler, accepts


def test_plain_xgrammar_json_admits_raw_control_characters(xgr_matcher) -> None:
    """The problem: vLLM's own JSON path (xgrammar 0.2.8) accepts a raw tab in a maxLength string."""
    _, compiler, accepts = xgr_matcher
    compiled = compiler.compile_json_schema(json.dumps(SCHEMA), any_whitespace=False, separators=(",", ":"))
    assert accepts(compiled, _answer_json("a\tb")) and accepts(compiled, _answer_json("a\x01b"))
    with pytest.raises(json.JSONDecodeError):
        json.loads(_answer_json("a\tb"))


def test_fixed_grammar_keeps_the_schema_and_rejects_control_characters(xgr_matcher) -> None:
    _, compiler, accepts = xgr_matcher
    grammar = xgrammar_json_grammar(SCHEMA)
    assert grammar is not None and "\\x1f" in grammar
    compiled = compiler.compile_grammar(grammar)
    for explanation in (
        "A pedestrian crosses; the ego vehicle yields.",
        "é" * 3,
        "x" * EXPLANATION_MAX_CHARS,
    ):
        text = _answer_json(explanation)
        assert accepts(compiled, text) and validate_answer(text).ok
    for explanation in ("", "x" * (EXPLANATION_MAX_CHARS + 1), "a\tb", "a\x01b", "a\nb"):
        assert not accepts(compiled, _answer_json(explanation)), repr(explanation)
    assert not accepts(compiled, _answer_json("ok").replace('"keep"', '"fast"'))  # enums kept
    assert not accepts(compiled, _answer_json("ok").replace(",", ", ", 1))  # compact layout kept
    # A schema without bounded strings needs no fix: the JSON schema is sent as is.
    assert xgrammar_json_grammar({"type": "object", "properties": {"k": {"enum": ["a", "b"]}}}) is None


# ============================================================================ the engine against a fake vllm
class _FakeClientError(Exception):
    pass


class _FakeDeadError(Exception):
    pass


class _FakeGenerateError(Exception):
    pass


class _FakeRenderer:
    """The renderer surface the engine uses: chat tokenization params and ``render_chat_async``."""

    def __init__(self, llm: _FakeAsyncLLM) -> None:
        self.llm = llm
        self.default_chat_tok_params = types.SimpleNamespace(
            with_kwargs=lambda **kw: types.SimpleNamespace(**kw)
        )

    async def render_chat_async(self, conversations: list[Any], chat_params: Any, tok_params: Any):
        assert vars(tok_params) == {"add_special_tokens": False}
        assert chat_params.chat_template_kwargs["add_generation_prompt"] is True
        (conversation,) = conversations
        images = sum(p["type"] == "image_pil" for m in conversation for p in m["content"])
        limit = self.llm.kwargs["limit_mm_per_prompt"]["image"]
        if images > limit:
            raise _FakeClientError(f"At most {limit} image(s) may be provided in one prompt.")
        text = "".join(p.get("text", "") for m in conversation for p in m["content"] if p["type"] == "text")
        return conversations, [
            {"type": "token", "text": text, "images": images, "conversation": conversation}
        ]


class _FakeAsyncLLM:
    """``AsyncLLM`` as the engine drives it: one coroutine per request, finishing out of order."""

    instances: list[_FakeAsyncLLM] = []  # noqa: RUF012

    def __init__(self, kwargs: dict[str, Any], usage_context: Any) -> None:
        self.kwargs = kwargs
        self.usage_context = usage_context
        self.calls: list[tuple[dict[str, Any], Any, str]] = []
        self.finished: list[str] = []
        self.release = threading.Event()
        self.errored = False
        self.shut_down = False
        self.renderer = _FakeRenderer(self)
        _FakeAsyncLLM.instances.append(self)

    @classmethod
    def from_engine_args(cls, args: Any, usage_context: Any = None) -> _FakeAsyncLLM:
        return cls(vars(args), usage_context)

    def shutdown(self) -> None:
        self.shut_down = True

    async def generate(self, prompt: dict[str, Any], params: Any, request_id: str):
        self.calls.append((prompt, params, request_id))
        if "CRASH" in prompt["text"]:
            self.errored = True
            raise _FakeDeadError("EngineCore encountered an issue.")
        if "WRAPPED" in prompt["text"]:
            raise _FakeGenerateError() from ValueError("the grammar does not compile")
        if "HOLD" in prompt["text"]:
            while not self.release.is_set():  # decoding until the test lets it finish
                await asyncio.sleep(0.001)
        await asyncio.sleep(0)
        images = prompt["images"]
        completion = types.SimpleNamespace(
            text=_answer_json(f"{images} image(s)"), token_ids=[1] * 30, finish_reason="stop"
        )
        self.finished.append(request_id)
        yield types.SimpleNamespace(prompt_token_ids=[0] * (10 + images), outputs=[completion], finished=True)


@pytest.fixture
def fake_vllm(monkeypatch: pytest.MonkeyPatch):
    """A minimal ``vllm`` package with the names :func:`import_vllm` takes."""
    names = {
        "vllm": {"__version__": "0.33.0-fake"},
        "vllm.config": {"StructuredOutputsConfig": lambda **kw: dict(kw)},
        "vllm.engine": {},
        "vllm.engine.arg_utils": {"AsyncEngineArgs": lambda **kw: types.SimpleNamespace(**kw)},
        "vllm.exceptions": {"VLLMClientError": _FakeClientError},
        "vllm.renderers": {"ChatParams": lambda **kw: types.SimpleNamespace(**kw)},
        "vllm.sampling_params": {
            "RequestOutputKind": types.SimpleNamespace(FINAL_ONLY="final-only"),
            "SamplingParams": lambda **kw: types.SimpleNamespace(**kw),
            "StructuredOutputsParams": lambda **kw: types.SimpleNamespace(**kw),
        },
        "vllm.usage": {},
        "vllm.usage.usage_lib": {"UsageContext": types.SimpleNamespace(LLM_CLASS="llm-class")},
        "vllm.v1": {},
        "vllm.v1.engine": {},
        "vllm.v1.engine.async_llm": {"AsyncLLM": _FakeAsyncLLM},
        "vllm.v1.engine.exceptions": {
            "EngineDeadError": _FakeDeadError,
            "EngineGenerateError": _FakeGenerateError,
        },
    }
    for name, attributes in names.items():
        module = types.ModuleType(name)
        module.__path__ = []  # a package: its submodules import
        module.__dict__.update(attributes)
        monkeypatch.setitem(sys.modules, name, module)
    _FakeAsyncLLM.instances.clear()
    return _FakeAsyncLLM


def _with_text(request: GenerationRequest, text: str) -> GenerationRequest:
    request.messages[1]["content"].append({"type": "text", "text": text})
    return request


def test_missing_vllm_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "vllm", None)  # import vllm -> ImportError
    with pytest.raises(MissingExtraError) as info:
        VllmEngine(EngineConfig("some/model"))
    assert info.value.extra == "vllm" and info.value.hint == "pip install 'poutine-label[vllm]'"


def test_a_vllm_without_the_async_engine_is_named(fake_vllm, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "vllm.v1.engine.async_llm", None)
    with pytest.raises(EngineError, match=r"this vLLM \(0.33.0-fake\) lacks the API"):
        VllmEngine(EngineConfig("some/model"))


def test_registered_as_the_vllm_engine() -> None:
    assert get_engine("vllm") is VllmEngine


def test_model_comes_from_the_preset_unless_given(fake_vllm) -> None:
    assert (
        VllmEngine(EngineConfig("", {"preset": "72b-awq-1x80gb"})).model == "Qwen/Qwen2.5-VL-72B-Instruct-AWQ"
    )
    assert VllmEngine(EngineConfig("/mirror/awq", {"preset": "72b-awq-1x80gb"})).model == "/mirror/awq"
    with pytest.raises(ConfigError, match="needs a model"):
        VllmEngine(EngineConfig(""))


def test_in_flight_default_is_twice_the_batch(fake_vllm) -> None:
    assert VllmEngine(EngineConfig("m", {"max_num_seqs": "8"})).default_in_flight() == 16
    assert VllmEngine(EngineConfig("", {"preset": "72b-awq-1x80gb"})).default_in_flight() == 64
    assert VllmEngine(EngineConfig("m")).default_in_flight() == 2 * VLLM_DEFAULT_MAX_NUM_SEQS


def test_one_engine_sized_by_the_first_chunk(fake_vllm, tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text("{}")
    engine = VllmEngine(EngineConfig(str(tmp_path), {"max_model_len": "4096"}))
    info = engine.info()
    assert info["model"] == str(tmp_path) and info["revision"].startswith("b2:")
    assert info["versions"]["vllm"] == "0.33.0-fake" and not fake_vllm.instances  # built lazily

    first = [_request(0, [(56, 56)]), _request(1, [(56, 56), (56, 56), (84, 56)])]
    results = engine.generate(first)
    assert [r.request_id for r in results] == ["req-0", "req-1"]
    assert [json.loads(r.text)["explanation"] for r in results] == ["1 image(s)", "3 image(s)"]
    assert [r.prompt_tokens for r in results] == [11, 13] and results[0].completion_tokens == 30
    engine.generate([_request(2, [(56, 56)])])

    (llm,) = fake_vllm.instances
    assert llm.usage_context == "llm-class" and llm.kwargs["disable_log_stats"] is True
    assert llm.kwargs["limit_mm_per_prompt"] == {"image": 3, "video": 0}  # the chunk's most
    assert llm.kwargs["structured_outputs_config"] == {"backend": "xgrammar", "disable_any_whitespace": True}
    assert llm.kwargs["max_model_len"] == 4096
    prompt, params, _ = llm.calls[0]
    conversation = prompt["conversation"]
    assert conversation[0]["role"] == "system" and conversation[0]["content"][0]["text"] == SYSTEM
    assert params.max_tokens == answer_token_budget() and params.temperature == 0.0
    assert params.output_kind == "final-only"
    assert sorted(rid.split("#")[0] for _, _, rid in llm.calls) == ["req-0", "req-1", "req-2"]
    assert len({rid for _, _, rid in llm.calls}) == 3
    constraint = params.structured_outputs
    if importlib.util.find_spec("xgrammar") is not None:
        assert vars(constraint) == {"grammar": xgrammar_json_grammar(SCHEMA)}
    else:
        assert json.loads(constraint.json) == SCHEMA

    engine.close()
    assert llm.shut_down and engine._llm is None
    engine.close()  # idempotent


def test_guidance_backend_gets_the_json_schema(fake_vllm) -> None:
    engine = VllmEngine(EngineConfig("m", {"structured_backend": "guidance"}))
    engine.generate([_request(0, [(56, 56)])])
    (_, params, _) = fake_vllm.instances[0].calls[0]
    assert json.loads(params.structured_outputs.json) == SCHEMA
    engine.close()


def test_a_rejected_request_fails_alone(fake_vllm) -> None:
    engine = VllmEngine(EngineConfig("m", {"limit_images": "1"}))
    requests = [_request(i, [(56, 56)]) for i in range(3)]
    requests[1] = _request(1, [(56, 56), (56, 56)])  # over limit_images
    no_pixels = _request(3, [(56, 56)])
    no_pixels.messages[1]["content"][1]["image"] = None
    wrapped = _with_text(_request(4, [(56, 56)]), "WRAPPED")
    results = engine.generate([*requests, no_pixels, wrapped])
    assert [r.error is None for r in results] == [True, False, True, False, False]
    assert "limit_images" in results[1].error and "no decoded image" in results[3].error
    assert "ValueError: the grammar does not compile" in results[4].error
    assert validate_answer(results[0].text, results[0].finish_reason).ok
    engine.close()


def test_an_engine_failure_is_an_engine_error(fake_vllm) -> None:
    engine = VllmEngine(EngineConfig("m"))
    crash = _with_text(_request(0, [(56, 56)]), "CRASH")
    with pytest.raises(EngineError, match=r"req-0.*EngineCore encountered an issue"):
        engine.generate([crash, _request(1, [(56, 56)])])
    engine.close()


def test_a_failed_start_is_an_engine_error(fake_vllm, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(args: Any, usage_context: Any = None) -> None:
        raise ValueError("tensor_parallel_size (8) exceeds the number of GPUs (1)")

    monkeypatch.setattr(_FakeAsyncLLM, "from_engine_args", refuse)
    engine = VllmEngine(EngineConfig("m", {"tensor_parallel_size": "8"}))
    with pytest.raises(EngineError, match="could not start") as info:
        engine.generate([_request(0, [(56, 56)])])
    assert "tensor_parallel_size" in info.value.hint
    with pytest.raises(EngineError, match="could not start"):  # not retried for every request
        engine.generate([_request(1, [(56, 56)])])
    engine.close()


def test_a_start_that_finds_no_model_is_one_line_naming_it(
    fake_vllm, monkeypatch: pytest.MonkeyPatch
) -> None:
    from huggingface_hub.errors import LocalEntryNotFoundError

    def not_cached(args: Any, usage_context: Any = None) -> None:  # as transformers wraps the hub's error
        try:
            raise LocalEntryNotFoundError("Cannot find the requested files in the disk cache")
        except LocalEntryNotFoundError as exc:
            raise OSError("We couldn't connect to 'https://huggingface.co' to load the files") from exc

    monkeypatch.setattr(_FakeAsyncLLM, "from_engine_args", not_cached)
    engine = VllmEngine(EngineConfig("org/not-cached"))
    with pytest.raises(ModelUnavailableError, match="'org/not-cached' is not a local folder") as info:
        engine.generate([_request(0, [(56, 56)])])
    assert "hub cache" in str(info.value) and "`hf download org/not-cached`" in (info.value.hint or "")
    assert isinstance(info.value, ConfigError)  # exit code 1: the user fixes --model
    engine.close()


def test_answer_policy_over_the_fake_engine(fake_vllm) -> None:
    engine = VllmEngine(EngineConfig("m"))
    answers = answer_requests(engine, [_request(i, [(56, 56)] * (i + 1)) for i in range(3)], RetryPolicy())
    assert all(a.ok and a.attempts == 1 for a in answers)
    assert [a.annotation.explanation for a in answers] == ["1 image(s)", "2 image(s)", "3 image(s)"]
    engine.close()


def test_the_stream_hands_over_each_result_as_it_finishes(fake_vllm) -> None:
    """More requests than max_num_seqs through ``stream``: results come back while a slow one is
    still decoding (no chunk barrier), and a rejected one fails alone."""
    engine = VllmEngine(EngineConfig("m", {"max_num_seqs": "2", "limit_images": "1"}))
    requests = [_request(i, [(56, 56)]) for i in range(6)]
    _with_text(requests[0], "HOLD")
    requests.append(_request(6, [(56, 56), (56, 56)]))  # over limit_images
    stream = engine.stream(engine.default_in_flight())
    try:
        for request in requests:
            stream.submit(request)
        early: dict[str, GenerationResult] = {}
        while len(early) < len(requests) - 1:
            early.update((r.request_id, r) for r in stream.collect(5.0))
        assert "req-0" not in early and stream.in_flight == 1
        (llm,) = fake_vllm.instances
        llm.release.set()
        late = stream.collect(5.0)
    finally:
        stream.close()
    assert [r.request_id for r in late] == ["req-0"] and late[0].error is None
    assert sorted(early) == [f"req-{i}" for i in range(1, 7)]
    assert "limit_images" in early["req-6"].error
    assert all(early[f"req-{i}"].error is None for i in range(1, 6))
    assert llm.finished[-1].startswith("req-0#")
    engine.close()
    assert llm.shut_down


# ============================================================================ vllm-cpu integration
CPU_OPTIONS = {"max_model_len": "4096", "max_num_seqs": "8", "enforce_eager": "true", "limit_images": "2"}
SIZES = [
    [(56, 56), (84, 112)],
    [(140, 84)],
    [(112, 112), (56, 84)],
    [(84, 56), (168, 112)],
    [(56, 56)],
    [(112, 56)],
]


@pytest.mark.vllm_cpu
@requires_vllm
def test_vllm_cli_run_on_demo_data(tiny_model_dir: Path, demo_dataset, tmp_path: Path) -> None:
    """``poutine-label run --engine vllm`` end to end (its own process: vLLM spawns workers)."""
    store = tmp_path / "store"
    command = [
        str(Path(sys.executable).with_name("poutine-label")),
        "run",
        "--dataset",
        "frames-jsonl",
        "--root",
        str(demo_dataset.root),
        "--store",
        str(store),
        "--model",
        str(tiny_model_dir),
        "--engine",
        "vllm",
        "--engine-opt",
        "enforce_eager=true",
        "--engine-opt",
        "max_model_len=8192",
        "--format",
        "json",
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert done.returncode == 0, done.stderr[-4000:]
    report = json.loads(done.stdout)
    assert report["captions"] + report["failures"] == 6 and report["captions"] >= 1, report

    from poutine_label.store import CaptionStore

    rows = list(CaptionStore.open(store).iter_captions())
    assert len(rows) == report["captions"]
    for row in rows:
        assert row["engine"] == "vllm" and validate_answer(row["answer_json"]).ok
    (record,) = [json.loads(p.read_text()) for p in (store / "runs").glob("*.json")]
    assert record["status"] == "completed" and record["versions"]["vllm"]


@pytest.fixture(scope="module")
def cpu_engine(tiny_model_dir: Path):
    engine = VllmEngine(EngineConfig(str(tiny_model_dir), dict(CPU_OPTIONS)))
    yield engine
    engine.close()


@pytest.mark.vllm_cpu
@requires_vllm
def test_vllm_cpu_answers_through_the_answer_policy(cpu_engine: VllmEngine, tiny_model_dir: Path) -> None:
    from transformers import AutoProcessor

    requests = [_request(i, sizes) for i, sizes in enumerate(SIZES)]
    first: dict[str, GenerationResult] = {}

    def record(result: GenerationResult, verdict: Any) -> None:
        first.setdefault(result.request_id, result)

    answers = answer_requests(cpu_engine, requests, RetryPolicy(max_attempts=3), on_attempt=record)
    assert [a.request_id for a in answers] == [r.request_id for r in requests]
    assert all(a.ok for a in answers), [(a.reason, a.detail, a.raw_text) for a in answers if not a.ok]

    processor = AutoProcessor.from_pretrained(tiny_model_dir)
    for request in requests:
        result = first[request.request_id]
        assert result.error is None and result.finish_reason in ("stop", "length")
        assert 0 < result.completion_tokens <= request.sampling.max_tokens
        if result.finish_reason == "stop":
            assert validate_answer(result.text, "stop").ok
            assert "\n" not in result.text and "  " not in result.text  # compact JSON
        # vLLM's prompt length is the processor's: text plus the Qwen rule's image tokens.
        inputs = processor.apply_chat_template(
            request.messages, tokenize=True, return_dict=True, add_generation_prompt=True
        )
        assert result.prompt_tokens == len(inputs["input_ids"][0])


@pytest.mark.vllm_cpu
@requires_vllm
def test_vllm_cpu_sampled_answers_have_no_raw_control_characters(cpu_engine: VllmEngine) -> None:
    """At temperature 1 the random model picks control bytes: the fixed grammar keeps them out.

    (With vLLM's plain xgrammar JSON path, 10 of these 12 answers failed json.loads on a 2-core
    x86 machine with vllm-cpu 0.32.0; see the engine's module docstring.)
    """
    requests = [
        _request(i, [(56 + 28 * (i % 3), 56)], temperature=1.0, top_p=1.0, seed=i, max_tokens=1600)
        for i in range(12)
    ]
    results = cpu_engine.generate(requests)
    for result in results:
        assert result.finish_reason == "stop", result
        assert not any(ord(c) < 0x20 for c in result.text)
        assert validate_answer(result.text, result.finish_reason).ok, result.text


@pytest.mark.vllm_cpu
@requires_vllm
def test_vllm_cpu_rejected_request_fails_alone(cpu_engine: VllmEngine) -> None:
    ok = _request(0, [(56, 56)], max_tokens=64)
    too_many = _request(1, [(56, 56)] * 3, max_tokens=64)  # limit_images=2
    results = cpu_engine.generate([ok, too_many, dataclasses.replace(ok, request_id="again")])
    assert results[0].error is None and results[2].error is None
    assert results[1].text is None and "limit_images" in results[1].error


@pytest.mark.vllm_cpu
@requires_vllm
def test_vllm_cpu_streams_more_requests_than_max_num_seqs(cpu_engine: VllmEngine) -> None:
    """Through ``stream``: 14 requests on 8 sequence slots, results collected as each finishes (short
    answers first), and the bad ones (too many images, a schema vLLM cannot compile) fail alone."""
    requests = [
        _request(i, [(56 + 28 * (i % 3), 56)], max_tokens=4 if i < 4 else 96)
        for i in range(12)  # max_num_seqs=8
    ]
    requests.append(_request(12, [(56, 56)] * 3))  # limit_images=2
    bad_schema = {"type": "object", "properties": {"a": {"type": "no-such-type"}}, "required": ["a"]}
    requests.append(dataclasses.replace(_request(13, [(56, 56)]), json_schema=bad_schema))
    assert cpu_engine.default_in_flight() == 16
    stream = cpu_engine.stream(cpu_engine.default_in_flight())
    batches: list[list[GenerationResult]] = []
    try:
        for request in requests:
            stream.submit(request)
        while stream.in_flight:
            batches.append(stream.collect(120.0))
    finally:
        stream.close()
    results = {r.request_id: r for batch in batches for r in batch}
    assert sorted(results) == sorted(r.request_id for r in requests)
    assert len([b for b in batches if b]) > 1, [[r.request_id for r in b] for b in batches]
    assert "limit_images" in results["req-12"].error and results["req-13"].error
    for request in requests[:12]:
        result = results[request.request_id]
        assert result.error is None and 0 < result.completion_tokens <= request.sampling.max_tokens
    order = [r.request_id for batch in batches for r in batch]
    assert max(order.index(f"req-{i}") for i in range(4)) < max(order.index(f"req-{i}") for i in range(4, 12))
