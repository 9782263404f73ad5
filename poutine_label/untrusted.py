"""Reading text that comes from outside (an engine's answer, a server's response body) without
trusting it, and keeping it storable.

* :func:`strict_json` parses strict JSON: no ``NaN``/``Infinity``, no duplicate object keys (the
  last value would win silently), and nesting too deep for the parser is an error
  (:class:`UntrustedJSON`), never a ``RecursionError``. Integers over Python's digit limit are
  refused by ``json`` itself (a ``ValueError``, also :class:`UntrustedJSON` here).
* :func:`storable_text` escapes what a UTF-8 string column cannot hold or should not (lone
  surrogates as ``\\udXXX``, NUL as ``\\x00``): the text is kept, escaped, never dropped.
* :func:`capped_text` keeps the first ``RAW_TEXT_LIMIT`` characters and says how long the text was.
* :func:`bounded_repr` describes any value (a dict nested 100K deep included) in bounded space.
"""

from __future__ import annotations

import json
import reprlib
from typing import Any

# A failure keeps at most this much of an answer's raw text (its full size goes into the detail).
RAW_TEXT_LIMIT = 64 * 1024
# A failure's detail (a parser's or validator's message) is cut here.
DETAIL_LIMIT = 2_000


class UntrustedJSON(ValueError):
    """Text that is not strict JSON; ``kind`` is ``json``, ``duplicate_key`` or ``depth``."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _no_constant(name: str) -> Any:
    raise UntrustedJSON("json", f"{name} is not valid JSON")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise UntrustedJSON("duplicate_key", f"duplicate key {bounded_repr(key)} in a JSON object")
        obj[key] = value
    return obj


def strict_json(text: str | bytes) -> Any:
    """``text`` parsed as strict JSON (see the module docstring); raises :class:`UntrustedJSON`."""
    try:
        return json.loads(text, object_pairs_hook=_unique_keys, parse_constant=_no_constant)
    except UntrustedJSON:
        raise
    except RecursionError:
        raise UntrustedJSON("depth", "JSON nested too deeply to parse") from None
    except ValueError as exc:  # JSONDecodeError, an integer over the digit limit, bad bytes
        raise UntrustedJSON("json", str(exc)) from None


def storable_text(text: str) -> str:
    """``text`` as a UTF-8 column keeps it: lone surrogates and NUL escaped, nothing dropped."""
    if "\x00" in text:
        text = text.replace("\x00", "\\x00")
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return text


def capped_text(text: str, limit: int = RAW_TEXT_LIMIT) -> tuple[str, str]:
    """``(kept, note)``: the first ``limit`` characters and, when cut, a note of the full size."""
    if len(text) <= limit:
        return text, ""
    return text[:limit], f"[raw text of {len(text)} characters; the first {limit} kept]"


_REPR = reprlib.Repr()
_REPR.maxlevel = 3
_REPR.maxstring = 200
_REPR.maxother = 200
_REPR.maxdict = _REPR.maxlist = _REPR.maxtuple = 8


def bounded_repr(value: Any) -> str:
    """A short description of any value: its type and a depth- and length-bounded repr."""
    try:
        text = _REPR.repr(value)
    except Exception:  # a hostile __repr__; the type name is still worth keeping
        text = "<unrepresentable>"
    return storable_text(text)


def type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__
