"""Which critical-object classes an explanation talks about: a documented lexicon per class.

The annotation prompt asks the model to "mention only the classes you marked yes" and to describe
how each of them influences the trajectory. Checking that needs to know which words name which
class. :data:`LEXICON` lists, per class, the words and phrases that refer to it (singular forms;
plurals are matched automatically). Matching is case-insensitive, on word boundaries, longest
phrase first, so "police car" is an emergency vehicle and not also a nearby "car", and "traffic
light" is a traffic element and not "traffic".

Why the extra structure:

* **Generic vehicle words** ("car", "vehicle", "truck", ...) can name the nearby vehicle, the
  conflicting vehicle, the special vehicle or the one opening a door. Such a word counts as a
  mention of ``nearby_vehicle`` or ``conflicting_vehicle`` (so a "yes" on either is described by
  it), and it is no contradiction while *any* vehicle class is "yes" ("the ambulance ... the
  vehicle" refers back to the ambulance).
* **The ego vehicle** is not a critical object: "ego vehicle", "our car" and similar are
  :data:`NEUTRAL` phrases that consume the words without naming a class.
* **Negated mentions** ("no pedestrians are present", "without any cyclists") do not claim that
  the object is there: a match preceded, within :data:`NEGATION_WINDOW` words of the same clause,
  by a word of :data:`NEGATIONS` is reported as negated. A negated mention neither contradicts a
  "no" nor describes a "yes".

The lexicon is part of the rules hash (``rules.RULES_HASH``): changing it marks every caption as
not yet audited under the current rules.
"""

from __future__ import annotations

import bisect
import re
from dataclasses import dataclass
from functools import cache

from poutine_label.schemas import CRITICAL_OBJECT_CLASSES

GENERIC_VEHICLE: tuple[str, ...] = (
    "vehicle",
    "car",
    "truck",
    "bus",
    "van",
    "suv",
    "sedan",
    "pickup",
    "lorry",
    "taxi",
    "motorcycle",
    "motorcyclist",
    "motorbike",
    "scooter",
    "moped",
    "trailer",
    "traffic",
    "lead vehicle",
    "leading vehicle",
)

VEHICLE_CLASSES: tuple[str, ...] = (
    "nearby_vehicle",
    "conflicting_vehicle",
    "emergency_vehicle",
    "special_vehicle",
    "door_opening_vehicle",
)

LEXICON: dict[str, tuple[str, ...]] = {
    "nearby_vehicle": (*GENERIC_VEHICLE, "nearby vehicle", "parked vehicle", "parked car"),
    "pedestrian": (
        "pedestrian",
        "person",
        "people",
        "walker",
        "jaywalker",
        "crowd",
        "man",
        "men",
        "woman",
        "women",
        "child",
        "children",
        "kid",
        "wheelchair",
        "stroller",
        "pedestrian crossing",
    ),
    "cyclist": ("cyclist", "bicyclist", "bicycle", "bike", "biker", "bicycle rider", "bike rider"),
    "construction": (
        "construction",
        "construction zone",
        "work zone",
        "roadwork",
        "road work",
        "construction worker",
        "road worker",
        "traffic cone",
        "cone",
        "barrel",
        "barricade",
        "barrier",
        "detour",
        "lane closure",
        "closed lane",
        "excavator",
    ),
    "traffic_element": (
        "traffic light",
        "traffic signal",
        "signal",
        "red light",
        "green light",
        "yellow light",
        "amber light",
        "stop sign",
        "yield sign",
        "sign",
        "signage",
        "stop line",
        "crosswalk",
        "pedestrian crossing",
        "zebra crossing",
        "speed limit",
        "road marking",
        "lane marking",
        "traffic element",
    ),
    "weather_condition": (
        "weather",
        "rain",
        "raining",
        "rainy",
        "wet road",
        "wet",
        "snow",
        "snowy",
        "ice",
        "icy",
        "fog",
        "foggy",
        "mist",
        "glare",
        "sun glare",
        "low visibility",
        "poor visibility",
        "reduced visibility",
        "storm",
        "slippery",
    ),
    "road_hazard": (
        "hazard",
        "road hazard",
        "hazardous",
        "pothole",
        "debris",
        "obstacle",
        "obstruction",
        "puddle",
        "flooding",
        "flooded",
        "slippery",
        "wet road",
        "barrier",
        "cone",
        "fallen tree",
        "object on the road",
    ),
    "emergency_vehicle": (
        "emergency vehicle",
        "ambulance",
        "fire truck",
        "fire engine",
        "police car",
        "police vehicle",
        "police",
        "siren",
        "flashing lights",
    ),
    "animal": ("animal", "dog", "cat", "deer", "bird", "horse", "cow", "wildlife", "pet", "geese", "goose"),
    "special_vehicle": (
        "special vehicle",
        "school bus",
        "garbage truck",
        "refuse truck",
        "tow truck",
        "construction vehicle",
        "street sweeper",
        "tractor",
        "tram",
        "streetcar",
        "trolley",
        "forklift",
        "golf cart",
        "oversized vehicle",
        "utility vehicle",
        "truck",
        "bus",
    ),
    "conflicting_vehicle": (
        *GENERIC_VEHICLE,
        "conflicting vehicle",
        "oncoming",
        "cross traffic",
        "crossing vehicle",
        "cutting in",
        "cut in",
        "cuts in",
        "merging vehicle",
    ),
    "door_opening_vehicle": (
        "door opening",
        "opening door",
        "open door",
        "car door",
        "door",
        "door opening vehicle",
    ),
}

NEUTRAL: tuple[str, ...] = (
    "ego vehicle",
    "ego car",
    "ego-vehicle",
    "ego",
    "our vehicle",
    "our car",
    "own vehicle",
    "own car",
    "expert vehicle",
    "host vehicle",
    "subject vehicle",
    "autonomous vehicle",
    "self-driving car",
    "bike lane",
    "bicycle lane",
    "bus lane",
    "bus stop",
    "traffic flow",
    "turn signal",
)

NEGATIONS: tuple[str, ...] = ("no", "not", "without", "none", "neither", "nor", "never", "absent", "absence")
NEGATION_WINDOW = 4
_CLAUSE_BREAK = re.compile(r"[.;:!?,()]|\b(?:but|while|although|however|whereas|and then)\b", re.I)
_IRREGULAR = {"person", "people", "man", "men", "woman", "women", "child", "children", "geese", "goose"}
_NO_PLURAL = {"traffic", "weather", "construction", "roadwork", "debris", "wildlife", "police", "ego"}


@dataclass(frozen=True)
class Mention:
    """One matched term: where it is, what it said, the classes it names, whether it is negated."""

    start: int
    end: int
    text: str
    term: str
    classes: tuple[str, ...]
    negated: bool

    @property
    def generic_vehicle(self) -> bool:
        return self.term in GENERIC_VEHICLE


def _word_pattern(word: str) -> str:
    base = re.escape(word)
    if word in _IRREGULAR or word in _NO_PLURAL or not word[-1].isalpha():
        return base
    if word.endswith("y") and len(word) > 2 and word[-2] not in "aeiou":
        return re.escape(word[:-1]) + r"(?:y|ies)"
    if word.endswith(("s", "x", "ch", "sh")):
        return base + r"(?:es)?"
    return base + r"s?"


def _term_pattern(term: str) -> str:
    *head, last = re.split(r"[\s_-]+", term)
    parts = [re.escape(w) for w in head] + [_word_pattern(last)]
    return r"[\s_-]+".join(parts)


@cache
def _term_classes() -> dict[str, tuple[str, ...]]:
    out: dict[str, list[str]] = {term: [] for term in NEUTRAL}
    for cls in CRITICAL_OBJECT_CLASSES:
        for term in LEXICON[cls]:
            out.setdefault(term, []).append(cls)
    return {term: tuple(classes) for term, classes in out.items()}


@cache
def _matcher() -> tuple[re.Pattern[str], list[str]]:
    terms = sorted(_term_classes(), key=lambda t: (-len(t), t))  # longest phrase first
    groups = "|".join(f"(?P<t{i}>{_term_pattern(t)})" for i, t in enumerate(terms))
    return re.compile(rf"(?<![\w-])(?:{groups})(?![\w-])", re.IGNORECASE), terms


def _negated(text: str, start: int) -> bool:
    before = text[:start]
    breaks = list(_CLAUSE_BREAK.finditer(before))
    clause = before[breaks[-1].end() :] if breaks else before
    words = re.findall(r"[a-z']+", clause.lower().replace("\u2019", "'"))[-NEGATION_WINDOW:]
    return any(w in NEGATIONS or w.endswith("n't") for w in words)


_WORD_START = re.compile(r"(?<![\w-])\w")


@cache
def _letter_matchers() -> dict[str, tuple[re.Pattern[str], list[str]]]:
    """:func:`_matcher`'s pattern split by the first letter of its terms, in the same order.

    The one big alternation tries all ~180 terms at every word start, which made the lexicon
    most of an audit's time. Under IGNORECASE an ASCII character matches an ASCII letter only
    when both lower-case to the same letter, so at a word starting with ASCII ``c`` only the terms
    starting with ``c`` can match, and in the big pattern's order the first of them that matches
    wins: the match is the same. A word starting with another character goes to the big pattern.
    """
    _, terms = _matcher()
    by_letter: dict[str, list[str]] = {}
    for term in terms:
        by_letter.setdefault(term[0].lower(), []).append(term)
    out = {}
    for letter, group in by_letter.items():
        alts = "|".join(f"(?P<t{i}>{_term_pattern(t)})" for i, t in enumerate(group))
        out[letter] = (re.compile(rf"(?:{alts})(?![\w-])", re.IGNORECASE), group)
    return out


def _find_terms(text: str) -> list[tuple[int, int, str]]:
    """(start, end, term) of every match of :func:`_matcher` in ``text``, as ``finditer`` finds them."""
    pattern, terms = _matcher()
    letters = _letter_matchers()
    found = []
    pos = 0
    for word in _WORD_START.finditer(text):
        start = word.start()
        if start < pos:  # inside the previous match
            continue
        first = text[start]
        if first.isascii():
            matcher = letters.get(first.lower())
            if matcher is None:
                continue
            m = matcher[0].match(text, start)
            group = matcher[1]
        else:
            m, group = pattern.match(text, start), terms
        if m is not None:
            found.append((start, m.end(), group[int(str(m.lastgroup)[1:])]))
            pos = m.end()
    return found


def _negated_at(text: str, start: int, break_ends: list[int]) -> bool:
    """:func:`_negated` given the ends of ``_CLAUSE_BREAK``'s matches in the whole ``text``.

    At a mention's start (a word start) the clause breaks found in ``text[:start]`` are those of
    ``text`` that end by ``start``: a break's match could only run past ``start`` through the
    space of "and then", and no term starts with "then" (a test holds the lexicon to that).
    """
    last = bisect.bisect_right(break_ends, start)
    clause = text[break_ends[last - 1] if last else 0 : start]
    words = re.findall(r"[a-z']+", clause.lower().replace("\u2019", "'"))[-NEGATION_WINDOW:]
    return any(w in NEGATIONS or w.endswith("n't") for w in words)


def find_mentions(text: str) -> list[Mention]:
    """Every lexicon term in ``text``, left to right (neutral phrases included, with no classes)."""
    text = text or ""
    classes = _term_classes()
    found = _find_terms(text)
    break_ends = [m.end() for m in _CLAUSE_BREAK.finditer(text)] if found else []
    return [
        Mention(start, end, text[start:end], term, classes[term], _negated_at(text, start, break_ends))
        for start, end, term in found
    ]


def mentioned_classes(text: str) -> dict[str, list[str]]:
    """Class -> the words (as written) that name it, leaving out negated mentions."""
    out: dict[str, list[str]] = {}
    for mention in find_mentions(text):
        if mention.negated:
            continue
        for cls in mention.classes:
            out.setdefault(cls, []).append(mention.text)
    return out


def lexicon_json() -> dict[str, object]:
    """The lexicon as plain data (for the rules hash and the documentation)."""
    return {
        "classes": {cls: list(LEXICON[cls]) for cls in CRITICAL_OBJECT_CLASSES},
        "generic_vehicle": list(GENERIC_VEHICLE),
        "vehicle_classes": list(VEHICLE_CLASSES),
        "neutral": list(NEUTRAL),
        "negations": list(NEGATIONS),
        "negation_window": NEGATION_WINDOW,
    }
