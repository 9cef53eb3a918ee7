"""Every command the README shows exists: its `siamdepth` subcommand and flags, its `make` target."""
from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

import click
import pytest

from pipeline.cli import cli

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _commands(prefix: str) -> list[str]:
    """Commands starting with ``prefix`` in code blocks and inline code of the README."""
    text = README.replace("\\\n", " ")
    found = []
    for block in re.findall(r"```(?:\w*)\n(.*?)```", text, flags=re.S):
        found += [ln.split("#")[0].strip() for ln in block.splitlines()]
    found += re.findall(r"`([^`\n]+)`", text)
    out = []
    for c in found:
        i = c.find(prefix)
        if i >= 0:
            out.append(c[i:].strip())
    return sorted(set(out))


def _resolve(words: list[str]) -> tuple[click.Command, list[str]]:
    cmd: click.Command = cli
    rest = list(words)
    while isinstance(cmd, click.Group) and rest and rest[0] in cmd.commands:
        cmd = cmd.commands[rest.pop(0)]
    return cmd, rest


def _flags(cmd: click.Command) -> set[str]:
    return {o for p in cmd.params for o in getattr(p, "opts", []) + getattr(p, "secondary_opts", [])} | {"--help"}


SD = _commands("siamdepth ")


def test_readme_shows_siamdepth_commands():
    assert len(SD) >= 8


@pytest.mark.parametrize("line", SD)
def test_siamdepth_command_and_flags_exist(line):
    words = shlex.split(re.sub(r"[\[\]()|]", " ", line))[1:]
    words = [w for w in words if w != "..."]
    group_flags = _flags(cli)
    while words and words[0] in group_flags:  # --debug, --cache-dir DIR before the subcommand
        words = words[2:] if words[0] == "--cache-dir" else words[1:]
    cmd, rest = _resolve(words)
    assert cmd is not cli, f"no subcommand in README line: {line}"
    for w in rest:
        if w.startswith("--"):
            assert w.split("=")[0] in _flags(cmd), f"README line '{line}': {cmd.name} has no option {w}"


MAKE = _commands("make ")


@pytest.mark.parametrize("line", MAKE)
def test_make_targets_exist(line):
    words = shlex.split(line)
    targets = [w for w in words[1:] if "=" not in w and not w.startswith("-")]
    for t in targets:
        r = subprocess.run(["make", "-n", "-C", str(ROOT), t, "VIDEO=x.mp4"], capture_output=True, text=True)
        assert "No rule to make target" not in r.stderr, f"README line '{line}': no make target {t}"
