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
assert main(["export-gt", "--data-path", kitti, "--split-file", split, "--out-file", out + "/gt.npz"]) == 0
assert main(["presets"]) == 0
assert main(["train", "--config", "monovifi_r18", "--print-config", "optim.lr=3e-5"]) == 0
for bad in (
    ["evaluate", "--checkpoint", "r", "--data-path", "d", "--split-file", "s", "--gt", "g",
     "--protocol", "median"],
    ["predict", "--checkpoint", "r", "--out", "o", "--save", "npy,jpeg", "x.png"],
    ["import-weights", "--format", "caffe", "x", "--out", "o"],
):
    assert main(bad) == 2, bad
print(sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "torchvision", "lightning")))
"""


def test_the_data_commands_start_without_importing_torch(tmp_path) -> None:
    """``synth``, ``synth-nuscenes`` and ``export-gt`` need numpy and PIL only, ``presets`` and
    ``--print-config`` the configs alone: none imports torch (about 3 s of start-up)."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _WITHOUT_TORCH, str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"
    assert (tmp_path / "gt.npz").is_file() and (tmp_path / "nuscenes").is_dir()


def test_presets_lists_each_commands_presets_with_their_summary(capsys) -> None:
    from hybriddepth.config import list_presets, preset_stage
    from hybriddepth.reference import preset_summary

    assert main(["presets"]) == 0
    out = capsys.readouterr().out
    for name in list_presets():
        (line,) = [line for line in out.splitlines() if line.split()[:1] == [name]]
        assert line.split(None, 1)[1] == preset_summary(name)
    assert main(["presets", "train-vfi"]) == 0
    only = capsys.readouterr().out.splitlines()
    assert only[0] == "hybrid-depth train-vfi --config PRESET:"
    assert {line.split()[0] for line in only[1:]} == {
        n for n in list_presets() if preset_stage(n) == "vfi"
    }


def test_presets_refuses_an_unknown_command(capsys) -> None:
    assert main(["presets", "evaluate"]) == 2
    assert "invalid choice: 'evaluate'" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("command", "preset", "override", "key"),
    [
        ("train", "monovifi_r18", "optim.lr=3e-5", ("optim", "lr")),
        ("coarse", "coarse_tiny", "loss.margin=0.25", ("loss", "margin")),
        ("train-vfi", "vfi_tiny", "data.batch_size=3", ("data", "batch_size")),
        ("bev-train", "bevdet_r50_tiny", "ema.decay=0.5", ("ema", "decay")),
    ],
)
def test_print_config_shows_the_merged_config_and_runs_nothing(
    command, preset, override, key, tmp_path, monkeypatch, capsys
) -> None:
    import yaml

    from hybriddepth.config import config_to_dict, load_config
    from hybriddepth.reference import COMMANDS

    monkeypatch.chdir(tmp_path)
    run_dir = f"run_dir={tmp_path / 'run'}"
    assert main([command, "--config", preset, "--print-config", override, run_dir]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    kind = {c: k for c, k in COMMANDS.values()}[command]
    assert printed == config_to_dict(load_config(preset, [override, run_dir], kind))
    assert str(printed[key[0]][key[1]]) == override.split("=")[1].replace("3e-5", "3e-05")
    assert list(tmp_path.iterdir()) == []  # no run directory, nothing written


def test_python_dash_m_runs_the_command() -> None:
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "hybriddepth", "--version"], capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip
    assert done.returncode == 0 and done.stdout.startswith(f"hybrid-depth {__version__}")


# Option names for the data root that the convention replaces by --data-path (which may keep one
# as an alias beside it).
_OTHER_ROOT_NAMES = {"--dataroot", "--root", "--data-root", "--data", "--data-dir"}


def _actions():
    for name, command in sorted(_commands().items()):
        for action in command._actions:
            if not isinstance(action, argparse._HelpAction):
                yield name, action


def test_every_command_follows_the_option_conventions() -> None:
    top = {o for a in build_parser()._actions for o in a.option_strings} - {"-h", "--help"}
    for name, action in _actions():
        options = set(action.option_strings)
        where = f"{name} {sorted(options)}"
        assert not options & top, f"{where}: shadows the global {sorted(options & top)}"
        if "--out" in options:
            assert "folder" in action.help, f"{where}: --out is a folder (a file is --out-file)"
        if "--out-file" in options:
            assert "file" in action.help, where
        if options & _OTHER_ROOT_NAMES:
            assert "--data-path" in options, f"{where}: the data root is --data-path"
        if re.search(r"[\w-]+ (\([^)]*\) )?\| [\w-]+", action.help or ""):
            assert action.choices is not None, f"{where}: a fixed set of values is a choice"


def test_the_fixed_sets_are_the_librarys_own() -> None:
    from hybriddepth.data.synthetic import nuscenes, world
    from hybriddepth.eval.evaluate import EVAL_MODES
    from hybriddepth.eval.protocol import PROTOCOLS

    written_here = {k: v for k, v in cli.CHOICES.items() if k not in ("save", "format", "tower")}
    assert written_here == {
        "world": tuple(world.PRESETS),
        "nuscenes_world": tuple(nuscenes.PRESETS),
        "protocol": tuple(PROTOCOLS),
        "mode": tuple(EVAL_MODES),
    }


def test_help_lists_every_command_once_under_its_group(capsys) -> None:
    assert set(cli.GROUPS) == set(_commands())
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "Monodepth2, ManyDepth and Mono-ViFI" in " ".join(out.split())
    listed, group = {}, None
    for line in out.split("commands:\n", 1)[1].splitlines():
        if line.startswith("    "):
            listed.setdefault(line.split()[0], []).append(group)
        elif line.startswith("  "):
            group = line.strip()
    assert listed == {name: [g] for name, g in cli.GROUPS.items()}
