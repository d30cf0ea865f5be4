"""The command runner shared by `villax` and the query sub-CLIs: errors become one line, not a traceback."""
from __future__ import annotations

import subprocess
import sys


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120)


def test_usage_error_is_a_message_and_exit_2():
    out = _run("pipeline.cli", "--no-such-option")
    assert out.returncode == 2 and "No such option: --no-such-option" in out.stderr
    assert "Traceback" not in out.stderr and "╭" not in out.stderr


def test_bad_input_is_one_error_line_and_exit_1(tmp_path):
    out = _run("pipeline.query.cli", "--root", str(tmp_path / "missing"), "select 1")
    assert out.returncode == 1 and out.stderr.strip() == f"error: --root {tmp_path / 'missing'}: no such folder"
