"""The README and the guides under docs/ stay short, linked and in step with CI and the CLI."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import typer

from poutine_label.cli.main import app

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
README_MAX_LINES = 400

_FENCE = re.compile(r"^(```|~~~)")
_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")


def _prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks (a `#` in a shell script is no heading, nor a link)."""
    lines, in_code = [], False
    for line in text.splitlines():
        if _FENCE.match(line.lstrip()):
            in_code = not in_code
            continue
        if not in_code:
            lines.append(line)
    return lines


def _code_blocks(text: str) -> list[list[str]]:
    blocks: list[list[str]] = []
    current: list[str] | None = None
    for line in text.splitlines():
        if _FENCE.match(line.lstrip()):
            if current is None:
                current = []
            else:
                blocks.append(current)
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    found: set[str] = set()
    for line in _prose_lines(path.read_text(encoding="utf-8")):
        if match := _HEADING.match(line):
            slug = _slug(match.group(2))
            n = 1
            unique = slug
            while unique in found:  # GitHub numbers repeated headings: name, name-1, ...
                unique, n = f"{slug}-{n}", n + 1
            found.add(unique)
    return found


def _section(text: str, title: str) -> str:
    """The text of the `## title` section, up to the next heading of level 2 or above."""
    match = re.search(rf"(?ms)^## {re.escape(title)}\n(.*?)(?=^## |^# |\Z)", text)
    assert match, f"README.md has no '## {title}' section"
    return match.group(1)


def test_the_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_points_to_a_file_and_heading_that_exist(doc):
    broken = []
    for line in _prose_lines(doc.read_text(encoding="utf-8")):
        for target in _LINK.findall(line):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto: ...
                continue
            path_part, _, anchor = target.partition("#")
            path = (doc.parent / path_part).resolve() if path_part else doc
            if not path.is_relative_to(REPO) or not path.exists():
                broken.append(f"{target}: no such file")
            elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
                broken.append(f"{target}: no heading #{anchor} in {path.relative_to(REPO)}")
    assert not broken, f"{doc.relative_to(REPO)}: " + "; ".join(broken)


def test_the_guides_the_readme_lists_exist_and_every_guide_is_listed():
    guides = _section(README.read_text(encoding="utf-8"), "Guides")
    listed = {REPO / target for target in _LINK.findall(guides)}
    assert set(DOCS) <= listed, sorted(str(p.relative_to(REPO)) for p in set(DOCS) - listed)


def test_the_readme_shows_one_step_per_line():
    for block in _code_blocks(README.read_text(encoding="utf-8")):
        for line in block:
            assert "&&" not in line, f"README.md chains commands: {line}"
            assert len(line) <= 120, f"README.md has a {len(line)}-character command line: {line}"


def test_the_readme_test_command_is_the_one_ci_runs():
    """`.ci/run` says it runs the README's test command: the install and the pytest line agree."""
    blocks = _code_blocks(_section(README.read_text(encoding="utf-8"), "Run the tests"))
    assert len(blocks) == 1
    readme_steps = [line.strip() for line in blocks[0] if line.strip()]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    marker = ci.index("# The README's test command:")
    assert readme_steps[-1] == ci[marker + 1].strip() == "python -m pytest -q"

    def normalise(line: str) -> str:
        return line.removeprefix("python -m ").replace(" -q ", " ").strip()

    ci_installs = {normalise(line) for line in ci if line.startswith("python -m pip install -q -e ")}
    readme_installs = [step for step in readme_steps if step.startswith("pip install -e ")]
    assert len(readme_installs) == 1 and readme_installs[0] in ci_installs, (readme_installs, ci_installs)


def _command_paths(command: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every leaf command's path (Typer's groups carry their `commands`; Typer vendors its click)."""
    if getattr(command, "commands", None):
        return [
            path
            for name, sub in sorted(command.commands.items())
            if not sub.hidden
            for path in _command_paths(sub, (*prefix, name))
        ]
    return [prefix]


def test_every_command_appears_in_the_readme_commands_table():
    first_cells = [
        line.split("|")[1]
        for line in _section(README.read_text(encoding="utf-8"), "Commands").splitlines()
        if line.startswith("| `")
    ]
    named = [
        code.removeprefix("poutine-label ") + " "
        for cell in first_cells
        for code in re.findall(r"`([^`]+)`", cell)
    ]
    paths = _command_paths(typer.main.get_command(app))
    assert len(paths) > 10
    missing = [" ".join(path) for path in paths if not any(n.startswith(" ".join(path) + " ") for n in named)]
    assert not missing, f"commands missing from the README's table: {missing}"
