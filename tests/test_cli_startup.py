"""`vservo --help`, every `vservo <cmd> --help` and `--version`: they work, and the light ones import no
numerical library (the command table is lazy, command modules import their work in `run`)."""
import json
import subprocess
import sys

import pytest

from vservo import cli
from vservo.cli import COMMANDS, main

#: What a parser must not need; numpy too for the commands whose modules were made light.
HEAVY = ("cv2", "pybullet", "numba", "scipy", "can", "matplotlib")
LIGHT_COMMANDS = ("features", "reach", "evaluate", "train", "bench", "urdf")


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_command_help_exits_0(capsys, command):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: vservo {command}") and "--help" in out


def test_reach_help_shows_its_point_defaults(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["reach", "--help"])
    assert exit_.value.code == 0 and "0.3,-0.15,0.1" in capsys.readouterr().out


def test_help_formatter_takes_an_array_default():
    import argparse

    import numpy as np

    from vservo.cli_types import HelpFormatter
    parser = argparse.ArgumentParser(prog="x", formatter_class=HelpFormatter)
    parser.add_argument("--point", default=np.array([0.25, -1.0, 2.0]), help="a point")
    assert "(default: 0.25,-1,2)" in " ".join(parser.format_help().split())


def test_top_level_help_and_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0 and "eye-in-hand" in out.lower() and "exit status" in out
    for command in COMMANDS:
        assert command in out
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out.startswith("vservo ")


def _modules_after(argv) -> set:
    """The modules loaded by `main(argv)` in a fresh interpreter."""
    code = (f"import json, sys\nfrom vservo.cli import main\ntry:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
            "sys.stdout.flush()\nsys.stderr.write(json.dumps(sorted(sys.modules)))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    return set(json.loads(run.stderr.splitlines()[-1]))


@pytest.mark.parametrize("argv", [["--help"], ["servo", "--help"],
                                  ["reach", "--goal", "1,2"]], ids=["top", "servo", "usage-error"])
def test_help_and_usage_errors_import_no_numerical_library(argv):
    loaded = _modules_after(argv)
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))


def test_top_level_help_imports_no_numpy():
    assert "numpy" not in _modules_after(["--help"])


@pytest.mark.parametrize("argv", [[c, "--help"] for c in LIGHT_COMMANDS] + [["reach", "--goal", "1,2"]],
                         ids=[*LIGHT_COMMANDS, "reach-usage-error"])
def test_light_command_help_imports_not_even_numpy(argv):
    loaded = _modules_after(argv)
    assert not loaded & {"numpy", "tqdm", *HEAVY}, sorted(loaded & {"numpy", "tqdm", *HEAVY})


def test_the_parsers_copies_agree_with_their_sources():
    from rigmodel import load_arm
    from vservo.cli_types import RESOLVER_NAMES
    from vservo.commands import evaluate, train
    from vservo.resolution import critic, postures, resolver, snac
    assert RESOLVER_NAMES == tuple(resolver.RESOLVERS)
    assert evaluate.FAMILIES == postures.FAMILIES
    assert train.TRAINING_FAMILIES == postures.TRAINING_FAMILIES
    assert train.POSTURE_ZONES == critic.POSTURE_ZONES == critic.premise_zones(load_arm("powercube"))
    assert (train.MAX_POINTS, train.MAX_STEPS, train.MAX_RADIUS) == (snac.MAX_POINTS, snac.MAX_STEPS, snac.MAX_RADIUS)


def test_the_command_table_help_is_the_registered_help():
    commands = cli.build_parser()._subparsers._group_actions[0]
    for name, (_, text) in COMMANDS.items():
        commands.load(name)
        assert [a.help for a in commands._choices_actions if a.dest == name][-1] == text
