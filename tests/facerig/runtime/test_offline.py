"""facerig render (facerig.runtime.offline): each output kind from a plain track and from a take, read back
by an independent reader (PyAV for the video, Pillow for PNGs, a line parser for OBJ, a GLB reader written
here from the glTF 2.0 spec, and the Khronos validator where node has it); bad --out and bad tracks as one
line before any work."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from facerig.errors import FacerigError
from facerig.geom.gltf import fit_morph_targets
from facerig.head import load_head
from facerig.runtime.offline import (
    OfflineOptions,
    OfflineRuntime,
    RenderError,
    check_output,
    parse_output,
    render,
    resample,
)
from facerig.wire.track import read_track

SIZE = (64, 48)
ROOT = Path(__file__).resolve().parents[3]


# -- tracks ------------------------------------------------------------------------------------------
def _latents(i: int) -> dict[str, list[float]]:
    a = i / 3.0
    return {"eyes": [3.0 * math.sin(a), 3.0 * math.cos(a)], "mouth": [2.0 * math.sin(0.7 * a), 4.0 * math.sin(a)]}


def write_plain(path: Path, frames: int = 10) -> Path:
    """JSON Lines without t: frames are spaced at --fps."""
    path.write_text("".join(json.dumps(_latents(i)) + "\n" for i in range(frames)))
    return path


TAKE_TIMES = [0.0, 0.05, 0.09, 0.15, 0.2, 0.24, 0.31, 0.35]  # a take's rows come at render times: uneven


def write_take(path: Path) -> Path:
    """A take as facerig serve records one: a header line, then t, latents and controls per frame."""
    header = {"format": "facerig-take", "version": 1, "start": 1765564800.0, "name": "scene1",
              "regions": ["eyes", "mouth"], "head": "synthetic", "fps": 20}
    rows = [{"t": t, **_latents(i), "controls": [{"source": "osc", "axes": [["eyes", 0, 1.0]]}] if i == 2 else []}
            for i, t in enumerate(TAKE_TIMES)]
    path.write_text("".join(json.dumps(r) + "\n" for r in [header, *rows]))
    return path


@pytest.fixture(params=["plain", "take"])
def track(request, tmp_path) -> tuple[Path, int]:
    """(track file, the number of frames a video/PNG/OBJ output of it has)."""
    if request.param == "plain":
        return write_plain(tmp_path / "plain.jsonl"), 10  # at 30 fps, one output frame per track frame
    # The take's own fps (20) over 0.35 s: frames at 0, 0.05, ..., 0.35.
    return write_take(tmp_path / "take.jsonl"), 8


def options(**kw) -> OfflineOptions:
    return OfflineOptions(**{"size": SIZE, "decode": "exact", "preset": "ultrafast", **kw})


# -- an independent GLB reader (glTF 2.0 spec, section 4.4) -------------------------------------------------
COMPONENTS = {5126: ("<f4", 4), 5125: ("<u4", 4), 5123: ("<u2", 2)}
WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


class Glb:
    def __init__(self, data: bytes) -> None:
        magic, version, length = struct.unpack_from("<III", data, 0)
        assert magic == 0x46546C67 and version == 2 and length == len(data)
        json_len, json_type = struct.unpack_from("<II", data, 12)
        assert json_type == 0x4E4F534A and json_len % 4 == 0
        self.json = json.loads(data[20 : 20 + json_len].decode())
        bin_at = 20 + json_len
        bin_len, bin_type = struct.unpack_from("<II", data, bin_at)
        assert bin_type == 0x004E4942 and bin_at + 8 + bin_len == len(data)
        self.bin = data[bin_at + 8 : bin_at + 8 + bin_len]
        assert self.json["buffers"][0]["byteLength"] <= bin_len

    def view(self, index: int) -> bytes:
        v = self.json["bufferViews"][index]
        start, n = v.get("byteOffset", 0), v["byteLength"]
        assert start + n <= len(self.bin), f"bufferView {index} runs past the BIN chunk"
        return self.bin[start : start + n]

    def accessor(self, index: int) -> np.ndarray:
        a = self.json["accessors"][index]
        dtype, size = COMPONENTS[a["componentType"]]
        width = WIDTH[a["type"]]
        data = self.view(a["bufferView"])
        start = a.get("byteOffset", 0)
        assert start % size == 0 and start + a["count"] * width * size <= len(data), f"accessor {index} out of bounds"
        arr = np.frombuffer(data, dtype, a["count"] * width, start).reshape(a["count"], width)
        if "min" in a:
            assert np.allclose(arr.min(0), a["min"]) and np.allclose(arr.max(0), a["max"])
        return arr


def check_glb(path: Path, head, frames: int) -> Glb:
    g = Glb(path.read_bytes())
    for i in range(len(g.json["accessors"])):
        g.accessor(i)  # every accessor within its view, every view within the chunk
    prim = g.json["meshes"][0]["primitives"][0]
    v = len(head.vertices)
    assert g.accessor(prim["attributes"]["POSITION"]).shape == (v, 3)
    uv = g.accessor(prim["attributes"]["TEXCOORD_0"])
    np.testing.assert_allclose(uv[:, 1], 1.0 - head.uvs[:, 1], atol=1e-6)  # glTF's v points down
    idx = g.accessor(prim["indices"]).reshape(-1, 3)
    assert idx.shape == head.triangles.shape and idx.max() < v
    targets = prim.get("targets", [])
    weights = g.json["meshes"][0].get("weights", [])
    assert len(targets) == len(weights) > 0
    sampler = g.json["animations"][0]["samplers"][0]
    times = g.accessor(sampler["input"])[:, 0]
    assert len(times) == frames and np.all(np.diff(times) > 0)
    assert g.accessor(sampler["output"]).size == frames * len(targets)
    image = g.view(g.json["images"][0]["bufferView"])
    assert image[:8] == b"\x89PNG\r\n\x1a\n"
    return g


def glb_frames(g: Glb) -> tuple[np.ndarray, np.ndarray]:
    """(times, (N, V, 3) vertices in metres) as a viewer computes them at the key frames."""
    prim = g.json["meshes"][0]["primitives"][0]
    base = g.accessor(prim["attributes"]["POSITION"]).astype(np.float64)
    targets = np.stack([g.accessor(t["POSITION"]) for t in prim["targets"]]).astype(np.float64)
    sampler = g.json["animations"][0]["samplers"][0]
    times = g.accessor(sampler["input"])[:, 0]
    w = g.accessor(sampler["output"]).reshape(len(times), len(targets)).astype(np.float64)
    return times, base[None] + np.einsum("nk,kvc->nvc", w, targets)


def node_validator() -> tuple[str, Path]:
    """(node, the folder that holds node_modules/gltf-validator), or a skip saying what is missing."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the Khronos glTF validator is not run")
    for folder in filter(None, [os.environ.get("FACERIG_NODE_MODULES"), str(ROOT / "tests" / "node" / "node_modules")]):
        if (Path(folder) / "gltf-validator").is_dir():
            return node, Path(folder)
    pytest.skip("npm package gltf-validator is absent (npm install --prefix tests/node, as .ci/run does)")


VALIDATE_JS = """
const fs = require('fs');
const validator = require('gltf-validator');
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])), {maxIssues: 50})
  .then((r) => console.log(JSON.stringify(r.issues)))
  .catch((e) => { console.error(String(e)); process.exit(2); });
"""


def validate(path: Path) -> dict:
    node, modules = node_validator()
    res = subprocess.run([node, "-e", VALIDATE_JS, str(path)], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NODE_PATH": str(modules)})
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


# -- each kind, from a plain track and from a take -----------------------------------------------------
@pytest.mark.gl
def test_video_decodes_back_frame_by_frame(track, synthetic_head, tmp_path):
    import av

    path, expected = track
    out = tmp_path / "out" / "clip.mp4"
    result = render(path, out, synthetic_head, options())
    assert result.frames == expected and out.is_file()
    assert not list(out.parent.glob(".*partial*"))  # the temporary file was renamed
    with av.open(str(out)) as c:
        frames = [f for f in c.decode(video=0)]
        assert c.streams.video[0].codec_context.name == "h264"
    assert len(frames) == expected
    assert {(f.width, f.height) for f in frames} == {SIZE}
    assert {f.format.name for f in frames} == {"yuv420p"}
    assert len({f.pts for f in frames}) == expected
    # The face moves: consecutive frames differ somewhere.
    pix = [f.to_ndarray(format="rgb24").astype(int) for f in frames]
    assert max(np.abs(a - b).max() for a, b in zip(pix, pix[1:], strict=False)) > 10


@pytest.mark.gl
@pytest.mark.parametrize("suffix", [".mkv", ".ts"])
def test_other_video_containers(suffix, synthetic_head, tmp_path):
    import av

    out = tmp_path / f"clip{suffix}"
    render(write_plain(tmp_path / "t.jsonl", 6), out, synthetic_head, options())
    with av.open(str(out)) as c:
        assert sum(1 for _ in c.decode(video=0)) == 6


@pytest.mark.gl
def test_png_frames(track, synthetic_head, tmp_path):
    from PIL import Image

    path, expected = track
    out = tmp_path / "frames"
    result = render(path, f"{out}/", synthetic_head, options())
    files = sorted(out.glob("frame_*.png"))
    assert [f.name for f in files] == [f"frame_{i:05d}.png" for i in range(expected)]
    assert result.files == files
    for f in files:
        with Image.open(f) as im:
            assert im.format == "PNG" and im.size == SIZE and im.mode == "RGB"


def parse_obj(path: Path) -> dict:
    v, vt, faces, mtllib = [], [], [], None
    for line in path.read_text().splitlines():
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if parts[0] == "v":
            v.append([float(x) for x in parts[1:4]])
        elif parts[0] == "vt":
            vt.append([float(x) for x in parts[1:3]])
        elif parts[0] == "f":
            faces.append([[int(i) for i in p.split("/")] for p in parts[1:]])
        elif parts[0] == "mtllib":
            mtllib = parts[1]
    return {"v": np.array(v), "vt": np.array(vt), "f": np.array(faces), "mtllib": mtllib}


@pytest.mark.gl
def test_obj_sequence(track, synthetic_head, tmp_path):
    path, expected = track
    head = load_head(synthetic_head)
    out = tmp_path / "meshes" / "mesh_%04d.obj"
    render(path, out, synthetic_head, options())
    files = sorted(out.parent.glob("mesh_*.obj"))
    assert [f.name for f in files] == [f"mesh_{i:04d}.obj" for i in range(expected)]
    meshes = [parse_obj(f) for f in files]
    for m in meshes:
        assert m["v"].shape == head.vertices.shape and m["vt"].shape == head.uvs.shape
        assert m["f"].shape == (len(head.triangles), 3, 2)
        assert m["f"].min() >= 1 and m["f"].max() <= len(head.vertices)
        np.testing.assert_array_equal(m["f"][:, :, 0] - 1, head.triangles)
        np.testing.assert_allclose(m["vt"], head.uvs, atol=1e-6)
        assert m["mtllib"] == "mesh.mtl"
    mtl = (out.parent / "mesh.mtl").read_text()
    assert "map_Kd mesh_texture.png" in mtl and (out.parent / "mesh_texture.png").is_file()
    assert max(np.abs(a["v"] - b["v"]).max() for a, b in zip(meshes, meshes[1:], strict=False)) > 0.1


@pytest.mark.gl
def test_obj_sequence_with_each_frames_texture(synthetic_head, tmp_path):
    from PIL import Image

    out = tmp_path / "m" / "f%d.obj"
    render(write_plain(tmp_path / "t.jsonl", 3), out, synthetic_head, options(obj_textures="per-frame"))
    for i in range(3):
        assert parse_obj(out.parent / f"f{i}.obj")["mtllib"] == f"f{i}.mtl"
        assert f"map_Kd f{i}.png" in (out.parent / f"f{i}.mtl").read_text()
    texels = [np.asarray(Image.open(out.parent / f"f{i}.png")) for i in range(3)]
    assert np.abs(texels[0].astype(int) - texels[2]).max() > 0  # the regions' textures change per frame


@pytest.mark.gl
def test_glb_holds_the_animation_within_the_stated_error(track, synthetic_head, tmp_path):
    path, _ = track
    head = load_head(synthetic_head)
    out = tmp_path / "anim.glb"
    tolerance = 1e-5  # metres; the synthetic head is in millimetres
    result = render(path, out, synthetic_head, options(morph_tolerance_m=tolerance))
    t = read_track(path)
    g = check_glb(out, head, len(t))
    assert result.morph["max_error_m"] <= tolerance
    times, vertices = glb_frames(g)
    np.testing.assert_allclose(times, np.asarray(t.times) - t.times[0], atol=1e-6)  # the track's own time base
    # Against the runtime's own meshes of the same frames, read independently of the writer.
    with OfflineRuntime(head, SIZE, "exact") as rt:
        truth = np.stack([rt.geometry(t.frame(i), t.times[i]) for i in range(len(t))]) * head.spec.metres_per_unit
    err = np.linalg.norm(vertices - truth, axis=2).max()
    assert err <= tolerance * 1.01 + 1e-7
    assert np.abs(truth - truth[:1]).max() > 1e-3  # the mesh really moves (more than a millimetre)
    extras = g.json["asset"]["extras"]["facerig"]
    assert extras["morph"]["targets"] == len(g.json["meshes"][0]["weights"])
    cam = g.json["cameras"][0]["perspective"]
    assert cam["aspectRatio"] == pytest.approx(SIZE[0] / SIZE[1])


@pytest.mark.gl
def test_glb_passes_the_khronos_validator(track, synthetic_head, tmp_path):
    node_validator()  # skip before rendering where it cannot run
    path, _ = track
    out = tmp_path / "v.glb"
    render(path, out, synthetic_head, options())
    issues = validate(out)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


@pytest.mark.gl
def test_demo_head_glb_passes_the_validator(tmp_path):
    """The shipped head: a real face mesh, VAE regions, a 512x512 texture."""
    node_validator()
    out = tmp_path / "demo.glb"
    result = render(write_plain(tmp_path / "t.jsonl", 4), out, None, options(decode="exact"))
    issues = validate(out)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    assert result.morph["max_error_m"] <= 1e-4


# -- control: clamping, smoothing, decode through the grid -------------------------------------------
@pytest.mark.gl
def test_latents_are_clamped_and_smoothed_only_when_asked(synthetic_head):
    head = load_head(synthetic_head)
    with OfflineRuntime(head, SIZE, "exact") as rt:
        snap = rt.snapshot({"eyes": [9.0, -9.0]}, 0.0)
        assert snap.latents["eyes"] == (4.0, -4.0)
        assert rt.snapshot({"eyes": [0.0, 0.0]}, 1 / 30).latents["eyes"] == (0.0, 0.0)  # a step lands at once
    with OfflineRuntime(head, SIZE, "exact", smoothing=0.2) as rt:
        rt.snapshot({"eyes": [0.0, 0.0]}, 0.0)
        x = rt.snapshot({"eyes": [4.0, 0.0]}, 1 / 30).latents["eyes"][0]
        assert 0.0 < x < 4.0  # on its way, at the track's own clock
        for i in range(2, 200):
            x = rt.snapshot({"eyes": [4.0, 0.0]}, i / 30).latents["eyes"][0]
        assert x == 4.0


@pytest.mark.gl
def test_grid_decoding_matches_exact_decoding(synthetic_head, tmp_path):
    from PIL import Image

    track = write_plain(tmp_path / "t.jsonl", 4)
    for decode in ("grid", "exact"):
        render(track, f"{tmp_path / decode}/", synthetic_head, options(decode=decode))
    for i in range(4):
        a, b = (np.asarray(Image.open(tmp_path / d / f"frame_{i:05d}.png"), dtype=int) for d in ("grid", "exact"))
        assert np.abs(a - b).mean() < 2.0  # the grid interpolates between decodes: close, not equal


def test_resampling_follows_the_track_time_base(tmp_path):
    t = read_track(write_take(tmp_path / "take.jsonl"))
    times, latents = resample(t, 20.0)
    np.testing.assert_allclose(times, np.arange(8) * 0.05)
    # 0.1 s lies between the take's frames at 0.09 and 0.15: interpolated in latent space.
    a, b = np.asarray(t.latents["mouth"][2]), np.asarray(t.latents["mouth"][3])
    np.testing.assert_allclose(latents["mouth"][2], a + (b - a) * (0.1 - 0.09) / 0.06)
    plain = read_track(write_plain(tmp_path / "p.jsonl", 5), fps=25)
    times, latents = resample(plain, 25.0)
    assert len(times) == 5 and np.array_equal(latents["eyes"], np.asarray(plain.latents["eyes"]))


# -- morph targets ---------------------------------------------------------------------------------------
def test_morph_targets_reproduce_a_linear_animation_with_its_rank():
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(50, 3))
    modes = rng.normal(size=(3, 50, 3))
    coeffs = rng.normal(size=(40, 3))
    frames = rest + np.einsum("nk,kvc->nvc", coeffs, modes)
    fit = fit_morph_targets(frames, rest, tolerance=1e-4)
    assert fit.count == 3 and fit.max_error < 1e-4
    assert fit.weights.min() >= 0.0 and fit.weights.max() <= 1.0
    np.testing.assert_allclose(fit.reconstruct(), frames, atol=1e-4)
    coarse = fit_morph_targets(frames, rest, tolerance=1e-4, max_targets=1)
    assert coarse.count == 1 and coarse.max_error > 1e-4  # capped: the larger error is reported


def test_a_still_track_needs_no_morph_target():
    rest = np.zeros((4, 3))
    frame = rest + 0.5
    fit = fit_morph_targets(frame[None], rest, tolerance=1e-6)
    assert fit.count == 0 and fit.max_error < 1e-6
    np.testing.assert_allclose(fit.base, frame, atol=1e-6)


# -- bad input: one line, before any work ------------------------------------------------------------------
@pytest.mark.parametrize("out, message", [
    ("clip.avi", "unknown output kind '.avi'"),
    ("clip", "unknown output kind '(no extension)'"),
    ("mesh.obj", "needs a frame-number pattern"),
    ("m_%04d_%02d.obj", "exactly one frame number"),
    ("scene.gltf", "use scene.glb"),
])
def test_unknown_output_kinds(out, message, tmp_path):
    with pytest.raises(RenderError, match=re.escape(message)):
        parse_output(str(tmp_path / out))


def test_output_kinds(tmp_path):
    assert parse_output(tmp_path / "a.MP4").container == "mp4"
    assert parse_output(str(tmp_path / "a.ts")).container == "mpegts"
    assert parse_output(str(tmp_path)).kind == "png"  # an existing folder
    spec = parse_output(f"{tmp_path}/new/")
    assert spec.kind == "png" and spec.frame_path(7).name == "frame_00007.png"
    spec = parse_output(str(tmp_path / "mesh_%04d.obj"))
    assert spec.kind == "obj" and spec.frame_path(12).name == "mesh_0012.obj" and spec.stem == "mesh"


def test_an_unwritable_output_fails_before_anything_is_made(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for out in (f"{blocker}/frames/", str(blocker / "x.mp4"), str(blocker / "deep" / "m_%03d.obj")):
        with pytest.raises(RenderError, match="is not a folder"):
            check_output(parse_output(out))
    check_output(parse_output(str(tmp_path / "dir.mp4") + "/"))  # a trailing /: PNG frames in that folder
    (tmp_path / "dir.glb").mkdir()
    with pytest.raises(RenderError, match="is a folder"):
        parse_output(str(tmp_path / "dir.glb"))  # an existing folder named like a file: not taken for PNGs
    check_output(parse_output(str(tmp_path / "new" / "deeper" / "x.glb")))  # missing folders are fine
    assert not (tmp_path / "new").exists()  # and are not made by the check


def test_a_read_only_folder(tmp_path):
    from helpers import read_only_folder

    ro = tmp_path / "ro"
    ro.mkdir()
    with read_only_folder(ro), pytest.raises(RenderError, match="not writable"):
        check_output(parse_output(str(ro / "x.mp4")))


def cli(*args: str) -> int:
    from facerig.cli.main import main

    return main(["render", *args])


def test_cli_bad_out_is_one_line_and_the_track_is_not_read(tmp_path, capsys):
    rc = cli("--track", str(tmp_path / "missing.jsonl"), "--out", str(tmp_path / "x.avi"))
    err = capsys.readouterr().err
    assert rc == 1 and "unknown output kind" in err and "missing.jsonl" not in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_cli_bad_track_line_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(_latents(0)) + "\n" + json.dumps(_latents(1)) + "\n{\"eyes\": [1, \n")
    rc = cli("--track", str(bad), "--out", str(tmp_path / "x.mp4"))
    err = capsys.readouterr().err
    assert rc == 1 and f"{bad}:3:" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.mp4").exists()
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("t,eyes.0,eyes.1\n0,1,2\n0.1,x,2\n")
    assert cli("--track", str(bad_csv), "--out", str(tmp_path / "y.glb")) == 1
    assert f"{bad_csv}:3:" in capsys.readouterr().err


@pytest.mark.gl
def test_cli_a_region_the_head_lacks(synthetic_head, tmp_path, capsys):
    track = tmp_path / "t.jsonl"
    track.write_text(json.dumps({"brows": [1.0, 0.0]}) + "\n")
    rc = cli("--head", str(synthetic_head), "--track", str(track), "--out", str(tmp_path / "x.glb"))
    err = capsys.readouterr().err
    assert rc == 1 and "region 'brows' is not in head 'synthetic'" in err and "Traceback" not in err


@pytest.mark.gl
def test_cli_renders_a_csv_track(synthetic_head, tmp_path, capsys):
    track = tmp_path / "t.csv"
    track.write_text("t,eyes.0,eyes.1,mouth.0,mouth.1\n0,0,0,0,0\n0.1,1,2,3,4\n0.2,-1,-2,-3,-4\n")
    rc = cli("--head", str(synthetic_head), "--track", str(track), "--out", f"{tmp_path}/png/", "--size", "32x32",
             "--fps", "10", "--decode", "exact", "--no-progress")
    out = capsys.readouterr().out
    assert rc == 0 and "3 frames" in out
    assert len(list((tmp_path / "png").glob("*.png"))) == 3


def test_cli_odd_video_size_is_refused_before_work(tmp_path, capsys):
    track = write_plain(tmp_path / "t.jsonl", 2)
    assert cli("--track", str(track), "--out", str(tmp_path / "x.mp4"), "--size", "33x32") == 1
    assert "even width and height" in capsys.readouterr().err


def test_render_error_is_a_facerig_error():
    assert issubclass(RenderError, FacerigError)
