"""Plugin options: declared by the plugin, converted by the core.

A plugin names a Pydantic model of its own options in a class variable (``Engine.Options``,
``Reader.Options``): one typed field per option, with its default and a description, and
validators for ranges and choices. The core does the rest, the same way for every plugin:

- :func:`parse_plugin_options` converts what the user gave (``--engine-opt KEY=VALUE`` and
  ``--reader-opt`` arrive as strings; Python callers pass values) into that model. An empty
  string means "the default"; a text option is kept as given, others are stripped; a list or a
  dict may be written as JSON (a list also as ``a,b,c``); booleans (``true``/``false``/``yes``/
  ``no``/``on``/``off``/``1``/``0``), integers and numbers are converted by Pydantic's own rules. A ``ValidationError`` becomes one
  :class:`~poutine_label.errors.ConfigError` line naming the plugin and the option
  (``engine vllm: unknown option 'tensor_paralel_size'``, with the nearest known name as the hint;
  ``engine vllm: option max_num_seqs='abc' is not an integer``).
- :func:`describe_options` lists a model's options (name, type, default, description) for
  ``poutine-label engines list --options`` and ``datasets list --options``.

A validator with something to say raises :class:`OptionError` (a ``ValueError``, which Pydantic
reports as that field's error) with its own hint. The run record keeps what the user gave (the raw
strings), not the converted model: a record says what was asked, and an engine's ``info()`` says
what it made of it.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
from collections.abc import Mapping
from typing import Annotated, Any, Literal, TypeVar, Union, get_args, get_origin

import annotated_types
from pydantic import BaseModel, ConfigDict, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from poutine_label.errors import ConfigError

M = TypeVar("M", bound="PluginOptions")


class PluginOptions(BaseModel):
    """Base of every plugin's options model: unknown options are refused, values are frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    def to_json(self) -> dict[str, Any]:
        """The options that are set (``None`` leaves the library's default), JSON-ready."""
        return self.model_dump(mode="json", exclude_none=True)


class NoOptions(PluginOptions):
    """What a plugin that declares no options takes: nothing (any option is unknown)."""


class OptionError(ValueError):
    """Raised by an options validator: the reason, and what to do instead."""

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


def lower(value: Any) -> Any:
    """A before-validator for choices: ``" WEIGHTS "`` is ``weights``."""
    return value.strip().lower() if isinstance(value, str) else value


# --------------------------------------------------------------------------------------------- parsing
def parse_plugin_options(kind: str, name: str, cls: type[M], raw: Mapping[str, Any] | None) -> M:
    """``raw`` (CLI strings or Python values) as ``cls``; a bad option is one :class:`ConfigError`.

    ``kind`` and ``name`` say whose options they are in the message (``engine``, ``vllm``).
    """
    values = {
        str(key).strip(): _prepare(kind, name, cls, str(key).strip(), v) for key, v in (raw or {}).items()
    }
    values = {k: v for k, v in values.items() if v is not _UNSET}
    try:
        return cls.model_validate(values)
    except ValidationError as exc:
        raise _config_error(kind, name, cls, exc) from None


_UNSET = object()


def _prepare(kind: str, name: str, cls: type[PluginOptions], key: str, value: Any) -> Any:
    """A value as Pydantic should see it: empty text unset, text stripped (kept as given for a text
    option), a list or dict from text."""
    if value is None:
        return _UNSET
    if not isinstance(value, str):
        return value
    text = value.strip()
    if not text:
        return _UNSET
    field = cls.model_fields.get(key)
    if field is not None and _unwrap(field.annotation) is str:
        return value
    shape = _collection(field.annotation) if field is not None else None
    if shape is None:
        return text
    if text[0] in "[{":
        try:
            return json.loads(text)
        except ValueError as exc:
            raise ConfigError(f"{kind} {name}: option {key}={text!r} is not valid JSON: {exc}") from None
    if shape is dict:
        raise ConfigError(
            f"{kind} {name}: option {key}={text!r} is not a JSON object", hint=f'{key}={{"key": "value"}}'
        )
    return [item.strip() for item in text.split(",") if item.strip()]


def _unwrap(annotation: Any) -> Any:
    """``Annotated[X, ...]`` and ``X | None`` as ``X``."""
    while True:
        origin = get_origin(annotation)
        if origin is Annotated:
            annotation = get_args(annotation)[0]
        elif origin in (Union, types.UnionType):
            members = [a for a in get_args(annotation) if a is not type(None)]
            if len(members) != 1:
                return annotation
            annotation = members[0]
        else:
            return annotation


def _collection(annotation: Any) -> type | None:
    """``list`` for a list-like option (list, tuple, set), ``dict`` for a mapping, else None."""
    inner = _unwrap(annotation)
    origin = get_origin(inner) or inner
    if origin in (list, tuple, set, frozenset):
        return list
    if origin is dict:
        return dict
    return None


_KINDS = {
    "int_parsing": "is not an integer",
    "int_type": "is not an integer",
    "int_from_float": "is not an integer",
    "float_parsing": "is not a number",
    "float_type": "is not a number",
    "finite_number": "is not a finite number",
    "bool_parsing": "is not a boolean",
    "bool_type": "is not a boolean",
    "string_type": "is not text",
    "list_type": "is not a list",
    "tuple_type": "is not a list",
    "dict_type": "is not a JSON object",
    "missing": "is required",
}
_BOUNDS = {"greater_than_equal", "greater_than", "less_than_equal", "less_than"}


def _config_error(kind: str, name: str, cls: type[PluginOptions], exc: ValidationError) -> ConfigError:
    """The first problem of ``exc`` as one line (all unknown options together)."""
    errors = exc.errors()
    unknown = [str(e["loc"][0]) for e in errors if e["type"] == "extra_forbidden" and e["loc"]]
    if unknown:
        return _unknown(kind, name, cls, unknown)
    err = errors[0]
    more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
    loc = err.get("loc") or ()
    option = str(loc[0]) if loc else None
    field = cls.model_fields.get(option) if option else None
    cause = (err.get("ctx") or {}).get("error")
    hint = getattr(cause, "hint", None)
    if option is None:  # a model validator: a rule over several options
        return ConfigError(f"{kind} {name}: {cause or err['msg']}{more}", hint=hint)
    shown = "" if err["type"] == "missing" else f"={err.get('input')!r}"
    if err["type"] in _KINDS:
        reason = _KINDS[err["type"]]
        if err["type"] == "bool_parsing":
            hint = "use true or false"
    elif err["type"] in _BOUNDS and field is not None:
        reason = f"must be {_bounds_text(field) or err['msg']}"
    elif err["type"] == "literal_error" and field is not None:
        reason, hint = "is not supported", f"one of: {', '.join(map(str, _choices(field)))}"
    elif cause is not None:
        return ConfigError(f"{kind} {name}: option {option}: {cause}{more}", hint=hint)
    else:
        reason = err["msg"][:1].lower() + err["msg"][1:]
    return ConfigError(f"{kind} {name}: option {option}{shown} {reason}{more}", hint=hint)


def _unknown(kind: str, name: str, cls: type[PluginOptions], unknown: list[str]) -> ConfigError:
    known = sorted(cls.model_fields)
    listed = ", ".join(repr(u) for u in unknown)
    message = f"{kind} {name}: unknown option{'s' if len(unknown) > 1 else ''} {listed}"
    if not known:
        return ConfigError(message, hint=f"the {kind} {name} takes no options")
    near = difflib.get_close_matches(unknown[0], known, n=1)
    if near:
        listing = _LISTINGS.get(kind)
        return ConfigError(message, hint=f"did you mean {near[0]!r}?" + (f" ({listing})" if listing else ""))
    return ConfigError(message, hint=f"known: {', '.join(known)}")


# Where the CLI lists every option of a kind of plugin (the hint of an unknown option).
_LISTINGS = {
    "engine": "poutine-label engines list --options",
    "reader": "poutine-label datasets list --options",
}


def _bounds(field: FieldInfo) -> tuple[tuple[str, Any] | None, tuple[str, Any] | None]:
    low: tuple[str, Any] | None = None
    high: tuple[str, Any] | None = None
    for item in field.metadata:
        if isinstance(item, annotated_types.Ge):
            low = (">=", item.ge)
        elif isinstance(item, annotated_types.Gt):
            low = (">", item.gt)
        elif isinstance(item, annotated_types.Le):
            high = ("<=", item.le)
        elif isinstance(item, annotated_types.Lt):
            high = ("<", item.lt)
    return low, high


def _bounds_text(field: FieldInfo) -> str:
    low, high = _bounds(field)
    if low and high:
        return f"between {low[1]} and {high[1]}"
    bound = low or high
    return f"{bound[0]} {bound[1]}" if bound else ""


def _choices(field: FieldInfo) -> tuple[Any, ...]:
    inner = _unwrap(field.annotation)
    return get_args(inner) if get_origin(inner) is Literal else ()


# --------------------------------------------------------------------------------------------- listing
@dataclasses.dataclass(frozen=True)
class OptionDoc:
    """One option as ``list --options`` shows it."""

    name: str
    type: str
    default: Any  # None: unset (the library's own default)
    required: bool
    description: str

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def describe_options(cls: type[PluginOptions]) -> list[OptionDoc]:
    """Every option of ``cls`` in declaration order."""
    docs = []
    for key, field in cls.model_fields.items():
        required = field.default is PydanticUndefined and field.default_factory is None
        default = None if required else field.get_default(call_default_factory=True)
        if isinstance(default, tuple):
            default = list(default)
        docs.append(OptionDoc(key, type_label(field), default, required, field.description or ""))
    return docs


def type_label(field: FieldInfo) -> str:
    """``int >= 1``, ``float between 0.01 and 1.0``, ``xgrammar|guidance``, ``list of text``..."""
    label = _type_name(_unwrap(field.annotation))
    bounds = _bounds_text(field)
    return f"{label} {bounds}" if bounds else label


def _type_name(annotation: Any) -> str:
    annotation = _unwrap(annotation)
    origin = get_origin(annotation)
    if origin is Literal:
        return "|".join(str(a) for a in get_args(annotation))
    if origin in (list, tuple, set, frozenset):
        args = [a for a in get_args(annotation) if a is not Ellipsis]
        return f"list of {_type_name(args[0])}" if args else "list"
    if annotation is dict or origin is dict:
        return "JSON object"
    names = {bool: "bool", int: "int", float: "float", str: "text"}
    if annotation in names:
        return names[annotation]
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(annotation) if a is not type(None))
    return getattr(annotation, "__name__", str(annotation))
