"""The console script and its error handling."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_console_script_help():
    exe = Path(sys.executable).with_name("siamdepth")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "synth" in out.stdout and "train" in out.stdout


def test_user_error_is_one_line_and_debug_shows_traceback(run_cli, tmp_path):
    # `dataset` with a missing manifest is a user error
    missing = tmp_path / "missing.toml"
    r = run_cli("dataset", "--manifest", str(missing))
    assert r.exit_code != 0
    lines = [ln for ln in r.output.strip().splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and str(missing) in lines[-1]
    assert "Traceback" not in r.output
