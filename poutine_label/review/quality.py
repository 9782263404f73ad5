"""How often is the labeller right? Estimates from the reviewers' verdicts (``inspect quality``).

The unit is one verdict on one part: a caption judged by two reviewers counts twice (each verdict
is a measurement; their agreement is reported apart). Only each reviewer's latest verdict on a
caption counts (the ``reviews`` view).

* **accuracy** of each part (every critical-object class, the explanation, speed, command): the
  share of verdicts that judged it right, with a Wilson 95 % score interval (sound at 0 and 1 and
  for small counts, unlike the normal approximation);
* **precision and recall** of each class's "yes": a class is yes or no, so a verdict says what the
  truth was (right: the answer; wrong: the other value); precision = TP / (TP + FP), recall =
  TP / (TP + FN), each with its interval;
* per dataset and overall;
* **rule precision**: of the reviewed captions an audit rule flagged (when reviewed), the share
  where a reviewer judged wrong a part the rule is about (:data:`RULE_PARTS`);
* **agreement**: Cohen's kappa of every pair of reviewers over the (caption, part) items both
  judged, pooled and per part; ``kappa`` is the pair's when there are exactly two reviewers.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

from poutine_label.audit.rules import RULES
from poutine_label.review.records import Review, load_reviews
from poutine_label.schemas import CRITICAL_OBJECT_CLASSES
from poutine_label.store import CaptionStore
from poutine_label.store.tables import REVIEW_PARTS

Z95 = 1.959963984540054
OVERALL = "overall"
# The answer parts each audit rule is about: a flag is confirmed when a reviewer judged one wrong.
RULE_PARTS: dict[str, tuple[str, ...]] = {
    "speed": ("speed",),
    "command": ("command",),
    "unmarked_class": (*CRITICAL_OBJECT_CLASSES, "explanation"),
    "missing_class": (*CRITICAL_OBJECT_CLASSES, "explanation"),
    "length": ("explanation",),
    "other": ("speed", "command"),
}


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """The Wilson score interval of a proportion (None when ``n`` is 0)."""
    if n <= 0:
        return None
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def proportion(successes: int, n: int) -> dict[str, Any]:
    """``{n, k, value, low, high}`` of a proportion (value and interval None when n is 0)."""
    interval = wilson(successes, n)
    return {
        "n": n,
        "k": successes,
        "value": successes / n if n else None,
        "low": interval[0] if interval else None,
        "high": interval[1] if interval else None,
    }


def _said_yes(review: Review, name: str) -> bool:
    return getattr(review.answer.critical_objects, name) == "yes"


def _group(reviews: Sequence[Review]) -> dict[str, Any]:
    parts = {}
    for part in REVIEW_PARTS:
        judged = [r.verdicts[part] for r in reviews if part in r.verdicts]
        parts[part] = proportion(judged.count("right"), len(judged))
    classes = {}
    for name in CRITICAL_OBJECT_CLASSES:
        cells: Counter[str] = Counter()
        for r in reviews:
            verdict = r.verdicts.get(name)
            if verdict is not None:
                yes = _said_yes(r, name)
                cells[
                    {(True, "right"): "tp", (True, "wrong"): "fp", (False, "wrong"): "fn"}.get(
                        (yes, verdict), "tn"
                    )
                ] += 1
        classes[name] = {
            **{cell: cells[cell] for cell in ("tp", "fp", "fn", "tn")},
            "precision": proportion(cells["tp"], cells["tp"] + cells["fp"]),
            "recall": proportion(cells["tp"], cells["tp"] + cells["fn"]),
        }
    rejected = sum(r.rejected for r in reviews)
    return {
        "verdicts": len(reviews),
        "captions": len({r.caption_id for r in reviews}),
        "caption_right": proportion(len(reviews) - rejected, len(reviews)),
        "parts": parts,
        "classes": classes,
    }


def rule_precision(reviews: Iterable[Review]) -> dict[str, dict[str, Any]]:
    """Per rule: of the verdicts on captions it flagged, the share that judged one of its parts wrong."""
    out = {}
    reviews = list(reviews)
    for rule in RULES:
        flagged = [r for r in reviews if rule in r.flags]
        confirmed = sum(any(r.verdicts.get(p) == "wrong" for p in RULE_PARTS[rule]) for r in flagged)
        out[rule] = {"parts": list(RULE_PARTS[rule]), **proportion(confirmed, len(flagged))}
    return out


def cohen_kappa(pairs: Sequence[tuple[str, str]]) -> float | None:
    """Cohen's kappa of paired right/wrong labels (None: no pairs, or chance agreement is certain)."""
    n = len(pairs)
    if not n:
        return None
    observed = sum(a == b for a, b in pairs) / n
    first, second = Counter(a for a, _ in pairs), Counter(b for _, b in pairs)
    chance = sum(first[label] * second[label] for label in ("right", "wrong")) / (n * n)
    if chance >= 1.0:
        return None
    return (observed - chance) / (1 - chance)


def agreement(reviews: Sequence[Review]) -> list[dict[str, Any]]:
    """Cohen's kappa of each pair of reviewers on the (caption, part) items both judged."""
    by_reviewer: dict[str, dict[str, Review]] = {}
    for r in reviews:
        by_reviewer.setdefault(r.reviewer, {})[r.caption_id] = r
    out = []
    for a, b in itertools.combinations(sorted(by_reviewer), 2):
        shared = sorted(set(by_reviewer[a]) & set(by_reviewer[b]))
        per_part: dict[str, list[tuple[str, str]]] = {}
        for cid in shared:
            va, vb = by_reviewer[a][cid].verdicts, by_reviewer[b][cid].verdicts
            for part in REVIEW_PARTS:
                if part in va and part in vb:
                    per_part.setdefault(part, []).append((va[part], vb[part]))
        pooled = [pair for pairs in per_part.values() for pair in pairs]
        out.append(
            {
                "reviewers": [a, b],
                "captions": len(shared),
                "items": len(pooled),
                "observed_agreement": sum(x == y for x, y in pooled) / len(pooled) if pooled else None,
                "kappa": cohen_kappa(pooled),
                "parts": {part: cohen_kappa(pairs) for part, pairs in per_part.items()},
            }
        )
    return out


def quality(reviews: Sequence[Review]) -> dict[str, Any]:
    """The whole estimate (see the module docstring) as JSON-ready data."""
    datasets = sorted({r.dataset for r in reviews})
    groups = {OVERALL: _group(reviews)}
    groups |= {d: _group([r for r in reviews if r.dataset == d]) for d in datasets}
    pairs = agreement(reviews)
    reviewers = sorted({r.reviewer for r in reviews})
    return {
        "verdicts": len(reviews),
        "captions": len({r.caption_id for r in reviews}),
        "reviewers": reviewers,
        "confidence": 0.95,
        "interval": "wilson",
        "groups": groups,
        "rules": rule_precision(reviews),
        "agreement": pairs,
        "kappa": pairs[0]["kappa"] if len(reviewers) == 2 else None,
    }


def quality_of_store(store: CaptionStore) -> dict[str, Any]:
    """:func:`quality` of the store's reviews (each reviewer's latest verdict per caption)."""
    return quality(load_reviews(store))
