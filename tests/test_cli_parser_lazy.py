"""The CLI parser builds only the subcommand being run (studies/cli.py _parser): the other subcommands' study
modules are not imported by `kinecal calibrate`, and each subcommand built alone is the one the full parser has."""
import subprocess
import sys

import pytest

from kinecal.studies.cli import _command_of, _parser


def _sub(parser, name):
    return next(a for a in parser._actions if a.dest == "cmd").choices[name]


@pytest.mark.parametrize("name", _parser().commands)
def test_each_subcommand_built_alone_is_the_full_parsers(name):
    assert _sub(_parser(name), name).format_help() == _sub(_parser(), name).format_help()
    # and the top-level listing is the same whichever subcommand is built
    assert _parser(name).format_help() == _parser().format_help()


def test_a_calibrate_run_does_not_import_the_other_commands_study_modules():
    others = ["check", "compensation_maps", "pose_design", "hand_eye_job", "executor"]
    code = ("import sys; from kinecal.studies.cli import _parser; "
            "_parser('calibrate').parse_args(['calibrate', '--poses', '20']); "
            f"print([m for m in {others!r} if 'kinecal.studies.' + m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_command_is_the_first_word_and_options_name_none():
    assert _command_of(["calibrate", "--cv", "5"]) == "calibrate"
    assert _command_of(["--version"]) is None and _command_of([]) is None and _command_of(None) is None


def test_version_is_printed_on_stdout_when_asked():
    r = subprocess.run([sys.executable, "-m", "kinecal.studies.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("kinecal ") and r.stderr == ""


def test_version_help_line_is_argparses():
    """The lazy --version action's help reads as argparse's own version action's."""
    import argparse

    reference = argparse.ArgumentParser()
    reference.add_argument("--version", action="version", version="x")
    ours = {a.dest: a for a in _parser(None)._actions}
    assert ours["help"].help == reference._actions[0].help
    assert [a.help for a in _parser(None)._actions if "--version" in a.option_strings] == [reference._actions[1].help]
