"""The command reference of ``docs/cli.md``, written from the parser itself.

Each ``### `gripforge CMD``` section of the page (its help line, description,
usage and table of arguments) is generated from :func:`loop.cli.build_parser`,
so the page cannot drift from ``--help``; the prose between the sections is
kept as written. Run ``python -m loop.commands.reference docs/cli.md`` after
changing a command's options; a test checks that the page is current.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Iterator
from pathlib import Path

from loop.cli import build_parser

_HEADING = re.compile(r"^### `gripforge (?P<command>[a-z ]+)`$")


def commands(parser: argparse.ArgumentParser, prefix: str = "") -> Iterator[tuple[str, str, argparse.ArgumentParser]]:
    """Every leaf command as ``(name, help, parser)``, sub-commands depth first in the parser's order."""
    for action in parser._actions:  # argparse keeps its actions here; it has no public accessor
        if not isinstance(action, argparse._SubParsersAction):
            continue
        helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
        for name, sub in action.choices.items():
            full = f"{prefix}{name}"
            nested = list(commands(sub, full + " "))
            yield from nested or [(full, helps.get(name, ""), sub)]


def _usage(parser: argparse.ArgumentParser) -> str:
    wide = argparse.ArgumentParser(prog=parser.prog, add_help=False, parents=[parser],
                                   formatter_class=lambda prog: argparse.HelpFormatter(prog, width=10_000))
    return " ".join(wide.format_usage().removeprefix("usage: ").split())


def _argument(action: argparse.Action) -> str:
    if action.nargs == 0:
        return ", ".join(action.option_strings)
    metavar = action.metavar or (action.dest.upper() if action.option_strings else action.dest)
    if isinstance(metavar, tuple):
        metavar = " ".join(metavar)
    if action.nargs in ("+", "*"):
        metavar += " ..."
    return ", ".join(f"{option} {metavar}" for option in action.option_strings) or metavar


def _meaning(action: argparse.Action) -> str:
    text = (action.help or "").replace("%(default)s", str(action.default)).replace("|", "\\|")
    if action.choices is not None and not isinstance(action.choices, dict):
        text = (text + " " if text else "") + "(one of " + ", ".join(f"`{c}`" for c in action.choices) + ")"
    return text


def section(name: str, help_text: str, parser: argparse.ArgumentParser) -> list[str]:
    """The generated lines of one command's section, heading included."""
    lines = [f"### `gripforge {name}`", ""]
    if help_text:
        lines += [help_text[0].upper() + help_text[1:] + ("" if help_text.endswith(".") else "."), ""]
    if parser.description:
        lines += [" ".join(parser.description.split()), ""]
    lines += ["```", _usage(parser), "```", "", "| argument | meaning |", "|---|---|"]
    for action in parser._actions:
        if action.dest == "help" or action.help == argparse.SUPPRESS:
            continue
        lines.append(f"| `{_argument(action)}` | {_meaning(action)} |")
    return lines


def render(page: str) -> str:
    """``page`` with every command section regenerated; unknown or missing commands are an error."""
    found = {name: (help_text, sub) for name, help_text, sub in commands(build_parser())}
    lines, out, i, seen = page.splitlines(), [], 0, set()
    while i < len(lines):
        match = _HEADING.match(lines[i])
        if match is None:
            out.append(lines[i])
            i += 1
            continue
        name = match["command"]
        if name not in found:
            raise ValueError(f"docs/cli.md: section for an unknown command 'gripforge {name}'")
        seen.add(name)
        out += section(name, *found[name])
        i += 1
        while i < len(lines) and not lines[i].startswith("|"):  # the old help, description and usage
            i += 1
        while i < len(lines) and lines[i].startswith("|"):  # the old table
            i += 1
    missing = sorted(set(found) - seen)
    if missing:
        raise ValueError(f"docs/cli.md: no section for {', '.join('gripforge ' + m for m in missing)}; add a "
                         "'### `gripforge CMD`' heading where it belongs and run python -m loop.commands.reference")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Rewrite the page named on the command line in place."""
    (target,) = argv if argv is not None else sys.argv[1:]
    path = Path(target)
    path.write_text(render(path.read_text(encoding="utf-8")), encoding="utf-8")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
