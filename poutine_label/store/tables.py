"""Arrow schemas of the store's tables and the builders of their rows.

A caption row holds the frame key, the validated answer (as columns and as the raw JSON text), the
prompt inputs a trainer needs (past, future, intent, speed, image references) and the provenance
(model, prompt hash, schema hash, sampling parameters, engine, run id, time, token counts).

A re-label (``run --redo flagged``) is a new caption of the same frame and configuration: ``redo``
counts the re-labels (0 for the first caption) and ``base_caption_id`` is the id of the first
caption, shared by all attempts (absent in parts written before re-labels existed: read as the
caption's own id). A ``checks`` row is the outcome of one audit rule on one caption
(``poutine_label.audit``). A ``reviews`` row is one person's verdict on one caption: right,
wrong or not judged for each part (every critical-object class, the explanation, speed and
command), an optional corrected answer, a note, and the caption's provenance as reviewed
(``poutine_label.review.records`` holds its strict model; nothing in the captions is rewritten).
"""

from __future__ import annotations

import pyarrow as pa

from poutine_label.columns import (
    ImageColumns,
    InputColumns,
    KeyColumns,
    PreferenceColumns,
    arrow_fields,
    arrow_type,
)
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES

# The frame's columns come from the validation models (``poutine_label.columns``): a frame that
# passed validation converts to them.
XY = pa.list_(pa.list_(pa.float64(), 2))
IMAGE = arrow_type(ImageColumns)
PREFERENCE = arrow_type(PreferenceColumns)
TIMESTAMP = pa.timestamp("us", tz="UTC")

KEY_FIELDS = arrow_fields(KeyColumns)
INPUT_FIELDS = arrow_fields(InputColumns)
PROVENANCE_FIELDS = [
    ("model", pa.string()),
    ("model_revision", pa.string()),
    ("engine", pa.string()),
    ("prompt_name", pa.string()),
    ("prompt_variant", pa.string()),
    ("prompt_hash", pa.string()),
    ("schema_hash", pa.string()),
    ("sampling_json", pa.string()),
    ("image_policy_json", pa.string()),
    ("run_id", pa.string()),
    ("created_at", TIMESTAMP),
]
USAGE_FIELDS = [
    ("attempts", pa.int32()),
    ("finish_reason", pa.string()),
    ("prompt_tokens", pa.int32()),
    ("completion_tokens", pa.int32()),
    ("image_tokens", pa.int32()),
    ("latency_s", pa.float64()),
]

CAPTIONS = pa.schema(
    [
        ("caption_id", pa.string()),
        *KEY_FIELDS,
        *[(f"critical_{name}", pa.bool_()) for name in CRITICAL_OBJECT_CLASSES],
        ("yes_classes", pa.list_(pa.string())),
        ("explanation", pa.string()),
        ("speed", pa.string()),
        ("command", pa.string()),
        ("answer_json", pa.string()),
        *INPUT_FIELDS,
        *PROVENANCE_FIELDS,
        *USAGE_FIELDS,
        ("redo", pa.int32()),
        ("base_caption_id", pa.string()),
    ]
)

FAILURES = pa.schema(
    [
        ("caption_id", pa.string()),
        *KEY_FIELDS,
        ("reason", pa.string()),
        ("detail", pa.string()),
        ("raw_text", pa.string()),
        ("history", pa.list_(pa.string())),
        *PROVENANCE_FIELDS,
        *USAGE_FIELDS,
    ]
)

FRAMES = pa.schema(
    [
        *KEY_FIELDS,
        ("status", pa.string()),  # queued | skipped | bad_input
        ("reason", pa.string()),
        ("source", pa.string()),  # file [record] for bad input
        ("intent", pa.string()),
        ("speed_mps", pa.float64()),
        ("category", pa.string()),
        ("has_future", pa.bool_()),
        ("run_id", pa.string()),
        ("created_at", TIMESTAMP),
    ]
)

CHECKS = pa.schema(
    [
        ("caption_id", pa.string()),
        ("frame_key", pa.string()),
        ("dataset", pa.string()),
        ("split", pa.string()),
        ("audit_id", pa.string()),
        ("rules_version", pa.int32()),
        ("rules_hash", pa.string()),
        ("rule", pa.string()),
        ("status", pa.string()),  # pass | flag | skip
        ("severity", pa.string()),  # error | warning
        ("detail", pa.string()),
        ("evidence_json", pa.string()),
        ("audited_at", TIMESTAMP),
    ]
)

# The parts of an answer a reviewer judges (each a ``verdict_<part>`` column: right | wrong | NULL).
REVIEW_PARTS: tuple[str, ...] = (*CRITICAL_OBJECT_CLASSES, "explanation", "speed", "command")

REVIEWS = pa.schema(
    [
        ("review_id", pa.string()),
        ("caption_id", pa.string()),
        ("frame_key", pa.string()),
        ("dataset", pa.string()),
        ("split", pa.string()),
        ("category", pa.string()),
        ("reviewer", pa.string()),
        ("session_id", pa.string()),
        ("reviewed_at", TIMESTAMP),
        *[(f"verdict_{part}", pa.string()) for part in REVIEW_PARTS],
        ("corrected_json", pa.string()),
        ("note", pa.string()),
        ("flags", pa.list_(pa.string())),  # the audit rules that flagged the caption when reviewed
        ("stratum", pa.string()),
        # the caption's provenance, as reviewed
        ("answer_json", pa.string()),
        ("caption_model", pa.string()),
        ("caption_run_id", pa.string()),
        ("caption_created_at", TIMESTAMP),
        ("prompt_hash", pa.string()),
        ("schema_hash", pa.string()),
    ]
)

# The ``reason`` of a failures row. Engine errors (nothing was answered) are not final: a re-run
# asks again. A row the store could not take (``store_write``) keeps its answer as raw text.
REASON_LENGTH = "length"
REASON_JSON = "invalid_json"
REASON_SCHEMA = "schema"
REASON_MODEL = "model"
REASON_ENGINE = "engine_error"
REASON_EMPTY = "empty"
REASON_STORE_WRITE = "store_write"
REASON_RESPONSE = "bad_response"  # the engine's response was not a readable completion
FAILURE_REASONS = (
    REASON_LENGTH,
    REASON_JSON,
    REASON_SCHEMA,
    REASON_MODEL,
    REASON_ENGINE,
    REASON_EMPTY,
    REASON_STORE_WRITE,
    REASON_RESPONSE,
)

SCHEMAS: dict[str, pa.Schema] = {
    "captions": CAPTIONS,
    "failures": FAILURES,
    "frames": FRAMES,
    "checks": CHECKS,
    "reviews": REVIEWS,
}
