"""The machine and library versions recorded in every cache entry's manifest (pipeline/io/environment.py)."""
from __future__ import annotations

import cv2
import numpy as np
import skimage
import torch

from pipeline.io import cache, environment

CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 sha_ni

processor\t: 1
model name\t: Something Else
flags\t\t: fpu amx_tile amx_bf16
"""


def test_parse_cpuinfo_takes_the_first_processor_and_the_known_flags():
    assert environment.parse_cpuinfo(CPUINFO) == ("AMD EPYC 9R14", ["avx2", "avx512f", "avx512_bf16"])
    assert environment.parse_cpuinfo("") == (None, [])
    assert environment.parse_cpuinfo("model name\t:\nflags\t: amx_bf16 amx_tile avx2\n") == (
        None, ["avx2", "amx_tile", "amx_bf16"])  # CPU_FLAGS order, an empty model is unknown


def test_cpu_label_names_the_bf16_kind(monkeypatch):
    for flags, label in ((["avx2"], "X"), (["avx2", "avx512_bf16"], "X, AVX512-BF16"),
                         (["avx512_bf16", "amx_tile", "amx_bf16"], "X, AMX")):
        monkeypatch.setattr(environment, "cpu", lambda flags=flags: {"model": "X", "flags": flags, "cores": 2})
        assert environment.cpu_label() == label


def test_package_versions_are_the_imported_libraries():
    v = environment.package_versions()
    assert v["numpy"] == np.__version__ and v["torch"] == torch.__version__
    assert v["scikit-image"] == skimage.__version__
    assert v["opencv-python-headless"].startswith(cv2.__version__)  # the wheel adds a build number
    assert environment.package_versions(("no-such-distribution-xyz",)) == {"no-such-distribution-xyz": None}


def test_every_manifest_records_the_environment_outside_the_key(monkeypatch):
    stage = cache.Stage("toy", 1, {"n": 1}, {}, ("out.txt",), cache=cache.Cache.resolve())

    def work(folder, manifest):
        (folder / "out.txt").write_text("1")

    r = cache.run_stage(stage, work)
    env = cache.read_manifest(r.folder)["environment"]
    assert env == environment.environment()
    assert env["packages"]["torch"] == torch.__version__ and env["cpu"]["cores"] >= 1
    other = {**env, "cpu": {"model": "another CPU", "flags": [], "cores": 1}}
    monkeypatch.setattr(cache, "environment", lambda: other)
    again = cache.run_stage(stage, work)  # another machine: the same key, the entry reused as it is
    assert again.reused and again.folder == r.folder and again.manifest["environment"] == env
    rebuilt = cache.run_stage(cache.Stage("toy", 1, {"n": 2}, {}, ("out.txt",), cache=cache.Cache.resolve()), work)
    assert rebuilt.manifest["environment"] == other


def test_environment_is_a_copy_and_never_raises(monkeypatch):
    a = environment.environment()
    a["cpu"]["model"] = "changed"
    assert environment.environment()["cpu"]["model"] != "changed"

    def broken():
        raise RuntimeError("no platform")

    environment._environment.cache_clear()
    monkeypatch.setattr(environment, "cpu", broken)
    try:
        assert environment.environment() == {"error": "RuntimeError: no platform"}
    finally:
        environment._environment.cache_clear()
    monkeypatch.setattr(environment.metadata, "version", lambda name: (_ for _ in ()).throw(KeyError(name)))
    assert environment.package_versions(("numpy",)) == {"numpy": None}
