"""What a wheel needs: every package found, the default configs and the demo head as package data, and
capture commands that say what to install when a module of the capture extra is missing.

The wheel itself is built, installed into a fresh environment and run by ``.ci/wheel-check`` (CI); these
tests check the parts that can break without anyone building a wheel.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from facerig.capture.facemesh import CAPTURE_INSTALL
from facerig.config import default_config

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "facerig"


def test_every_folder_of_modules_is_a_discovered_package():
    # setup.py finds facerig's packages by their __init__.py; a folder of modules without one would be
    # missing from the wheel while every test in the checkout still passes.
    from setuptools import find_packages

    found = set(find_packages(str(ROOT), include=["facerig", "facerig.*"]))
    folders = {".".join(p.parent.relative_to(ROOT).parts) for p in PACKAGE.rglob("*.py")
               if "__pycache__" not in p.parts}
    assert folders - found == set(), "folders of modules without __init__.py: not in the wheel"
    assert {"facerig.cli", "facerig.capture", "facerig.runtime"} <= found


def test_default_configs_are_the_top_level_ones():
    # The package reaches configs/ through facerig/configs; what it finds must be what users read.
    tops = sorted(p.name for p in (ROOT / "configs").glob("*.toml"))
    assert "regions.toml" in tops and "serve.toml" in tops
    for name in tops:
        assert default_config(name).read_bytes() == (ROOT / "configs" / name).read_bytes()


def test_package_data_covers_configs_and_demo_head():
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())
    patterns = table["tool"]["setuptools"]["package-data"]["facerig"]
    covered = {p.resolve() for pattern in patterns for p in PACKAGE.glob(pattern) if p.is_file()}
    demo = [p.resolve() for p in (PACKAGE / "data" / "demo_head").rglob("*") if p.is_file()]
    assert len(demo) >= 5  # head.toml, texture, mesh and at least one region's config + weights
    assert set(demo) - covered == set()
    assert (ROOT / "configs" / "regions.toml").resolve() in covered


def test_requires_python_admits_no_version_without_tomllib():
    table = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert table["project"]["requires-python"].replace(" ", "") == ">=3.11"
    assert table["tool"]["ruff"]["target-version"] == "py311"
    assert "capture" in table["project"]["optional-dependencies"]


# -- a missing capture module is one line that says what to run -----------------------------------------
BLOCKER = """
import runpy, sys
blocked = set(sys.argv[1].split(","))

class Block:  # as if these modules were not installed
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

sys.meta_path.insert(0, Block())
sys.argv = ["facerig", *sys.argv[2:]]
runpy.run_module("facerig", run_name="__main__")
"""


def run_without(modules: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKER, modules, *args], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory) -> Path:
    """Three frames of noise: enough for probe() to pass, so the FaceMesh import is what fails."""
    av = pytest.importorskip("av")
    import numpy as np

    path = tmp_path_factory.mktemp("clip") / "noise.mp4"
    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=25)
        stream.width = stream.height = 64
        stream.pix_fmt = "yuv420p"
        for _ in range(3):
            img = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def assert_one_line(res: subprocess.CompletedProcess, command: str, module: str) -> None:
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"facerig {command}: error: "), lines[0]
    assert f"'{module}' is not installed" in lines[0] and lines[0].endswith(f"run: {CAPTURE_INSTALL}")


@pytest.mark.parametrize("module", ["mediapipe", "cv2"])
def test_prepare_without_facemesh_says_what_to_run(module, tiny_clip, tmp_path):
    assert_one_line(run_without(module, "prepare", str(tiny_clip), "--out", str(tmp_path / "ds")), "prepare", module)


def test_encode_without_pyav_says_what_to_run(tiny_clip, tmp_path):
    head = PACKAGE / "data" / "demo_head"
    res = run_without("av", "encode", str(head), str(tiny_clip), "--out", str(tmp_path / "t.jsonl"))
    assert_one_line(res, "encode", "av")


def test_prepare_without_pyav_says_what_to_run(tiny_clip, tmp_path):
    res = run_without("av", "prepare", str(tiny_clip), "--out", str(tmp_path / "ds"))
    assert_one_line(res, "prepare", "av")


@pytest.mark.gl
def test_demo_clip_entry_point(tmp_path):
    from facerig.capture.video import frames, probe

    out = tmp_path / "clip.mp4"
    res = subprocess.run([sys.executable, "-m", "facerig.demo.clip", str(out), "--frames", "4", "--size", "64"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    info = probe(out)
    assert (info.width, info.height) == (64, 64)
    assert sum(1 for _ in frames(out)) == 4
    assert f"wrote {out}" in res.stderr
