"""Rig calibration files: round trips, both rotation forms, and errors that name the file and the key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from facerig.capture.camera import FRONTAL, PinholeCamera, rodrigues
from facerig.capture.rig import load_rig, read_rig, save_rig
from facerig.errors import ConfigError

GOOD = """\
[[cameras]]
name = "left"
width = 640
height = 480
fx = 800.0
fy = 810
cx = 320.0
cy = 240.0
rotation = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
translation = [0.0, 0.0, 500.0]

[[cameras]]
name = "right"
width = 640
height = 480
fx = 800.0
fy = 800.0
cx = 321.5
cy = 239.0
rotation = [0.0, 0.5, 0.0]
translation = [10.0, -5.0, 480.0]
"""


def _camera(yaw_deg: float, size=(640, 480)) -> PinholeCamera:
    r = FRONTAL @ rodrigues(np.array([0.0, math.radians(yaw_deg), 0.0])).T
    c = 500.0 * np.array([math.sin(math.radians(yaw_deg)), 0.0, math.cos(math.radians(yaw_deg))])
    e = np.eye(4)
    e[:3, :3], e[:3, 3] = r, -r @ c
    return PinholeCamera(size[0], size[1], 812.5, 811.0, 318.2, 241.7, e)


def test_loads_matrix_and_axis_angle_rotations(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(GOOD)
    spec = read_rig(path)
    assert spec.names == ["left", "right"]
    left, right = load_rig(path)
    assert (left.width, left.height, left.fx, left.fy) == (640, 480, 800.0, 810.0)
    np.testing.assert_allclose(left.extrinsics[:3, :3], FRONTAL)
    np.testing.assert_allclose(right.extrinsics[:3, :3], rodrigues(np.array([0.0, 0.5, 0.0])))
    np.testing.assert_allclose(right.extrinsics[:3, 3], [10.0, -5.0, 480.0])
    # The frontal camera sees the world origin at its principal point, 500 mm away.
    xy, z = left.project(np.zeros((1, 3)))
    np.testing.assert_allclose(xy[0], [320.0, 240.0])
    assert z[0] == pytest.approx(500.0)


@pytest.mark.parametrize("axis_angle", [False, True])
def test_save_load_round_trip(tmp_path, axis_angle):
    cams = [_camera(-35), _camera(0), _camera(35, (1920, 1080))]
    path = save_rig(tmp_path / "sub" / "rig.toml", cams, ["l", "c", "r"], axis_angle_rotation=axis_angle)
    back = load_rig(path)
    assert read_rig(path).names == ["l", "c", "r"]
    pts = np.random.default_rng(0).normal(0, 60, (20, 3))
    for a, b in zip(cams, back, strict=True):
        assert (a.width, a.height, a.fx, a.fy, a.cx, a.cy) == (b.width, b.height, b.fx, b.fy, b.cx, b.cy)
        np.testing.assert_allclose(b.extrinsics, a.extrinsics, atol=1e-12)
        np.testing.assert_allclose(b.project(pts)[0], a.project(pts)[0], atol=1e-8)
        np.testing.assert_allclose(b.centre, a.centre, atol=1e-9)


def test_slightly_rounded_matrix_is_reorthonormalised(tmp_path):
    r = np.round(FRONTAL @ rodrigues(np.array([0.1, 0.6, -0.05])).T, 4)
    path = tmp_path / "rig.toml"
    text = GOOD.replace("[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]", str(r.tolist()))
    path.write_text(text)
    m = load_rig(path)[0].extrinsics[:3, :3]
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(m, r, atol=1e-3)


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("fx = 800.0\nfy = 810", 'fx = "wide"\nfy = 810', r"rig.toml: cameras\[0\].fx: expected a number"),
        ("fy = 810\n", "", r"rig.toml: cameras\[0\].fy: missing"),
        ("cy = 240.0\n", "cy = 240.0\ndistortion = [0.1, 0.0]\n", r"rig.toml: cameras\[0\].distortion: unknown key"),
        ("fx = 800.0\nfy = 810", "fx = -800.0\nfy = 810", r"rig.toml: cameras\[0\].fx: must be positive"),
        ("width = 640\nheight = 480\nfx = 800.0\nfy = 810", "width = 0\nheight = 480\nfx = 800.0\nfy = 810",
         r"rig.toml: cameras\[0\].width: must be between"),
        ("rotation = [0.0, 0.5, 0.0]", "rotation = [0.0, 0.5]", r"rig.toml: cameras\[1\].rotation: expected 3 rows"),
        ("rotation = [0.0, 0.5, 0.0]", 'rotation = [0.0, 0.5, "x"]', r"rig.toml: cameras\[1\].rotation: expected 3 rows"),
        ("[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]", "[[2.0, 0.0, 0.0], [0.0, -1.0, 0.0]",
         r"rig.toml: cameras\[0\].rotation: the matrix is not orthonormal"),
        ("[0.0, 0.0, -1.0]]", "[0.0, 0.0, 1.0]]", r"rig.toml: cameras\[0\].rotation: the matrix is a reflection"),
        ("translation = [0.0, 0.0, 500.0]", "translation = [0.0, 500.0]",
         r"rig.toml: cameras\[0\].translation: expected 3 values"),
        ('name = "right"', 'name = "left"', r"rig.toml: cameras: camera name 'left' appears twice"),
    ],
)
def test_errors_name_file_and_key(tmp_path, old, new, message):
    assert old in GOOD
    path = tmp_path / "rig.toml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError, match=message):
        load_rig(path)


def test_empty_missing_and_bad_version(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("version = 1\n")
    with pytest.raises(ConfigError, match="rig.toml: cameras: missing"):
        load_rig(path)
    path.write_text("cameras = []\n")
    with pytest.raises(ConfigError, match="rig.toml: cameras: a rig needs at least one"):
        load_rig(path)
    path.write_text("version = 2\n" + GOOD)
    with pytest.raises(ConfigError, match="rig.toml: version: this facerig reads rig format 1"):
        load_rig(path)
    with pytest.raises(ConfigError, match="nothere.toml: no such file"):
        load_rig(tmp_path / "nothere.toml")


def test_save_refuses_mismatched_names(tmp_path):
    with pytest.raises(ValueError, match="2 names for 1 cameras"):
        save_rig(tmp_path / "rig.toml", [_camera(0)], ["a", "b"])
