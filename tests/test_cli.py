"""The command line itself: its help, its version, its exit statuses."""

from __future__ import annotations

import argparse
import re

import pytest

from hybriddepth import __version__, cli
from hybriddepth.cli import build_parser, main


def _commands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


@pytest.mark.parametrize("name", sorted(_commands()))
def test_every_command_describes_itself_and_every_option(name: str) -> None:
    command = _commands()[name]
    assert command.description and command.description.endswith("."), name
    text = command.format_help()
    for action in command._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        what = action.option_strings or [action.dest]
        assert action.help and len(action.help) > 10, f"{name} {what}: no help text"
        if action.option_strings and not action.required:
            if action.default is not None and action.default is not False:
                # the default is in the help, wherever argparse wraps the line
                flat = " ".join(text.split())
                pattern = rf"{re.escape(what[-1])}\b.*?default: {re.escape(str(action.default))}"
                assert re.search(pattern, flat), f"{name} {what}: default not shown"


def test_version_names_the_package_and_its_revision(capsys) -> None:
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    line = capsys.readouterr().out.strip()
    version = re.escape(__version__)
    assert re.fullmatch(
        rf"hybrid-depth {version}( \(code revision [0-9a-f]{{40}}(\+dirty)?\))?", line
    )


def test_ctrl_c_exits_130_with_a_line_not_a_traceback(monkeypatch, capsys) -> None:
    def interrupted(args) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_cmd_synth", interrupted)
    assert main(["synth", "--out", "nowhere"]) == 130
    assert capsys.readouterr().err == "hybrid-depth synth: interrupted\n"
