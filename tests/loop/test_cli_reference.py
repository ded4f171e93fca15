"""docs/cli.md is the parser's own reference: every command has a section, and each section is current."""

from __future__ import annotations

from pathlib import Path

import pytest

from loop.cli import build_parser
from loop.commands.reference import commands, render

PAGE = Path(__file__).resolve().parents[2] / "docs" / "cli.md"


def test_the_committed_page_is_what_the_parser_writes() -> None:
    text = PAGE.read_text(encoding="utf-8")
    assert render(text) == text, "docs/cli.md is stale: run python -m loop.commands.reference docs/cli.md"


def test_every_option_of_every_command_is_in_the_page() -> None:
    text = PAGE.read_text(encoding="utf-8")
    names = [name for name, _, _ in commands(build_parser())]
    assert {"analyze", "optimize", "export", "lab import", "campaign report", "surrogate predict"} <= set(names)
    for name, _, parser in commands(build_parser()):
        section = text.split(f"### `gripforge {name}`", 1)[1].split("\n### ", 1)[0]
        for option in (o for action in parser._actions for o in action.option_strings if o not in ("-h", "--help")):
            assert f"`{option}" in section or f", {option}" in section, (name, option)


def test_a_new_option_makes_the_page_stale(monkeypatch: pytest.MonkeyPatch) -> None:
    import loop.cli as cli

    def with_extra_option():
        parser = build_parser()
        sub = next(a for a in parser._actions if isinstance(a.choices, dict))
        sub.choices["analyze"].add_argument("--brand-new", help="an option nobody documented")
        return parser

    monkeypatch.setattr("loop.commands.reference.build_parser", with_extra_option)
    text = PAGE.read_text(encoding="utf-8")
    assert "--brand-new" in render(text) and render(text) != text
    assert cli.build_parser is build_parser  # the real parser is untouched


def test_a_section_for_an_unknown_command_is_an_error() -> None:
    with pytest.raises(ValueError, match="unknown command 'gripforge nonsense'"):
        render("### `gripforge nonsense`\n\nx\n")
