"""The command line dispatches and never fakes success for what is not built."""

from __future__ import annotations

import subprocess
import sys

from console.cli import COMMANDS, main


def test_help_lists_every_subcommand(capsys):
    rc = main([])
    out = capsys.readouterr().out
    assert rc == 2
    for name in COMMANDS:
        assert name in out


def test_entry_point_runs_as_module():
    proc = subprocess.run([sys.executable, "-m", "console.cli", "--help"], capture_output=True, text=True,
                          check=False)
    assert proc.returncode == 0
    assert "needle-console" in proc.stdout
