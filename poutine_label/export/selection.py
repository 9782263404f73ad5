"""Seeded, stratified frame selection: a fraction of each scenario, captions on a share of those.

The paper captioned WOD-E2E and CoVLA at 1 Hz, then trained on about 20 % of WOD-E2E and 10 % of
CoVLA frames "uniformly subsampled across scenarios", "so that captions accompanied half of the
selected frames". That arithmetic holds at the datasets' native rates (WOD-E2E 10 Hz: 20 % of the
frames is twice the 1 Hz captions), so the pool here is every frame of a scenario with the SFT
inputs, and per scenario of ``n`` pool frames:

* ``k = round_s(fraction * n)`` frames are wanted, where ``round_s`` rounds up with probability
  equal to the fractional part (a 20 % draw from 3 frames gives 1 frame 60 % of the time, so the
  expected count is exact);
* ``c = round_s(caption_share * k)`` of them are chain-of-thought samples, drawn from the
  scenario's captioned frames, and the other ``k - c`` are trajectory-only samples, drawn from the
  frames without a caption (a captioned frame only when those run out, as in a dataset whose every
  frame is captioned);
* when the scenario has fewer captions than ``c``, every caption is used and the trajectory-only
  count follows the share (``c_used * (1 - share) / share``): the mix stays the paper's and the
  shortfall is reported (``captions_short``), never hidden by a smaller share.

The default share (``caption_share=None``) is the paper's 0.5 where the scenario's pool has frames
without a caption (WOD-E2E and CoVLA: a native-rate pool, captions at 1 Hz), and 1 where every
pool frame has one (a frames-jsonl dataset captioned whole, whose pool is its captioned frames):
there, half the share would leave half the captions unused for trajectory-only samples of the
very same frames.

Every random number is a hash of (seed, purpose, frame or scenario key), not a draw from a shared
generator, so a frame's fate depends only on its own scenario: adding scenarios, or captions to
other scenarios, changes nothing already selected, and the same seed always gives the same export.
"""

from __future__ import annotations

import hashlib
import heapq
import math
from collections.abc import Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass

from poutine_label.frames import Frame


def unit_hash(seed: int, purpose: str, key: str) -> float:
    """A uniform number in [0, 1) determined by (seed, purpose, key)."""
    digest = hashlib.blake2b(f"{seed}\x1f{purpose}\x1f{key}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2**64


def stochastic_round(x: float, u: float) -> int:
    """floor(x), plus 1 when ``u`` falls below the fractional part: unbiased for uniform ``u``."""
    base = math.floor(x)
    return base + (1 if u < x - base else 0)


PAPER_CAPTION_SHARE = 0.5  # the paper: "captions accompanied half of the selected frames"


def default_caption_share(frames: Sequence[Frame], captioned: Collection[str]) -> float:
    """The share of a scenario without ``--caption-share``: 1 when every pool frame has a caption,
    else the paper's (see the module docstring)."""
    every = bool(frames) and all(str(f.key) in captioned for f in frames)
    return 1.0 if every else PAPER_CAPTION_SHARE


@dataclass(frozen=True)
class Choice:
    """A selected frame and whether it becomes a chain-of-thought sample (uses its caption)."""

    frame: Frame
    use_caption: bool


@dataclass(frozen=True)
class ScenarioSelection:
    """One scenario's choices (in frame order) and what the share could not get."""

    choices: list[Choice]
    captions_short: int = 0  # chain-of-thought samples the share asked for but no caption could fill
    trajectory_at_captioned: int = 0  # trajectory-only samples taken from captioned frames
    caption_share: float = PAPER_CAPTION_SHARE  # the share the selection used

    def __iter__(self) -> Iterator[Choice]:
        return iter(self.choices)

    def __len__(self) -> int:
        return len(self.choices)


def select_scenario(
    scenario: str,
    frames: Sequence[Frame],
    captioned: Collection[str],
    *,
    fraction: float,
    caption_share: float | None,
    seed: int,
) -> ScenarioSelection:
    """The selection of one scenario's pool frames (see the module docstring); ``caption_share``
    None is :func:`default_caption_share`."""
    if caption_share is None:
        caption_share = default_caption_share(frames, captioned)
    if not frames:
        return ScenarioSelection([], caption_share=caption_share)
    k = min(len(frames), stochastic_round(fraction * len(frames), unit_hash(seed, "count", scenario)))
    with_caption = [f for f in frames if str(f.key) in captioned]
    wanted = stochastic_round(caption_share * k, unit_hash(seed, "cot-count", scenario))
    c = min(len(with_caption), wanted)
    cot = sorted(with_caption, key=lambda f: unit_hash(seed, "cot", str(f.key)))[:c]
    if c == wanted:
        t = k - c
    else:  # too few captions: keep the share, report the shortfall
        t = stochastic_round(c * (1 - caption_share) / caption_share, unit_hash(seed, "traj-count", scenario))
    cot_keys = {str(f.key) for f in cot}
    rest = [f for f in frames if str(f.key) not in cot_keys]
    rest.sort(key=lambda f: (str(f.key) in captioned, unit_hash(seed, "select", str(f.key))))
    trajectory = rest[:t]
    chosen = {str(f.key): True for f in cot} | {str(f.key): False for f in trajectory}
    return ScenarioSelection(
        [Choice(f, chosen[str(f.key)]) for f in frames if str(f.key) in chosen],
        captions_short=wanted - c,
        trajectory_at_captioned=sum(1 for f in trajectory if str(f.key) in captioned),
        caption_share=caption_share,
    )


def held_out_scenarios(scenarios: Iterable[str], count: int, seed: int) -> set[str]:
    """``count`` scenarios drawn by hash rank (whole scenarios, so no sequence is on both sides).

    ``scenarios`` may be a stream: only the ``count`` lowest ranks seen so far are held (``nsmallest``
    is ``sorted(...)[:count]``, ties in input order included)."""
    if count <= 0:
        return set()
    return set(heapq.nsmallest(count, scenarios, key=lambda s: unit_hash(seed, "held-out", s)))
