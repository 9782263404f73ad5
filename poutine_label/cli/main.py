"""The root command: wires the command groups and maps errors to exit codes (see ``errors.py``)."""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import typer
from typer.core import TyperGroup

from poutine_label import __version__
from poutine_label.cli import datasets, engines, export, inspect, store
from poutine_label.cli.demo import demo_command
from poutine_label.cli.errors import EXIT_INTERRUPTED, report_exception
from poutine_label.cli.output import safe_text
from poutine_label.cli.prompt import prompt_command
from poutine_label.cli.review import review_command
from poutine_label.cli.run import run_command
from poutine_label.cli.score import score_command
from poutine_label.store import StoreWarning

if TYPE_CHECKING:
    # typer vendors click and does not re-export the base Context that TyperGroup.invoke takes
    # (typer.Context is a subclass of it); typer is pinned to 0.29.x.
    from typer._click import Context as ClickContext


@contextlib.contextmanager
def one_line_store_warnings() -> Iterator[None]:
    """A :class:`StoreWarning` (parts left out of the views) as one escaped line on stderr,
    ``warning: ...``, instead of Python's two-line format; other warnings as before."""
    previous = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], *args: Any, **kwargs: Any) -> None:
        if issubclass(category, StoreWarning):
            print(f"warning: {safe_text(message)}", file=sys.stderr)
        else:
            previous(message, category, *args, **kwargs)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


class PoutineGroup(TyperGroup):
    """Turns library errors into one-line messages with a next step and a documented exit code."""

    def invoke(self, ctx: ClickContext) -> Any:
        try:
            with one_line_store_warnings():
                return super().invoke(ctx)
        except (typer.Exit, typer.Abort, typer.TyperException):
            raise
        except BrokenPipeError:  # stdout closed early (| head): not an error
            raise typer.Exit(0) from None
        except KeyboardInterrupt:
            typer.echo(
                "interrupted: finished captions are stored; re-run the same command to resume", err=True
            )
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except Exception as exc:
            raise typer.Exit(report_exception(exc)) from None


app = typer.Typer(
    cls=PoutineGroup,
    name="poutine-label",
    help="Language-annotated training data for driving VLMs: read logs, caption with a VLM, audit, export.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"poutine-label {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="print the version"
    ),
) -> None:
    """poutine-label."""


app.command("run")(run_command)
app.command("prompt")(prompt_command)
app.command("demo")(demo_command)
app.command("score")(score_command)
app.command("review")(review_command)
app.add_typer(datasets.app, name="datasets")
app.add_typer(engines.app, name="engines")
app.add_typer(inspect.app, name="inspect")
app.add_typer(export.app, name="export")
app.add_typer(store.app, name="store")


def main() -> None:
    app()
