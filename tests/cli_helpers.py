"""Shared test helper: run the console entry point in-process and collect what it printed."""
import pytest

from m3ed_eval.cli import main


def cli(argv, capsys):
    """Run `apgame-eval -q ARGV` in this process; (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exit_info:
        main(["-q", *argv])
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err
