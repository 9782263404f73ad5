"""The audit of a whole Arrow batch of captions: the rules of :mod:`poutine_label.audit.rules`, fast.

:func:`poutine_label.audit.rules.audit_caption` stays the reference: one caption row in, its
checks out. Auditing a store with it cost about 1 ms of Python per caption (3 ms with real
explanations), nearly all of it overhead around tiny numpy arrays, dictionaries and JSON. Here:

* the trajectory measurements (:class:`~poutine_label.audit.rules.Motion`) of every caption of a
  batch come from one set of numpy operations over the batch, grouped by future length. They are
  the same operations as :func:`~poutine_label.audit.rules.measure`, element by element, so the
  numbers are the same to the bit (``tests/test_audit_batch.py`` compares every check against the
  reference). A caption the batch path cannot take as it is (no recorded speed, a future with
  missing points) is measured by the reference;
* the rules themselves are the reference functions, given that motion;
* the checks come out as Arrow columns of the ``checks`` schema, one table per batch, never as
  twelve dictionaries per caption; the evidence JSON of the two trajectory rules is written once
  per caption and shared.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
import pyarrow as pa

from poutine_label.audit.rules import (
    AUDIT_COLUMNS,
    MIN_SEGMENT_M,
    RULES_HASH,
    RULES_VERSION,
    SEVERITY,
    STOPPED_PATH_M,
    Check,
    Motion,
    checks_given,
    measure,
)
from poutine_label.store.tables import SCHEMAS

_MISSING: Any = object()  # "measure with the reference": None already means "no valid future"


def _points(future: pa.Array) -> tuple[np.ndarray, np.ndarray] | None:
    """(each row's first point, as an index of the flat x/y values; those values) of a ``future``
    column, or None when a point or a value is null (the reference measures those rows)."""
    points = future.values  # the child of every row, ignoring a slice of ``future``
    if points.null_count or points.values.null_count:
        return None
    offsets = future.offsets.to_numpy(zero_copy_only=False).astype(np.int64) + points.offset
    flat = points.values.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
    return offsets, flat


def measure_batch(
    future: pa.Array, speed_mps: pa.Array, row: Callable[[int], Mapping[str, Any]]
) -> list[Motion | None]:
    """:func:`~poutine_label.audit.rules.measure` of every row, vectorised where the row allows."""
    future = future.combine_chunks() if isinstance(future, pa.ChunkedArray) else future
    speed_mps = speed_mps.combine_chunks() if isinstance(speed_mps, pa.ChunkedArray) else speed_mps
    n = len(future)
    out: list[Motion | None] = [_MISSING] * n
    points = _points(future)
    speeds = speed_mps.to_numpy(zero_copy_only=False).astype(np.float64)  # null -> nan
    if points is not None:
        offsets, flat = points
        lengths = np.diff(offsets)
        valid = future.is_valid().to_numpy(zero_copy_only=False) & np.isfinite(speeds)
        for length in np.unique(lengths[valid]):
            idx = np.flatnonzero(valid & (lengths == length))
            if length < 8 or length % 4:
                for short in idx.tolist():
                    out[short] = None  # rules.measure: too short or not whole seconds
                continue
            starts = offsets[idx]
            fut = flat[(starts[:, None] * 2 + np.arange(length * 2)[None, :])].reshape(len(idx), length, 2)
            for i, motion in zip(idx.tolist(), _measure_group(fut, speeds[idx]), strict=True):
                out[i] = motion
    return [measure(row(i)) if m is _MISSING else m for i, m in enumerate(out)]


def _measure_group(fut: np.ndarray, speeds: np.ndarray) -> list[Motion | None]:
    """The motions of ``k`` futures of the same length (``k x L x 2``) with finite speeds."""
    k, length, _ = fut.shape
    finite = np.isfinite(fut).all(axis=(1, 2))
    pts = np.concatenate([np.zeros((k, 1, 2)), fut], axis=1)
    seg = pts[:, 1:] - pts[:, :-1]
    seg_len = np.hypot(seg[..., 0], seg[..., 1])
    windows = seg_len.reshape(k, length // 4, 4).sum(axis=2)
    path = seg_len.sum(axis=1)
    moving = seg_len >= MIN_SEGMENT_M
    n_moving = moving.sum(axis=1)
    heading = _heading_end(seg, moving, n_moving, path)
    first_moving = np.argmax(moving, axis=1)
    first_x = seg[np.arange(k), first_moving, 0]
    backwards = (n_moving > 0) & (first_x < 0)
    out: list[Motion | None] = []
    for i in range(k):
        if not finite[i]:
            out.append(None)
            continue
        x_end, y_end = float(fut[i, -1, 0]), float(fut[i, -1, 1])
        h = None if math.isnan(heading[i]) else float(heading[i])
        lateral = None
        if h is not None and abs(h) < math.pi / 2:
            lo, hi = sorted((0.0, max(x_end, 0.0) * math.tan(h)))  # as rules.measure
            lateral = y_end - hi if y_end > hi else y_end - lo if y_end < lo else 0.0
        w = tuple(windows[i].tolist())
        out.append(
            Motion(
                v0=abs(float(speeds[i])),
                v_end=w[-1],
                windows=w,
                x_end=x_end,
                y_end=y_end,
                heading_end=h,
                lateral=lateral,
                path_m=float(path[i]),
                starts_backwards=bool(backwards[i]),
            )
        )
    return out


def _heading_end(seg: np.ndarray, moving: np.ndarray, n_moving: np.ndarray, path: np.ndarray) -> np.ndarray:
    """``rules._heading_end`` of every row (NaN for None): the moving segments' angles, unwrapped
    per row (padded to the right, which cannot change the entries before), averaged over the last 4."""
    k, length = moving.shape
    angles = np.zeros((k, length))
    # contiguous, as the reference's seg[moving, 1]: the same arctan2 loop gives the same bits
    angles[moving] = np.arctan2(seg[..., 1][moving], seg[..., 0][moving])
    rows, cols = np.nonzero(moving)
    packed = np.zeros((k, length))
    packed[rows, np.cumsum(moving, axis=1)[rows, cols] - 1] = angles[rows, cols]
    unwrapped = np.unwrap(packed, axis=1)
    out = np.full(k, np.nan)
    ok = (n_moving >= 2) & (path >= STOPPED_PATH_M)
    for count in np.unique(np.minimum(n_moving[ok], 4)):
        idx = np.flatnonzero(ok & (np.minimum(n_moving, 4) == count))
        ends = n_moving[idx]
        last = unwrapped[idx[:, None], ends[:, None] - count + np.arange(count)[None, :]]
        out[idx] = last.mean(axis=1)
    return out


# the columns the rules read besides the trajectories (rules.audit_caption's row)
ROW_COLUMNS = tuple(c for c in AUDIT_COLUMNS if c not in ("past", "future"))


@dataclass
class BatchAudit:
    """The ``checks`` rows of a batch of captions (one Arrow table) and what they found."""

    checks: pa.Table
    audited: int
    flagged: int
    flags: int


def audit_batch(batch: pa.RecordBatch | pa.Table, audit_id: str, audited_at: datetime) -> BatchAudit:
    """The checks of every caption of ``batch`` (the store's ``captions`` columns
    ``rules.AUDIT_COLUMNS``), each caption's in :data:`RULES` order: the rows
    ``flags.check_rows`` gives for each caption, as one table."""
    names = [c for c in ROW_COLUMNS if c in batch.schema.names]
    columns = [batch.column(c).to_pylist() for c in names]
    rows = [dict(zip(names, values, strict=True)) for values in zip(*columns, strict=True)]
    full: dict[int, dict[str, Any]] = {}

    def full_row(i: int) -> dict[str, Any]:  # the reference measures this one: it needs the lists
        if i not in full:
            full[i] = {**rows[i], **{c: batch.column(c)[i].as_py() for c in ("past", "future")}}
        return full[i]

    motions = measure_batch(batch.column("future"), batch.column("speed_mps"), full_row)
    out: dict[str, list[Any]] = {c: [] for c in _VARYING}
    flagged = flags = 0
    for row, m in zip(rows, motions, strict=True):
        checks = checks_given(row, m)
        n_flags = sum(c.status == "flag" for c in checks)
        flags += n_flags
        flagged += n_flags > 0
        _append(out, row, checks, m)
    return BatchAudit(_table(out, audit_id, audited_at), len(rows), flagged, flags)


_VARYING = ("caption_id", "frame_key", "dataset", "split", "rule", "status", "detail", "evidence_json")


def _append(out: dict[str, list[Any]], row: Mapping[str, Any], checks: list[Check], m: Motion | None) -> None:
    for c in ("caption_id", "frame_key", "dataset", "split"):
        out[c].extend([row.get(c)] * len(checks))
    fields = m.json_fields if m is not None else None
    fields_json = [""]  # the motion's JSON, written once for the checks that carry it
    for check in checks:
        out["rule"].append(check.rule)
        out["status"].append(check.status)
        out["detail"].append(check.detail)
        out["evidence_json"].append(_evidence_json(check.evidence, fields, fields_json))


_NOT_THERE: Any = object()


def _evidence_json(evidence: dict[str, Any], fields: dict[str, Any] | None, fields_json: list[str]) -> str:
    """``json.dumps(evidence, sort_keys=True)``, reusing the motion's JSON when ``evidence`` holds
    the motion's own values (the same objects, so the same text) and only keys sorting before them."""
    if not evidence:
        return "{}"
    if fields and all(evidence.get(k, _NOT_THERE) is v for k, v in fields.items()):
        rest = sorted(k for k in evidence if k not in fields)
        if not rest or rest[-1] < min(fields):
            if not fields_json[0]:
                fields_json[0] = json.dumps(fields, sort_keys=True)
            if not rest:
                return fields_json[0]
            return "{" + _head_json(evidence, rest) + ", " + fields_json[0][1:]
    return json.dumps(evidence, sort_keys=True)


def _table(out: dict[str, list[Any]], audit_id: str, audited_at: datetime) -> pa.Table:
    schema = SCHEMAS["checks"]
    n = len(out["rule"])
    columns = {
        **{c: pa.array(out[c], type=schema.field(c).type) for c in _VARYING},
        "severity": pa.array([SEVERITY[r] for r in out["rule"]], type=schema.field("severity").type),
        "audit_id": pa.array([audit_id] * n, type=schema.field("audit_id").type),
        "rules_version": pa.array([RULES_VERSION] * n, type=schema.field("rules_version").type),
        "rules_hash": pa.array([RULES_HASH] * n, type=schema.field("rules_hash").type),
        "audited_at": pa.array([audited_at] * n, type=schema.field("audited_at").type),
    }
    return pa.table([columns[name] for name in schema.names], schema=schema)


_HEADS: dict[tuple[Any, ...], str] = {}  # ("expected", "keep", "fits", ("keep",)) -> its JSON


def _head_json(evidence: dict[str, Any], keys: list[str]) -> str:
    """The JSON of ``evidence``'s ``keys`` (sorted) without braces; remembered for string values
    and lists of strings (the trajectory rules' expected label and fitting labels: a few dozen)."""
    values = [evidence[k] for k in keys]
    plain = all(type(v) is str or (type(v) is list and all(type(x) is str for x in v)) for v in values)
    key = tuple(x for k, v in zip(keys, values, strict=True) for x in (k, tuple(v) if type(v) is list else v))
    if plain and key in _HEADS:
        return _HEADS[key]
    head = ", ".join(f"{json.dumps(k)}: {json.dumps(evidence[k], sort_keys=True)}" for k in keys)
    if plain and len(_HEADS) < 4096:
        _HEADS[key] = head
    return head
