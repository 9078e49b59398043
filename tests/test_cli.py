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


def test_bench_options_may_follow_the_report_flag():
    from console.cli import build_parser

    parser, _ = build_parser()
    _, unknown = parser.parse_known_args(["bench", "hit-rate", "--report", "x.json", "trials=3"])
    assert unknown == ["trials=3"]


def test_unknown_flags_are_still_refused(capsys):
    import pytest

    with pytest.raises(SystemExit):
        main(["bench", "hit-rate", "--report", "x.json", "--bogus"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err
