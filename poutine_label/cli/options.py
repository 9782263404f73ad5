"""Options shared by commands: the parsers of option text, and Typer parameters built from a
declaration (:func:`declared_command`, how ``run`` gets its options from ``RunOptions``)."""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import typer

from poutine_label.pipeline.options import (
    CURRENT_FRONT_PIXELS_HELP,
    MAX_IMAGE_PIXELS_HELP,
    OTHER_MAX_SIZE_HELP,
    Option,
    declared_options,
    image_policy_options,
    parse_kv,
    pixels_option,
    reader_options,
    size_option,
)

__all__ = [
    "CURRENT_FRONT_PIXELS_HELP",
    "MAX_IMAGE_PIXELS_HELP",
    "OTHER_MAX_SIZE_HELP",
    "declared_command",
    "image_policy_options",
    "parse_kv",
    "pixels_option",
    "reader_options",
    "size_option",
    "typer_parameter",
]

D = TypeVar("D")


def typer_parameter(spec: Option) -> inspect.Parameter:
    """The Typer parameter of one declared option: its flags, help, bounds and help panel."""
    info = typer.Option(*spec.flags, help=spec.help, min=spec.min, max=spec.max, rich_help_panel=spec.group)
    return inspect.Parameter(
        spec.name,
        inspect.Parameter.KEYWORD_ONLY,
        default=inspect.Parameter.empty if spec.required else spec.default,
        annotation=Annotated[spec.annotation, info],
    )


def declared_command(declaration: type[D]) -> Callable[[Callable[[D], None]], Callable[..., None]]:
    """Make ``body(options)`` a Typer command whose parameters are the fields of ``declaration``
    (a dataclass of ``pipeline.options.option`` fields): Typer reads the ``__signature__`` built
    here, and the values it parses become one ``declaration`` instance."""

    def wrap(body: Callable[[D], None]) -> Callable[..., None]:
        def command(**values: Any) -> None:
            body(declaration(**values))

        command.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
            [typer_parameter(spec) for spec in declared_options(declaration)]
        )
        command.__name__, command.__qualname__ = body.__name__, body.__qualname__
        command.__doc__, command.__module__ = body.__doc__, body.__module__
        return command

    return wrap
