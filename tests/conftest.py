"""Shared test fixtures. Tests never touch ./cache: each gets its own cache root."""
from __future__ import annotations

import pytest
from click.testing import CliRunner

from pipeline.cli import cli, main
from pipeline.io import cache


@pytest.fixture(autouse=True)
def isolated_cache(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv(cache.ENV_CACHE, str(root))
    return root


class Result:
    def __init__(self, exit_code: int, stdout: str, stderr: str = ""):
        self.exit_code, self.stdout, self.stderr = exit_code, stdout, stderr
        self.output = stdout + stderr


@pytest.fixture
def run_cli(capsys):
    """Run ``siamdepth ARGS`` through the real entry point (error handling included)."""

    def _run(*args: str) -> Result:
        code = 0
        try:
            main(list(args))
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
        out = capsys.readouterr()
        return Result(code, out.out, out.err)

    return _run


@pytest.fixture
def runner():
    return CliRunner()


__all__ = ["cli"]
