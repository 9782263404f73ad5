"""The root command: wires the command groups and maps errors to exit codes (see ``errors.py``).

Each command's module is imported only when that command runs (``lazy.py``): ``--help`` and
``--version`` load Typer and Rich, not DuckDB, Arrow, SciPy, the plugins or a model stack.
To register a command, add a :class:`LazyCommand` row to :data:`COMMANDS`: its name, where its
Typer app or command function lives (``"module:attribute"``) and the one line ``--help`` shows
(the first line of the command's own help; ``tests/test_cli_startup.py`` checks they agree).
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import typer
from typer.core import TyperGroup

from poutine_label import __version__
from poutine_label.cli.lazy import LazyCommand, LazyCommands
from poutine_label.cli.output import safe_text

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
        from poutine_label.store import StoreWarning  # a warning's first show, not every start-up

        if issubclass(category, StoreWarning):
            print(f"warning: {safe_text(message)}", file=sys.stderr)
        else:
            previous(message, category, *args, **kwargs)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


COMMANDS = (
    LazyCommand(
        "run",
        "poutine_label.cli.run:run_command",
        "Caption every annotation frame of a dataset and store the validated answers.",
    ),
    LazyCommand(
        "prompt",
        "poutine_label.cli.prompt:prompt_command",
        "Print the system prompt and user turn of one frame, each image's token count and the total.",
    ),
    LazyCommand(
        "demo",
        "poutine_label.cli.demo:demo_command",
        "Write demo data and a tiny RANDOMLY INITIALISED Qwen2.5-VL, then print the commands to run.",
    ),
    LazyCommand(
        "score",
        "poutine_label.cli.score:score_command",
        "RFS (official algorithm) and ADE@3s/5s against the top-rated trajectory, per category and overall.",
    ),
    LazyCommand(
        "datasets",
        "poutine_label.cli.datasets:app",
        "Dataset reader plugins: list them, dump a dataset's frames.",
    ),
    LazyCommand("engines", "poutine_label.cli.engines:app", "Inference engine plugins."),
    LazyCommand("inspect", "poutine_label.cli.inspect:app", "Audit the captions of a store."),
    LazyCommand(
        "export", "poutine_label.cli.export:app", "Export training data for a Poutine-style planner."
    ),
    LazyCommand("store", "poutine_label.cli.store:app", "Maintain a caption store."),
    LazyCommand(
        "review",
        "poutine_label.cli.review:review_command",
        "Review captions in the browser: mark each part right or wrong, correct it, add a note.",
    ),
)


class PoutineGroup(TyperGroup):
    """Turns library errors into one-line messages with a next step and a documented exit code;
    resolves the commands of :data:`COMMANDS` on first use."""

    def __init__(self, **attrs: Any) -> None:
        super().__init__(**attrs)
        self.commands = LazyCommands(self.commands, COMMANDS)
        self._listing = False

    def list_commands(self, ctx: ClickContext) -> list[str]:
        return list(self.commands)

    def get_command(self, ctx: ClickContext, cmd_name: str) -> Any:
        if self._listing and isinstance(self.commands, LazyCommands):
            return self.commands.listed(cmd_name)
        return self.commands.get(cmd_name)

    def format_help(self, ctx: ClickContext, formatter: Any) -> None:
        self._listing = True  # the command list shows each row's help line; nothing is imported
        try:
            super().format_help(ctx, formatter)
        finally:
            self._listing = False

    def invoke(self, ctx: ClickContext) -> Any:
        try:
            with one_line_store_warnings():
                return super().invoke(ctx)
        except (typer.Exit, typer.Abort, typer.TyperException):
            raise
        except BrokenPipeError:  # stdout closed early (| head): not an error
            raise typer.Exit(0) from None
        except KeyboardInterrupt:
            from poutine_label.cli.errors import EXIT_INTERRUPTED

            typer.echo(
                "interrupted: finished captions are stored; re-run the same command to resume", err=True
            )
            raise typer.Exit(EXIT_INTERRUPTED) from None
        except Exception as exc:
            from poutine_label.cli.errors import report_exception  # it imports the store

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


def main() -> None:
    app()
