"""Recording manifests: parsing, validation errors naming file, entry and key."""
from __future__ import annotations

import pytest

from pipeline.errors import SiamdepthError
from pipeline.io.manifest import dump_manifest, load_manifest


def write(tmp_path, text):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p


GOOD = """
[[recording]]
id = "a"
layout = "side-by-side"
video = "a.mp4"
calibration = "calib.yaml"
split = "train"
frame_range = [10, 20]

[[recording]]
id = "b"
layout = "frames"
video = "b/image01"
right = "b/image02"
rectified = true
split = "test"
"""


def test_parse_and_resolve(tmp_path):
    recs = load_manifest(write(tmp_path, GOOD))
    assert [r.id for r in recs] == ["a", "b"]
    assert recs[0].video == (tmp_path / "a.mp4").resolve() and recs[0].frame_range == (10, 20)
    assert recs[1].rectified and recs[1].calibration is None and recs[1].right == (tmp_path / "b/image02").resolve()


def test_dump_roundtrip(tmp_path):
    text = dump_manifest([{"id": "x", "layout": "separate", "video": "l.mp4", "right": "r.mp4",
                           "calibration": "c.yaml", "split": "test", "frame_range": [0, 5]}], header="hi")
    recs = load_manifest(write(tmp_path, text))
    assert recs[0].layout == "separate" and recs[0].frame_range == (0, 5)


@pytest.mark.parametrize("entry, needle", [
    ('id = "a"\nlayout = "diagonal"\nvideo = "a.mp4"\nrectified = true', "recording 'a': key 'layout'"),
    ('id = "a"\nlayout = "side-by-side"\nrectified = true', "recording #1: missing key 'video'"),
    ('id = "a"\nlayout = "separate"\nvideo = "a.mp4"\nrectified = true', "recording 'a': key 'right'"),
    ('id = "a"\nlayout = "side-by-side"\nvideo = "a.mp4"', "recording 'a': key 'calibration'"),
    ('id = "a"\nlayout = "side-by-side"\nvideo = "a.mp4"\nrectified = true\nsplit = "dev"', "key 'split'"),
    ('id = "a"\nlayout = "side-by-side"\nvideo = "a.mp4"\nrectified = true\ncolour = 1', "unknown key 'colour'"),
    ('id = "a"\nlayout = "side-by-side"\nvideo = "a.mp4"\nrectified = true\nframe_range = [5, 2]', "key 'frame_range'"),
])
def test_invalid_entries_name_file_entry_key(tmp_path, entry, needle):
    p = write(tmp_path, "[[recording]]\n" + entry + "\n")
    with pytest.raises(SiamdepthError) as e:
        load_manifest(p)
    assert str(p) in str(e.value) and needle in str(e.value)


def test_duplicate_ids_and_bad_toml(tmp_path):
    one = '[[recording]]\nid = "a"\nlayout = "side-by-side"\nvideo = "a.mp4"\nrectified = true\n'
    with pytest.raises(SiamdepthError, match="used twice"):
        load_manifest(write(tmp_path, one + one))
    with pytest.raises(SiamdepthError, match="not valid TOML"):
        load_manifest(write(tmp_path, "[[recording]\n"))
    with pytest.raises(SiamdepthError, match="manifest not found"):
        load_manifest(tmp_path / "nope.toml")
