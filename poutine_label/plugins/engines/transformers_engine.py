"""The in-process Hugging Face ``transformers`` engine, for small models on a CPU or one GPU.

It loads a local folder or a hub id with ``AutoProcessor`` and ``Qwen2_5_VLForConditionalGeneration``
(``AutoModelForImageTextToText`` for other vision-language models), renders each request's chat
with the processor's own chat template, and decodes in batches. With ``structured`` on (the
default) every answer is constrained to its request's JSON schema by xgrammar, compact JSON
(``any_whitespace=False``): without that a weak model can fill its budget with whitespace.

Options (``config.options``, declared by :class:`TransformersOptions` and converted by the core;
``poutine-label engines list --options`` lists them):

``device``              ``auto`` (cuda when available, else cpu), ``cpu``, ``cuda``, ``cuda:1``...
``dtype``               ``auto`` (bfloat16 on cuda, float32 on cpu), ``float32``, ``bfloat16``, ``float16``
``batch_size``          requests per ``generate`` call (default 4)
``attn_implementation`` passed to ``from_pretrained`` (``sdpa``, ``eager``, ``flash_attention_2``)
``min_pixels``          image processor lower bound on pixels per image (Qwen ``size.shortest_edge``)
``max_pixels``          image processor upper bound on pixels per image (Qwen ``size.longest_edge``)
``structured``          constrain to the request's JSON schema (default true)
``revision``            hub revision (branch, tag or commit)
``device_map``          e.g. ``auto``: shard a large checkpoint over every visible GPU (accelerate)

Requests are batched by sampling parameters (temperature, top_p, seed): one ``generate`` call has
one set. Greedy when ``temperature == 0``; otherwise sampling with ``temperature`` and ``top_p``
(no top-k), seeded with ``torch.manual_seed(seed)`` inside a forked RNG. A batch decodes up to the
largest ``max_tokens`` in it; each request is then cut to its own ``max_tokens`` and reports
``finish_reason`` ``"stop"`` only when it produced an end-of-sequence token within that budget.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BeforeValidator, Field, model_validator

from poutine_label.errors import ConfigError, EngineError, MissingExtraError
from poutine_label.hashing import canonical_json
from poutine_label.plugins import Engine, EngineConfig, GenerationRequest, GenerationResult
from poutine_label.plugins.engines.common import (
    dtype_name,
    model_revision,
    model_unavailable,
    package_version,
    require_model,
)
from poutine_label.plugins.options import OptionError, PluginOptions, lower

EXTRA = "transformers"


class TransformersOptions(PluginOptions):
    """The transformers engine's options (``--engine-opt``)."""

    device: Annotated[str, BeforeValidator(lower)] = Field(
        "auto", description="auto (cuda when available, else cpu), cpu, cuda, cuda:1..."
    )
    dtype: Annotated[Literal["auto", "float32", "bfloat16", "float16"], BeforeValidator(dtype_name)] = Field(
        "auto", description="auto: bfloat16 on cuda, float32 on cpu (bf16, fp16, half, fp32 are accepted)"
    )
    batch_size: int = Field(4, ge=1, description="requests per generate call (the run's chunk)")
    attn_implementation: str | None = Field(
        None, description="passed to from_pretrained: sdpa, eager, flash_attention_2"
    )
    min_pixels: int | None = Field(
        None, ge=1, description="image processor lower bound on pixels per image (size.shortest_edge)"
    )
    max_pixels: int | None = Field(
        None, ge=1, description="image processor upper bound on pixels per image (size.longest_edge)"
    )
    structured: bool = Field(
        True, description="constrain each answer to its request's JSON schema (xgrammar)"
    )
    revision: str | None = Field(None, description="hub revision (branch, tag or commit)")
    device_map: str | None = Field(
        None, description="e.g. auto: shard a large checkpoint over every visible GPU (accelerate)"
    )

    @classmethod
    def parse(cls, options: dict[str, Any]) -> TransformersOptions:
        """Coerce CLI strings (a bad option is a :class:`ConfigError` naming it)."""
        return TransformersEngine.parse_options(dict(options))

    @model_validator(mode="after")
    def _pixel_bounds(self) -> TransformersOptions:
        if self.min_pixels is not None and self.max_pixels is not None and self.min_pixels > self.max_pixels:
            raise OptionError(f"min_pixels={self.min_pixels} > max_pixels={self.max_pixels}")
        return self


def _adapt_part(part: Any) -> Any:
    """A copy of one content part in the form the processor reads (``{"type": "image", "image": PIL}``)."""
    if not isinstance(part, dict):
        return part
    part = dict(part)  # apply_chat_template rewrites content lists in place: never hand it ours
    if part.get("type") == "image_pil":
        return {"type": "image", "image": part["image_pil"]}
    return part


def _adapt_messages(messages: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for msg in messages:
        msg = dict(msg)
        if isinstance(msg.get("content"), list):
            msg["content"] = [_adapt_part(p) for p in msg["content"]]
        out.append(msg)
    return out


class TransformersEngine(Engine[TransformersOptions]):
    """Hugging Face transformers in this process, with xgrammar JSON-schema constrained decoding."""

    description: ClassVar[str] = "in-process transformers: small models on CPU or one GPU, xgrammar JSON"

    def __init__(self, config: EngineConfig) -> None:
        super().__init__(config)  # converts config.options into self.options (TransformersOptions)
        try:
            import torch
        except ImportError:
            raise MissingExtraError("torch", EXTRA) from None
        try:
            import transformers
        except ImportError:
            raise MissingExtraError("transformers", EXTRA) from None
        self._xgr: Any = None
        if self.options.structured:  # unconstrained decoding needs no grammar engine
            try:
                import xgrammar
                import xgrammar.contrib.hf
            except ImportError:
                raise MissingExtraError("xgrammar", EXTRA) from None
            self._xgr = xgrammar
        self._torch = torch
        self._transformers = transformers
        self.device = self._resolve_device(self.options.device)
        self.dtype = self._resolve_dtype(self.options.dtype)
        self._grammars: dict[str, Any] = {}
        try:
            require_model(config.model, self.options.revision)
            self._load()
        except (ConfigError, EngineError):
            raise
        except Exception as exc:
            unavailable = model_unavailable(config.model, exc, self.options.revision)
            if unavailable is not None:
                raise unavailable from exc
            raise EngineError(
                f"transformers could not load {config.model!r}: {type(exc).__name__}: {exc}",
                hint="check the model folder or hub id (HF_HUB_OFFLINE=1 needs a local copy)",
            ) from exc

    # ------------------------------------------------------------------------------------ loading
    def _resolve_device(self, device: str) -> Any:
        torch = self._torch
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            resolved = torch.device(device)
        except RuntimeError as exc:
            raise ConfigError(f"engine option device={device!r} is not a torch device: {exc}") from None
        if resolved.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError(
                f"engine option device={device!r}: CUDA is not available", hint="use device=cpu"
            )
        return resolved

    def _resolve_dtype(self, dtype: str) -> Any:
        torch = self._torch
        if dtype == "auto":
            return torch.bfloat16 if self.device.type == "cuda" else torch.float32
        return getattr(torch, dtype)

    def _load(self) -> None:
        tf = self._transformers
        tf.utils.logging.disable_progress_bar()  # the CLI owns stderr's progress display
        model_id = self.config.model
        revision = self.options.revision
        hub_kwargs: dict[str, Any] = {"revision": revision} if revision else {}
        self.processor = tf.AutoProcessor.from_pretrained(model_id, **hub_kwargs)
        self.tokenizer = getattr(self.processor, "tokenizer", self.processor)
        self.tokenizer.padding_side = "left"
        image_processor = getattr(self.processor, "image_processor", None)
        if image_processor is not None and (self.options.min_pixels or self.options.max_pixels):
            size = dict(image_processor.size or {})
            if self.options.min_pixels is not None:
                size["shortest_edge"] = self.options.min_pixels
            if self.options.max_pixels is not None:
                size["longest_edge"] = self.options.max_pixels
            image_processor.size = size

        model_config = tf.AutoConfig.from_pretrained(model_id, **hub_kwargs)
        if model_config.model_type == "qwen2_5_vl":
            model_cls = tf.Qwen2_5_VLForConditionalGeneration
        else:
            model_cls = tf.AutoModelForImageTextToText
        load_kwargs: dict[str, Any] = {"dtype": self.dtype, **hub_kwargs}
        if self.options.attn_implementation:
            load_kwargs["attn_implementation"] = self.options.attn_implementation
        if self.options.device_map:
            load_kwargs["device_map"] = self.options.device_map
            self.model = model_cls.from_pretrained(model_id, **load_kwargs).eval()
            self.device = self.model.device  # inputs go where the first layers live
        else:
            self.model = model_cls.from_pretrained(model_id, **load_kwargs).to(self.device).eval()
        self._commit = getattr(model_config, "_commit_hash", None)

        gen = self.model.generation_config
        eos = gen.eos_token_id if gen.eos_token_id is not None else self.tokenizer.eos_token_id
        self.eos_token_ids: list[int] = [
            int(e) for e in (eos if isinstance(eos, list | tuple) else [eos]) if e is not None
        ]
        if not self.eos_token_ids:
            raise EngineError(
                f"{model_id!r} defines no end-of-sequence token (generation_config or tokenizer)"
            )
        pad = gen.pad_token_id if gen.pad_token_id is not None else self.tokenizer.pad_token_id
        self.pad_token_id = int(pad) if pad is not None else self.eos_token_ids[0]
        self.vocab_size = int(self.model.get_output_embeddings().weight.shape[0])
        self._tokenizer_info = None
        self._compiler = None
        self._suppressed_ids: list[int] = []
        if self.options.structured:
            self._tokenizer_info = self._xgr.TokenizerInfo.from_huggingface(
                self.tokenizer, vocab_size=self.vocab_size, stop_token_ids=self.eos_token_ids
            )
            self._compiler = self._xgr.GrammarCompiler(self._tokenizer_info)
            self._suppressed_ids = self._tokens_to_suppress()

    def _tokens_to_suppress(self) -> list[int]:
        """Token ids never allowed in a constrained answer (compact JSON needs none of them).

        - Special tokens other than the stop tokens (``<|im_start|>``, ``<|image_pad|>``...):
          xgrammar's ``TokenizerInfo.from_huggingface`` treats them as ordinary text (their decoded
          form is the literal ``<|image_pad|>``), so a grammar would accept them inside a string,
          and ``skip_special_tokens`` would then drop them from the decoded answer.
        - Tokens holding a control byte (0x00-0x1f): xgrammar 0.2.8 compiles a string with
          ``maxLength`` to ``[^"\\\r\n]{m,n}``, which admits raw tabs and other control characters
          that JSON forbids unescaped (``json.loads`` rejects the answer).
        """
        assert self._tokenizer_info is not None
        stop = set(self.eos_token_ids)
        special = set(self.tokenizer.all_special_ids)
        special |= {int(i) for i, tok in self.tokenizer.added_tokens_decoder.items() if tok.special}
        control = {
            i for i, piece in enumerate(self._tokenizer_info.decoded_vocab) if any(b < 0x20 for b in piece)
        }
        return sorted(i for i in (special | control) - stop if 0 <= i < self.vocab_size)

    def _grammar(self, schema: dict[str, Any]) -> Any:
        key = canonical_json(schema)
        compiled = self._grammars.get(key)
        if compiled is None:
            assert self._compiler is not None
            compiled = self._compiler.compile_json_schema(json.dumps(schema), any_whitespace=False)
            self._grammars[key] = compiled
        return compiled

    # ------------------------------------------------------------------------------------ generation
    def default_in_flight(self) -> int:
        """No continuous batching here: the run's chunk (the core's adapter) is one batch."""
        return self.options.batch_size

    def generate(self, requests: Sequence[GenerationRequest]) -> list[GenerationResult]:
        results: dict[int, GenerationResult] = {}
        groups: dict[tuple[Any, ...], list[int]] = {}
        for index, request in enumerate(requests):
            s = request.sampling
            sampled = (
                (0.0, 1.0, None) if s.temperature <= 0 else (float(s.temperature), float(s.top_p), s.seed)
            )
            key = (*sampled, request.json_schema is None)
            groups.setdefault(key, []).append(index)
        size = self.options.batch_size
        for indices in groups.values():
            for start in range(0, len(indices), size):
                chunk = indices[start : start + size]
                batch = [requests[i] for i in chunk]
                try:
                    answers = self._generate_batch(batch)
                except Exception as exc:
                    ids = ", ".join(r.request_id for r in batch[:3]) + (", ..." if len(batch) > 3 else "")
                    raise EngineError(
                        f"transformers engine failed on a batch of {len(batch)} request(s) [{ids}] "
                        f"with {self.config.model!r}: {type(exc).__name__}: {exc}"
                    ) from exc
                results.update(zip(chunk, answers, strict=True))
        return [results[i] for i in range(len(requests))]

    def _generation_config(self, batch: Sequence[GenerationRequest], *, structured: bool) -> Any:
        sampling = batch[0].sampling
        gen = copy.deepcopy(self.model.generation_config)
        gen.max_new_tokens = max(r.sampling.max_tokens for r in batch)
        gen.max_length = None
        gen.min_new_tokens = None
        gen.min_length = 0
        gen.num_beams = 1
        gen.num_return_sequences = 1
        gen.eos_token_id = list(self.eos_token_ids)
        gen.pad_token_id = self.pad_token_id
        gen.repetition_penalty = None
        gen.suppress_tokens = list(self._suppressed_ids) if structured and self._suppressed_ids else None
        if sampling.temperature > 0:
            gen.do_sample = True
            gen.temperature = float(sampling.temperature)
            gen.top_p = float(sampling.top_p)
            gen.top_k = 0  # vLLM/OpenAI semantics: temperature and top_p only
            gen.min_p = None
            gen.typical_p = None
        else:
            gen.do_sample = False
            gen.temperature = None
            gen.top_p = None
            gen.top_k = None
        return gen

    def _generate_batch(self, batch: Sequence[GenerationRequest]) -> list[GenerationResult]:
        torch = self._torch
        t0 = time.perf_counter()
        conversations = [_adapt_messages(r.messages) for r in batch]
        inputs = self.processor.apply_chat_template(
            conversations,
            tokenize=True,
            return_dict=True,
            return_tensors="pt",
            add_generation_prompt=True,
            processor_kwargs={"padding": True, "padding_side": "left"},
        )
        inputs = inputs.to(self.device)
        if "pixel_values" in inputs and inputs["pixel_values"].is_floating_point():
            inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype)
        attention_mask = inputs["attention_mask"]
        input_len = int(inputs["input_ids"].shape[1])

        logits_processor = None
        structured = False
        if self.options.structured:
            schemas = [r.json_schema for r in batch]
            if all(s is not None for s in schemas):  # batches never mix (see generate)
                # One matcher per row (the processor is stateful: a fresh one per generate call).
                grammars = [self._grammar(s) for s in schemas if s is not None]
                processor = self._xgr.contrib.hf.LogitsProcessor(grammars)
                logits_processor = self._transformers.LogitsProcessorList([processor])
                structured = True

        seed = batch[0].sampling.seed
        sampling = batch[0].sampling.temperature > 0
        devices = []
        if self.device.type == "cuda":
            devices = [self.device.index if self.device.index is not None else torch.cuda.current_device()]
        with (
            torch.random.fork_rng(devices=devices, enabled=sampling and seed is not None),
            torch.inference_mode(),
        ):
            if sampling and seed is not None:
                torch.manual_seed(int(seed))
            output = self.model.generate(
                **inputs,
                generation_config=self._generation_config(batch, structured=structured),
                logits_processor=logits_processor,
            )
        sequences = output.sequences if hasattr(output, "sequences") else output
        generated = sequences[:, input_len:].tolist()
        latency = time.perf_counter() - t0

        eos = set(self.eos_token_ids)
        results = []
        for row, request in enumerate(batch):
            tokens = generated[row]
            limit = request.sampling.max_tokens
            stop_at = next((k for k, tok in enumerate(tokens) if tok in eos), None)
            if stop_at is not None and stop_at + 1 <= limit:  # the EOS token counts against max_tokens
                kept, finish = tokens[:stop_at], "stop"
            else:
                kept, finish = tokens[: min(limit, len(tokens) if stop_at is None else stop_at)], "length"
            text = self.tokenizer.decode(kept, skip_special_tokens=True)
            results.append(
                GenerationResult(
                    request_id=request.request_id,
                    text=text,
                    finish_reason=finish,
                    prompt_tokens=int(attention_mask[row].sum().item()),
                    completion_tokens=len(kept),
                    latency_s=latency,
                )
            )
        return results

    # ------------------------------------------------------------------------------------ provenance
    def info(self) -> dict[str, Any]:
        return {
            "model": self.config.model,
            "revision": model_revision(self.config.model, self.options.revision, self._commit),
            "dtype": str(self.dtype).removeprefix("torch."),
            "device": str(self.device),
            "structured": self.options.structured,
            "batch_size": self.options.batch_size,
            "versions": {
                "torch": package_version("torch"),
                "transformers": package_version("transformers"),
                "xgrammar": package_version("xgrammar"),
            },
        }

    def close(self) -> None:
        model = getattr(self, "model", None)
        if model is None:
            return
        self.model = None
        del model
        self._grammars.clear()
        if self.device.type == "cuda":
            self._torch.cuda.empty_cache()
