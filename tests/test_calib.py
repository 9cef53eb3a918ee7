"""Calibration readers (FileStorage YAML/XML, K names, Hamlyn text files), checks and size handling."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.errors import SiamdepthError, SiamdepthWarning
from pipeline.io import calib
from pipeline.io.stereo_io import load_rectification

K1 = np.array([[410.5, 0.0, 158.2], [0.0, 411.0, 121.7], [0.0, 0.0, 1.0]])
K2 = np.array([[409.0, 0.0, 161.9], [0.0, 409.8, 119.3], [0.0, 0.0, 1.0]])
D1 = np.array([-0.21, 0.08, 0.001, -0.0005, 0.01])
D2 = np.array([-0.19, 0.05, -0.0007, 0.0002, 0.0])
R = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
T = np.array([-5.4, 0.08, 0.12])
SIZE = (320, 240)


def ref(size=SIZE) -> calib.StereoCalibration:
    return calib.StereoCalibration(K1, D1, K2, D2, R, T, size)


def assert_same(c: calib.StereoCalibration, size=SIZE):
    for a, b in ((c.K1, K1), (c.K2, K2), (c.D1, D1), (c.D2, D2), (c.R, R), (c.T, T)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert c.image_size == size


def write_fs(path, names=("M1", "D1", "M2", "D2", "R", "T"), size=SIZE, override=None):
    """Write a FileStorage file by hand (YAML or XML from the suffix), independent of calib's writer."""
    vals = dict(zip(names, (K1, D1.reshape(1, -1), K2, D2.reshape(1, -1), R, T.reshape(3, 1)), strict=True))
    vals.update(override or {})
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if size is not None:
        fs.write("image_width", size[0])
        fs.write("image_height", size[1])
    for k, v in vals.items():
        if v is not None:
            fs.write(k, np.asarray(v, np.float64))
    fs.release()
    return path


def write_hamlyn(folder, extrinsic="4x3", left_D=D1):
    folder.mkdir(parents=True, exist_ok=True)

    def rows(m):
        return "\n".join(" ".join(f"{x:.12g}" for x in r) for r in np.atleast_2d(m)) + "\n"

    (folder / "Left_Camera_Calibration_Intrinsic.txt").write_text(rows(K1) + rows(left_D))
    (folder / "Right_Camera_Calibration_Intrinsic.txt").write_text(rows(K2) + "\n" + rows(D2))
    if extrinsic == "4x3":
        (folder / "camera_extrinsic.txt").write_text(rows(R) + rows(T))
    else:
        (folder / "camera_extrinsic.txt").write_text(rows(np.hstack([R, T.reshape(3, 1)])))
    return folder


# ---------------------------------------------------------------------------------------------- readers


def test_yaml_scared_names(tmp_path):
    assert_same(calib.load_calibration(write_fs(tmp_path / "c.yaml")))


def test_xml_and_k_names(tmp_path):
    assert_same(calib.load_calibration(write_fs(tmp_path / "c.xml")))
    assert_same(calib.load_calibration(write_fs(tmp_path / "k.yml", names=("K1", "D1", "K2", "D2", "R", "T"))))


def test_writer_round_trip_and_no_size(tmp_path):
    calib.write_calibration_yaml(tmp_path / "w.yaml", ref())
    assert_same(calib.load_calibration(tmp_path / "w.yaml"))
    assert calib.load_calibration(write_fs(tmp_path / "n.yaml", size=None)).image_size is None


def test_size_as_list_and_rodrigues_rotation(tmp_path):
    p = write_fs(tmp_path / "r.yaml", size=None, override={"R": cv2.Rodrigues(R)[0]})
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_APPEND)
    fs.write("image_size", np.array([[320.0, 240.0]]))
    fs.release()
    c = calib.load_calibration(p)
    np.testing.assert_allclose(c.R, R, atol=1e-9)
    assert c.image_size == SIZE


@pytest.mark.parametrize("layout", ["4x3", "3x4"])
def test_hamlyn_text_files(tmp_path, layout):
    folder = write_hamlyn(tmp_path / "cal", extrinsic=layout)
    assert_same(calib.load_calibration(folder), size=None)
    # any one of the files finds its siblings
    assert_same(calib.load_calibration(folder / "camera_extrinsic.txt"), size=None)


def test_hamlyn_four_distortion_coefficients(tmp_path):
    folder = write_hamlyn(tmp_path / "cal", left_D=D1[:4])
    c = calib.load_calibration(folder)
    np.testing.assert_allclose(c.D1, D1[:4])


# ---------------------------------------------------------------------------------------------- errors


def test_missing_key_names_it(tmp_path):
    p = write_fs(tmp_path / "c.yaml", override={"D2": None})
    with pytest.raises(SiamdepthError, match="missing key 'D2'") as e:
        calib.load_calibration(p)
    assert e.value.path == p


def test_nan_is_rejected(tmp_path):
    bad = T.copy()
    bad[1] = np.nan
    with pytest.raises(SiamdepthError, match="'T' holds NaN"):
        calib.load_calibration(write_fs(tmp_path / "c.yaml", override={"T": bad.reshape(3, 1)}))
    folder = write_hamlyn(tmp_path / "h")
    (folder / "Left_Camera_Calibration_Intrinsic.txt").write_text("410 0 158\n0 nan 121\n0 0 1\n0 0 0 0\n")
    with pytest.raises(SiamdepthError, match="K holds NaN") as e:
        calib.load_calibration(folder)
    assert e.value.path.name == "Left_Camera_Calibration_Intrinsic.txt"


def test_swapped_views_are_reported(tmp_path):
    with pytest.raises(SiamdepthError, match="views look swapped"):
        calib.load_calibration(write_fs(tmp_path / "c.yaml", override={"T": -T.reshape(3, 1)}))
    with pytest.raises(SiamdepthError, match="mainly vertical"):
        calib.load_calibration(write_fs(tmp_path / "v.yaml", override={"T": np.array([[-0.1], [5.0], [0.0]])}))


def test_bad_values_and_files(tmp_path):
    with pytest.raises(SiamdepthError, match="not a rotation"):
        calib.load_calibration(write_fs(tmp_path / "r.yaml", override={"R": R * 1.1}))
    with pytest.raises(SiamdepthError, match="not a camera matrix"):
        calib.load_calibration(write_fs(tmp_path / "k.yaml", override={"M1": -K1}))
    with pytest.raises(SiamdepthError, match="distortion coefficients"):
        calib.load_calibration(write_fs(tmp_path / "d.yaml", override={"D1": np.zeros((1, 3))}))
    (tmp_path / "empty.yaml").write_text("")
    with pytest.raises(SiamdepthError, match="empty"):
        calib.load_calibration(tmp_path / "empty.yaml")
    (tmp_path / "junk.yaml").write_text("this: is\nnot: [a calibration\n")
    with pytest.raises(SiamdepthError, match="junk.yaml"):
        calib.load_calibration(tmp_path / "junk.yaml")
    with pytest.raises(SiamdepthError, match="not found"):
        calib.load_calibration(tmp_path / "none.yaml")
    folder = write_hamlyn(tmp_path / "h")
    (folder / "camera_extrinsic.txt").unlink()
    with pytest.raises(SiamdepthError, match="lacks 'camera_extrinsic.txt'"):
        calib.load_calibration(folder)
    (folder / "camera_extrinsic.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(SiamdepthError, match="expected 3 rows of R"):
        calib.load_calibration(folder)
    (folder / "camera_extrinsic.txt").write_text("1 0 0\n0 one 0\n0 0 1\n-5 0 0\n")
    with pytest.raises(SiamdepthError, match="line 2 is not a row of numbers"):
        calib.load_calibration(folder)


# ---------------------------------------------------------------------------------------------- sizes


def test_size_mismatch_errors_or_rescales(tmp_path):
    p = write_fs(tmp_path / "c.yaml")
    with pytest.raises(SiamdepthError, match="calibration is for 320x240 images but the video's views are 300x240"):
        load_rectification(p, (300, 240), rectified=False)
    with pytest.raises(SiamdepthError, match="both views together"):
        load_rectification(p, (160, 240), rectified=False)
    with pytest.warns(SiamdepthWarning, match="320x240 .* 160x120.*rescaled"):
        rect = load_rectification(p, (160, 120), rectified=False)
    assert rect.image_size == (160, 120)
    full = load_rectification(p, SIZE, rectified=False)
    assert rect.focal_px == pytest.approx(full.focal_px / 2, rel=2e-2)
    assert rect.baseline_mm == pytest.approx(full.baseline_mm, rel=1e-6)
    # no size in the calibration: accepted for any view size
    assert load_rectification(write_fs(tmp_path / "n.yaml", size=None), (300, 200), False).image_size == (300, 200)
    assert load_rectification(p, SIZE, rectified=True) is None


def test_scale_intrinsics_matches_resized_image():
    """Pixel-centre convention against cv2.resize: a bright dot at (u, v) lands at (u+.5)*s-.5."""
    img = np.zeros((120, 160), np.float32)
    u, v = 61.0, 40.0
    yy, xx = np.mgrid[0:120, 0:160]
    img[:] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0**2))
    small = cv2.resize(img, (40, 30), interpolation=cv2.INTER_AREA)
    ys, xs = np.mgrid[0:30, 0:40]
    cu, cv_ = (small * xs).sum() / small.sum(), (small * ys).sum() / small.sum()
    K = np.array([[100.0, 0, u], [0, 100.0, v], [0, 0, 1]])
    Ks = calib.scale_intrinsics(K, 0.25, 0.25)
    assert Ks[0, 2] == pytest.approx(cu, abs=0.02) and Ks[1, 2] == pytest.approx(cv_, abs=0.02)
    assert Ks[0, 0] == pytest.approx(25.0)
