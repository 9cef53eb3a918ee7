"""The code's shape: entry points take a config object, not long argument lists; the import layers hold; an
import inside a function says why it is there."""
from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAX_PARAMS = 10


def _is_click_command(node: ast.FunctionDef) -> bool:
    """A click command or an option wrapper: its options are its parameters (it builds the config)."""
    return any(any(w in ast.unparse(d) for w in ("click", "cli.", "option")) for d in node.decorator_list)


def wide_functions(root: Path = ROOT / "pipeline") -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) or _is_click_command(node):
                continue
            a = node.args
            n = len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + bool(a.vararg) + bool(a.kwarg)
            n -= bool(a.args) and a.args[0].arg in ("self", "cls")
            if n > MAX_PARAMS:
                out.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({n} parameters)")
    return out


def test_no_function_in_pipeline_takes_more_than_ten_parameters():
    assert wide_functions() == []


def test_the_check_sees_a_wide_function_and_leaves_methods_self_and_click_commands(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text("import click\n"
                              "def wide(a, b, c, d, e, f, g, h, i, j, *, k):\n    pass\n"
                              "class C:\n    def ok(self, a, b, c, d, e, f, g, h, i, j):\n        pass\n"
                              "@click.command()\ndef cmd(a, b, c, d, e, f, g, h, i, j, k, l):\n    pass\n")
    assert wide_functions(pkg) == ["pkg/m.py:2 wide (11 parameters)"]


def unexplained_lazy_imports(roots: tuple[Path, ...] = (ROOT / "pipeline", ROOT / "models")) -> list[str]:
    """Imports inside a function with no ``# lazy: <reason>`` comment line above them in that function."""
    out = []
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            lines = path.read_text().split("\n")
            for fn in ast.walk(ast.parse("\n".join(lines))):
                if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    continue
                for n in ast.walk(fn):
                    if not isinstance(n, (ast.Import, ast.ImportFrom)):
                        continue
                    if not any(ln.strip().startswith("# lazy:") for ln in lines[fn.lineno:n.lineno - 1]):
                        out.append(f"{path.relative_to(root.parent)}:{n.lineno} in {fn.name}")
    return out


def test_every_import_inside_a_function_states_its_cost_reason(tmp_path):
    assert unexplained_lazy_imports() == []
    (tmp_path / "m.py").write_text("def f():\n    import json\n\n"
                                   "def g():\n    # lazy: a reason\n    import json\n    import os\n")
    assert unexplained_lazy_imports((tmp_path,)) == [f"{tmp_path.name}/m.py:2 in f"]


def _lint_imports(*args: str):
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return subprocess.run([exe, *args], cwd=ROOT, capture_output=True, text=True, check=False)


def test_the_import_layers_hold():
    """pyproject.toml's import-linter contracts: models knows nothing of pipeline, pipeline.io imports no
    stage, no stage imports the command line, the engine / bulk table / input choice / proxy labels import no
    stage (so the stages import them at the top, without a loop)."""
    r = _lint_imports()
    assert r.returncode == 0 and "4 kept, 0 broken" in r.stdout, r.stdout + r.stderr


def test_the_import_linter_sees_a_broken_layer(tmp_path):
    cfg = tmp_path / "contracts.toml"
    cfg.write_text('[tool.importlinter]\nroot_packages = ["pipeline"]\n\n[[tool.importlinter.contracts]]\n'
                   'name = "no stage reads the cache"\ntype = "forbidden"\nsource_modules = ["pipeline.stages"]\n'
                   'forbidden_modules = ["pipeline.io.cache"]\n')
    r = _lint_imports("--config", str(cfg))
    assert r.returncode != 0 and "BROKEN" in r.stdout, r.stdout + r.stderr


def test_each_stage_entry_point_takes_one_frozen_config_and_the_cache():
    """``run(cfg, store)`` of the dataset, train, infer, eval and adapt stages: the first parameter a frozen
    dataclass (bad options fail when it is built), the second the ``Cache``; a config is immutable."""
    import dataclasses
    import inspect

    from pipeline.config import TrainConfig
    from pipeline.stages import adapt_bulk, evaluate, infer, sample, train

    entries = {sample.run: sample.DatasetConfig, train.run: TrainConfig, infer.run: infer.InferConfig,
               evaluate.run: evaluate.EvalConfig, adapt_bulk.run: adapt_bulk.AdaptJob}
    for fn, cfg in entries.items():
        first, second = list(inspect.signature(fn).parameters.values())[:2]
        assert (first.annotation, second.name, second.annotation) == (cfg.__name__, "store", "cache.Cache"), fn
        assert dataclasses.is_dataclass(cfg) and cfg.__dataclass_params__.frozen, cfg
    with pytest.raises(dataclasses.FrozenInstanceError):
        sample.DatasetConfig().pairs = 1
