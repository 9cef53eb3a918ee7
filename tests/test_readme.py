"""The README speaks of the project as it is: every command it shows exists (its `siamdepth` subcommand and
flags, its `make` target), every relative link leads somewhere, and neither it nor a file under ``docs/`` uses the word ``WORD`` (they
describe the project as it is; its history is git's and ``docs/experiments.md``'s)."""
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
WORD = "sess" + "ion"  # in two parts, so that a grep for the word over the tests finds none here
DOCS = sorted(p for p in (ROOT / "docs").rglob("*") if p.is_file())


def _inline_code(text: str) -> list[str]:
    """The inline code spans of markdown ``text`` (outside fenced blocks; a span may cross a line break)."""
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    return [c.replace("\n", " ") for c in re.findall(r"`([^`]+)`", prose)]


def _commands(prefix: str) -> list[str]:
    """Commands starting with ``prefix`` in code blocks and inline code of the README."""
    text = README.replace("\\\n", " ")
    found = []
    for block in re.findall(r"```(?:\w*)\n(.*?)```", text, flags=re.S):
        found += [ln.split("#")[0].strip() for ln in block.splitlines()]
    found += _inline_code(text)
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
    eager = False  # --version / --help: the group answers and exits, no subcommand needed
    while words and words[0] in group_flags:  # --debug, --cache-dir DIR before the subcommand
        eager |= words[0] in ("--version", "--help")
        words = words[2:] if words[0] == "--cache-dir" else words[1:]
    if eager and not words:
        return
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


@pytest.mark.parametrize("path", [ROOT / "README.md", *DOCS], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_history_word(path):
    hits = [ln for ln in path.read_text().splitlines() if re.search(rf"\b{WORD}\b", ln, flags=re.I)]
    assert not hits, f"{path.name} says {WORD!r}: {hits}"


def test_docs_hold_the_experiments_table():
    assert ROOT / "docs" / "experiments.md" in DOCS


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


LINKS = sorted(set(re.findall(r"\]\(([^)\s]+)\)", README)))


def test_readme_links_experiments():
    assert "docs/experiments.md" in LINKS


@pytest.mark.parametrize("link", [ln for ln in LINKS if not re.match(r"[a-z]+://|mailto:", ln)])
def test_relative_link_exists(link):
    target, _, anchor = link.partition("#")
    path = (ROOT / target) if target else ROOT / "README.md"
    assert path.exists(), f"README links to {link}, which does not exist"
    if anchor and path.suffix == ".md":
        headings = re.findall(r"^#+ (.+)$", path.read_text(), flags=re.M)
        assert anchor in {_slug(h) for h in headings}, f"README links to {link}: no such heading"


PATHS = sorted({m.rstrip("/.") for c in _inline_code(README)
                for m in re.findall(r"(?<![\w<])(?:pipeline|models|data_manifests|docs|tests)/[\w./-]*", c)})


def test_readme_names_code_paths():
    assert "pipeline/io/cache.py" in PATHS and "models/scoring.py" in PATHS


@pytest.mark.parametrize("path", PATHS)
def test_code_path_exists(path):
    assert (ROOT / path).exists(), f"README names {path}, which does not exist"


def test_readme_is_a_page_not_a_notebook():
    """A product page a new user reads in minutes: at most 300 lines."""
    assert len(README.splitlines()) <= 300
