"""``inspect report``: a static, self-contained HTML audit report of a store.

The report is one ``index.html`` with inline CSS, charts drawn as inline SVG (no JavaScript, no
library, no network) and the images embedded as JPEG data URIs. It shows the summary (counts,
yes-rates, meta-behaviours, flag rates per rule), the quality the reviews measured
(``poutine_label.review.quality``: accuracy per part with intervals, rule precision) and a gallery of flagged and sampled frames: the
current front image with the expert future projected on it as dots, a bird's-eye plot of past and
future, the explanation with its class mentions highlighted, the labels with what the trajectory
suggests, and every flag.

Safety: every string from the model or the dataset reaches the page through Jinja with
``autoescape=True`` (the template never marks anything safe), and a Content-Security-Policy
meta tag (``default-src 'none'``) forbids scripts, so even an injection that escaped escaping
could not run.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import jinja2

from poutine_label import __version__
from poutine_label.audit.figures import bar_chart, birds_eye, future_overlay, highlight
from poutine_label.audit.images import ReportImages
from poutine_label.audit.queries import GALLERIES, Filters, sample_captions
from poutine_label.audit.rules import RULES, RULES_HASH, THRESHOLDS
from poutine_label.audit.summary import summarize
from poutine_label.errors import ConfigError
from poutine_label.review.quality import quality_of_store
from poutine_label.store import CaptionStore

TEMPLATES = Path(__file__).parent / "templates"
REPORT_FILE = "index.html"
CSP = (
    "default-src 'none'; img-src data: 'self'; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"
)


@dataclass(frozen=True)
class ReportOptions:
    gallery: str = "mixed"  # mixed: flagged frames first, then a random sample of the others
    limit: int = 24
    seed: int = 0
    rule: str | None = None
    root: Path | None = None
    dataset: str | None = None


def template_environment(*folders: Path) -> jinja2.Environment:
    """Autoescaped templates of ``folders`` and this package's (the review page shares its macros)."""
    return jinja2.Environment(
        loader=jinja2.FileSystemLoader([*folders, TEMPLATES]),
        autoescape=True,
        undefined=jinja2.StrictUndefined,
        trim_blocks=True,
        lstrip_blocks=True,
    )


def gallery_captions(store: CaptionStore, options: ReportOptions) -> list[dict[str, Any]]:
    if options.gallery not in GALLERIES:
        raise ConfigError(f"--gallery must be one of {', '.join(GALLERIES)}, got {options.gallery!r}")
    limit, seed = options.limit, options.seed
    if options.gallery == "sample":
        return sample_captions(store, limit, seed=seed)
    flagged = sample_captions(store, limit, seed=seed, filters=Filters(flagged=True, rule=options.rule))
    if options.gallery == "flagged":
        return flagged
    clean = sample_captions(store, limit, seed=seed, filters=Filters(flagged=False))
    # mixed: half flagged, half clean, and whichever has more fills in for the other
    n_flagged = min(len(flagged), max((limit + 1) // 2, limit - len(clean)))
    return flagged[:n_flagged] + clean[: limit - n_flagged]


def frame_card(caption: dict[str, Any], images: ReportImages) -> dict[str, Any]:
    """What the page shows of one caption (``figures.html.jinja`` and the labels)."""
    checks = caption["checks"]
    by_rule = {c["rule"]: c for c in checks}

    def expected(rule: str) -> str | None:
        return by_rule.get(rule, {}).get("evidence", {}).get("expected")

    return {
        "caption": caption,
        "image": images.embed(caption),
        "overlay": future_overlay(caption),
        "bev": birds_eye(caption.get("past"), caption.get("future")),
        "segments": highlight(caption.get("explanation") or "", caption.get("yes_classes") or []),
        "flags": [c for c in checks if c["status"] == "flag"],
        "audited": bool(checks),
        "expected_speed": expected("speed"),
        "expected_command": expected("command"),
    }


def _charts(summary: dict[str, Any]) -> dict[str, Any]:
    rules = summary["audit"]["rules"]
    return {
        "yes_rate": bar_chart("yes-rate per class", list(summary["yes_rate"].items()), percent=True),
        "speed": bar_chart("meta-behaviour: speed", [(k, float(v)) for k, v in summary["speed"].items()]),
        "command": bar_chart(
            "meta-behaviour: command", [(k, float(v)) for k, v in summary["command"].items()]
        ),
        "flags": bar_chart("flag rate per rule", [(r, rules[r]["flag_rate"]) for r in RULES], percent=True),
    }


def build_report(store: CaptionStore, out_dir: Path, options: ReportOptions | None = None) -> dict[str, Any]:
    """Write ``out_dir/index.html``; returns what was written (path, frames, images missing)."""
    options = options or ReportOptions()
    out_dir = Path(out_dir)
    summary = summarize(store)
    images = ReportImages(store, options.root, options.dataset)
    cards = [frame_card(c, images) for c in gallery_captions(store, options)]
    html = (
        template_environment()
        .get_template("report.html.jinja")
        .render(
            csp=CSP,
            summary=summary,
            quality=quality_of_store(store),
            charts=_charts(summary),
            cards=cards,
            missing=images.missing,
            options=options,
            thresholds=THRESHOLDS,
            rules_hash=RULES_HASH,
            generated_at=datetime.now(UTC).isoformat(timespec="seconds"),
            version=__version__,
        )
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / REPORT_FILE
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:  # a failed write (a full disk) leaves neither a half page nor its temporary
        tmp.write_text(html, encoding="utf-8")
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    result = {
        "file": str(path),
        "frames": len(cards),
        "flagged_frames": sum(bool(c["flags"]) for c in cards),
        "images_missing": sum(images.missing.values()),
        "missing_reasons": images.missing,
    }
    (out_dir / "report.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    return result
