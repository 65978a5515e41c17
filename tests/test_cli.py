"""The command line as a user types it: global options before or after the command."""

import subprocess
import sys

import pytest


def margsuit(*words: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "margsuit", *words], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("words", [("-v", "export", "missing.mcap"), ("export", "missing.mcap", "-v"), ("export", "-v", "missing.mcap")])
def test_a_global_option_goes_before_or_after_the_command(tmp_path, words):
    result = margsuit(*words, "--format", "bvh", "-o", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "unrecognized arguments" not in result.stderr
    assert "recording missing.mcap does not exist" in result.stderr


@pytest.mark.parametrize("words", [["-v", "repair", "x.mcap"], ["repair", "x.mcap", "-v"], ["repair", "-v", "x.mcap"]])
def test_verbose_anywhere_turns_on_debug_logging(monkeypatch, words):
    from margsuit.server import cli

    monkeypatch.setattr(sys, "argv", ["margsuit", *words])
    args = cli.build_parser().parse_args(words)
    assert args.verbose is True and args.command == "repair" and args.file == "x.mcap"
    monkeypatch.setattr(sys, "argv", ["margsuit", "repair", "x.mcap"])
    assert cli.build_parser().parse_args(["repair", "x.mcap"]).verbose is False


def test_an_unknown_command_is_one_line_and_exit_2():
    result = margsuit("fly")
    assert result.returncode == 2
    assert "invalid choice: 'fly'" in result.stderr
