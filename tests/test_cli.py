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


_WITHOUT_TORCH = """
import sys
from hybriddepth.cli import main

out = sys.argv[1]
assert main(["synth", "--preset", "tiny", "--out", out + "/world", "--drives", "3", "--frames", "3", "--stereo"]) == 0
assert main(["synth-nuscenes", "--preset", "tiny", "--out", out + "/nuscenes"]) == 0
kitti = out + "/world/kitti"
split = out + "/world/splits/synthetic/test_files.txt"
assert main(["export-gt", "--data-path", kitti, "--split-file", split, "--out", out + "/gt.npz"]) == 0
print(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "torchvision", "lightning")))
"""


def test_the_data_commands_start_without_importing_torch(tmp_path) -> None:
    """``synth``, ``synth-nuscenes`` and ``export-gt`` need numpy and PIL only: torch and
    torchvision took about 3 s of their start-up (of 4-6 s) when they were imported."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _WITHOUT_TORCH, str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"
    assert (tmp_path / "gt.npz").is_file() and (tmp_path / "nuscenes").is_dir()
