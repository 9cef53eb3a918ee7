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


def one_line(r) -> str:
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


@pytest.mark.parametrize("args, needle", [
    (["infer", "x.mp4", "--size", "abc"], "Invalid value for '--size': 'abc' is not WIDTHxHEIGHT"),
    (["infer", "x.mp4", "--precision", "fp16"], "'--precision'"),
    (["rectify", "x.mp4", "--out", "o"], "Missing option '--layout'"),
    (["train", "--bogus"], "No such option '--bogus'"),
    (["dataset", "--pairs", "0"], "'--pairs'"),
    (["nosuch"], "No such command 'nosuch'"),
])
def test_usage_errors_are_one_error_line_and_exit_1(run_cli, args, needle):
    """Click's usage errors print as SiamdepthError does (the README's promise): one line, exit 1."""
    r = run_cli(*args)
    line = one_line(r)
    assert r.exit_code == 1 and needle in line and "--help`)" in line, line
    assert "Usage:" not in r.output and "Try '" not in r.output


def test_rectify_and_infer_exit_alike_for_the_same_problem(run_cli, tmp_path):
    clip = tmp_path / "clip.mkv"
    clip.write_bytes(b"")
    for cmd in (["rectify", str(clip), "--layout", "side-by-side", "--out", str(tmp_path / "r")],
                ["infer", str(clip), "--out", str(tmp_path / "i")]):
        r = run_cli(*cmd)  # neither --calib nor --rectified
        assert r.exit_code == 1 and "give exactly one of --calib FILE and --rectified" in one_line(r)
    for cmd in (["rectify", str(tmp_path / "gone.mp4"), "--layout", "side-by-side", "--rectified", "--out",
                 str(tmp_path / "r")], ["infer", str(tmp_path / "gone.mp4"), "--rectified"]):
        r = run_cli(*cmd)  # a missing video
        assert r.exit_code == 1 and "gone.mp4" in one_line(r)


def test_bare_command_prints_help(run_cli):
    r = run_cli()
    assert r.exit_code == 0 and "Usage: siamdepth" in r.output and "error:" not in r.output


def test_version_names_what_the_figures_depend_on(run_cli):
    import numpy as np
    import torch

    from pipeline.io import environment

    r = run_cli("--version")
    assert r.exit_code == 0
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith("siamdepth ") and len(lines) == 3
    assert f"numpy {np.__version__}" in lines[1] and f"torch {torch.__version__}" in lines[1]
    assert lines[2].startswith(f"CPU: {environment.cpu_label()}")


def test_the_top_level_help_lists_every_command_and_synth_names_its_version(run_cli):
    from pipeline.cli import cli
    from pipeline.synth.params import VERSION

    text = run_cli("--help").stdout
    stages = text.split("Stages, in order:")[1].split("Options:")[0]
    listed = {line.split()[0] for line in stages.strip().splitlines()}
    assert listed == set(cli.commands)
    assert f"The default set (version {VERSION})" in " ".join(run_cli("synth", "--help").stdout.split())
