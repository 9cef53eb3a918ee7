"""What a new user meets (issue 17): messages that say where the command looked and what is really wrong."""
from __future__ import annotations

from pathlib import Path

from pipeline.io import cache


def only_line(r) -> str:
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    return lines[0]


def test_no_model_or_dataset_names_the_absolute_cache_root(run_cli, tmp_path, monkeypatch):
    """From a scratch folder with the default (relative) cache: the line names the absolute root it looked in
    and the two ways to point elsewhere."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(cache.ENV_CACHE)
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"")
    root = (tmp_path / "cache").resolve()
    r = run_cli("train")
    line = only_line(r)
    assert r.exit_code == 1 and line.startswith(f"error: {root / 'dataset'}: no dataset found in the cache root "
                                                f"{root} ("), line
    assert "--cache-dir" in line and "$SIAMDEPTH_CACHE" in line and "--dataset DIR" in line
    from pipeline.stages import infer

    monkeypatch.setattr(infer, "check_input", lambda inp: None)  # an empty file stands in for the video
    r = run_cli("infer", str(clip), "--rectified")
    line = only_line(r)
    assert r.exit_code == 1 and f"no trained model found (no latest-siamese.json or latest-basic.json pointer in " \
        f"the cache root {root}: " in line, line
    assert "--cache-dir" in line and "$SIAMDEPTH_CACHE" in line and "--checkpoint FILE" in line
    # --cache-dir: that root is the one named
    other = tmp_path / "elsewhere"
    r = run_cli("--cache-dir", str(other), "infer", str(clip), "--rectified")
    assert r.exit_code == 1 and f"cache root {other.resolve()}:" in only_line(r)


def test_a_typo_in_the_video_path_names_the_missing_file_first(run_cli, tmp_path, monkeypatch):
    """`make infer VIDEO=case01.mp4` passes the default manifest too: the missing FILE is the news, the
    manifest only the second possibility."""
    m = tmp_path / "m.toml"
    (tmp_path / "a.mkv").write_bytes(b"")
    m.write_text('[[recording]]\nid = "synth08"\nlayout = "side-by-side"\nvideo = "a.mkv"\nrectified = true\n')
    r = run_cli("infer", "case01.mp4", "--manifest", str(m))
    assert r.exit_code == 1
    assert only_line(r) == f"error: case01.mp4: no such file (nor a recording id of the manifest {m}: synth08)"
    # without --manifest the default manifest is the second possibility (when there is one)
    monkeypatch.chdir(tmp_path)
    r = run_cli("infer", "case01.mp4", "--rectified")
    assert r.exit_code == 1 and only_line(r) == f"error: {Path('case01.mp4')}: file not found"
