"""``facerig train``, the core: the head folder and its entries, checkpoints and --resume, options a plugin
does not take, plugins that cannot be trained or return the wrong model, bad input, DDP on gloo.

What every plugin must do under ``facerig train`` is in tests/plugins/test_contract.py."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save_file

from facerig.errors import FacerigError
from facerig.models.training import CHECKPOINT_FILE, TRAIN_DIR, TrainingError, load_checkpoint, train_region
from facerig.region_model import RegionModel
from synthetic_dataset import N_TRAIN, ROI, make_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("ds") / "ds")


def files_of(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def train_tiny(dataset, head, **kw):
    kw.setdefault("preset", "tiny")
    return train_region(dataset, "mouth", "vae", head, progress=False, **kw)


def test_pca_is_fitted_into_a_new_head(dataset, tmp_path):
    from facerig.head import load_head
    from facerig_plugins.pca import PCARegionModel

    head = tmp_path / "head"
    summary = train_region(dataset, "mouth", "pca", head, progress=False)
    assert summary["latent_dim"] == N_TRAIN - 1  # 20 as in the paper, capped at N - 1
    loaded = load_head(head)
    assert [(r.name, r.plugin, r.path, r.roi) for r in loaded.regions] == [("mouth", "pca", "regions/mouth", ROI)]
    model = PCARegionModel.load(head / "regions" / "mouth")
    assert model.patch_shape == (ROI[3], ROI[2])
    assert summary["metrics"]["train"]["texture_mae"] < 0.02


def test_vae_tiny_training_learns_and_writes_the_head(dataset, tmp_path):
    from facerig.head import load_head
    from facerig.region_model import read_model_config
    from facerig_plugins.vae import VAERegionModel

    head = tmp_path / "head"
    train_region(dataset, "mouth", "pca", head, progress=False)  # another region entry must survive
    (head / "regions" / "other").mkdir()
    toml = (head / "head.toml").read_text().replace('name = "mouth"', 'name = "eyes"', 1)
    (head / "head.toml").write_text(toml.replace('path = "regions/mouth"', 'path = "regions/other"', 1))
    summary = train_tiny(dataset, head, epochs=8)
    hist = summary["history"]
    assert [h["epoch"] for h in hist] == list(range(1, 9))
    assert hist[-1]["total"] < 0.7 * hist[0]["total"], [round(h["total"], 4) for h in hist]
    assert hist[-1]["texture"] < hist[0]["texture"]
    assert summary["steps_per_epoch"] == N_TRAIN // 4 and summary["world_size"] == 1
    assert {"val_texture", "val_geometry"} <= set(hist[-1])
    loaded = load_head(head)
    assert {r.name: r.plugin for r in loaded.regions} == {"eyes": "pca", "mouth": "vae"}
    model_dir = head / "regions" / "mouth"
    assert read_model_config(model_dir)["plugin"] == "vae"
    assert {p.name for p in model_dir.iterdir()} == {"config.json", "model.safetensors", "loss.png"}
    assert (model_dir / "loss.png").read_bytes()[:4] == b"\x89PNG"
    model = VAERegionModel.load(model_dir)
    assert model.patch_shape == (ROI[3], ROI[2])
    assert summary["loss_png"] == str(model_dir / "loss.png") and summary["latent_dim"] == 2
    assert load_checkpoint(head / TRAIN_DIR / "mouth" / CHECKPOINT_FILE)[1]["epoch"] == 8


def test_no_val_frames(tmp_path):
    ds = make_dataset(tmp_path / "ds", n_val=0)
    summary = train_tiny(ds, tmp_path / "head", epochs=1)
    assert summary["val_frames"] == 0 and summary["metrics"]["val"] is None
    assert "val_texture" not in summary["history"][-1]


def test_resume_continues_the_epoch_count_exactly(dataset, tmp_path):
    b = tmp_path / "b"
    first = train_tiny(dataset, b, epochs=2, seed=5)
    assert first["epochs_run"] == 2
    resumed = train_tiny(dataset, b, epochs=3, resume=True, preset=None)
    assert resumed["resumed_from_epoch"] == 2 and resumed["epochs_run"] == 1 and resumed["seed"] == 5
    assert [h["epoch"] for h in resumed["history"]] == [1, 2, 3]
    assert resumed["steps"] == 3 * (N_TRAIN // 4)
    assert load_checkpoint(b / TRAIN_DIR / "mouth" / CHECKPOINT_FILE)[1]["steps"] == resumed["steps"]
    with pytest.raises(TrainingError, match="preset 'tiny', not 'cpu'"):
        train_tiny(dataset, b, epochs=4, resume=True, preset="cpu")
    with pytest.raises(TrainingError, match="3 epochs already, more than --epochs 2"):
        train_tiny(dataset, b, epochs=2, resume=True, preset=None)


def test_bad_checkpoints_are_clear_errors_and_overwrite_nothing(dataset, tmp_path):
    head = tmp_path / "head"
    with pytest.raises(TrainingError, match="--resume: no checkpoint at"):
        train_tiny(dataset, head, resume=True)
    train_tiny(dataset, head, epochs=1)
    model_dir = head / "regions" / "mouth"
    before = files_of(model_dir)
    ck = head / TRAIN_DIR / "mouth" / CHECKPOINT_FILE
    good = ck.read_bytes()

    ck.write_bytes(good[: len(good) // 2])
    with pytest.raises(TrainingError, match="corrupt or truncated checkpoint"):
        train_tiny(dataset, head, epochs=2, resume=True)
    assert files_of(model_dir) == before

    ck.write_bytes(good)
    tensors, meta = load_checkpoint(ck)
    tensors["net.to_rgb.weight"] = np.zeros((3, 5, 3, 3), np.float32)
    save_file(tensors, str(ck), metadata={"facerig_checkpoint": json.dumps(meta)})
    with pytest.raises(TrainingError, match=r"net\.to_rgb\.weight has shape \(3, 5, 3, 3\)"):
        train_tiny(dataset, head, epochs=2, resume=True)
    assert files_of(model_dir) == before

    save_file({"x": np.zeros(2, np.float32)}, str(ck))
    with pytest.raises(TrainingError, match="not a facerig checkpoint"):
        train_tiny(dataset, head, epochs=2, resume=True)
    assert files_of(model_dir) == before


def test_nan_loss_stops_with_a_clear_error(dataset, tmp_path, monkeypatch):
    import facerig_plugins.vae_training as training

    head = tmp_path / "head"
    train_tiny(dataset, head, epochs=1)
    model_dir = head / "regions" / "mouth"
    before = files_of(model_dir)
    ck = head / TRAIN_DIR / "mouth" / CHECKPOINT_FILE
    ck_before = ck.read_bytes()
    real = training.vae_losses

    def poisoned(*args):
        tex, terms = real(*args)
        terms["texture"] = terms["texture"] * float("nan")
        return tex, terms

    monkeypatch.setattr(training, "vae_losses", poisoned)
    with pytest.raises(TrainingError, match=r"not finite at epoch 2, step 1 \(texture nan.*untouched"):
        train_tiny(dataset, head, epochs=3, resume=True)
    assert files_of(model_dir) == before
    assert ck.read_bytes() == ck_before


def test_a_dataset_from_another_head_is_refused(dataset, tmp_path):
    head = tmp_path / "head"
    train_region(dataset, "mouth", "pca", head, progress=False)
    other = make_dataset(tmp_path / "other", tex=128)
    with pytest.raises(TrainingError, match="from another head.*texture is 128x128, the head's 64x64"):
        train_tiny(other, head)
    moved = make_dataset(tmp_path / "moved", shift=30.0)
    with pytest.raises(TrainingError, match="from another head.*neutral shapes differ"):
        train_tiny(moved, head)
    with pytest.raises(FacerigError, match="no region 'nose'"):
        train_region(dataset, "nose", "vae", head, preset="tiny", progress=False)
    with pytest.raises(FacerigError, match="no facerig.regions plugin named 'nope'"):
        train_region(dataset, "mouth", "nope", head, progress=False)
    not_a_head = tmp_path / "junk"
    not_a_head.mkdir()
    (not_a_head / "x.txt").write_text("x")
    with pytest.raises(TrainingError, match="not a head folder"):
        train_tiny(dataset, not_a_head)


def test_cuda_when_absent_is_a_clear_error(dataset, tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(TrainingError, match="--device cuda: no CUDA device is available"):
        train_tiny(dataset, tmp_path / "head", device="cuda")
    assert not (tmp_path / "head").exists()


def test_unknown_preset_is_refused_before_anything_is_written(dataset, tmp_path):
    with pytest.raises(TrainingError, match="--preset: no vae preset 'huge'"):
        train_tiny(dataset, tmp_path / "head", preset="huge")
    assert not (tmp_path / "head").exists()


class _Frozen(RegionModel):
    """A region model without the training hook."""

    plugin_name = "frozen"

    def decode_batch(self, z):
        raise AssertionError("not used")

    def encode(self, patch, vertices):
        raise AssertionError("not used")

    def _config(self):
        return {}

    def _tensors(self):
        return {}

    @classmethod
    def _from_saved(cls, config, tensors):
        return cls()


def test_a_plugin_without_the_training_hook_is_refused_before_anything_is_written(dataset, tmp_path):
    assert not _Frozen.is_trainable()
    with pytest.raises(TrainingError, match="plugin 'frozen' cannot be trained: .*_Frozen does not implement "
                                            "RegionModel.from_training"):
        train_region(dataset, "mouth", _Frozen, tmp_path / "head", progress=False)
    assert not (tmp_path / "head").exists()
    with pytest.raises(TrainingError, match="plugin 'frozen' cannot be trained"):
        _Frozen.from_training(None, None)  # the base class's default says the same


def test_options_a_plugin_does_not_take_are_warned_about_and_ignored(dataset, tmp_path, caplog):
    from facerig_plugins.pca import PCARegionModel

    assert PCARegionModel.presets == () and not PCARegionModel.trains_in_epochs
    with caplog.at_level("WARNING", logger="facerig.models.training"):
        summary = train_region(dataset, "mouth", "pca", tmp_path / "head", preset="cpu", epochs=3, progress=False)
    assert "plugin pca is fitted in one step: --preset and --epochs do not apply" in caplog.text
    assert summary["latent_dim"] == N_TRAIN - 1 and "preset" not in summary


def test_a_model_that_does_not_fit_the_region_is_not_written(dataset, tmp_path):
    from facerig_plugins.pca import PCARegionModel

    class Cropping(PCARegionModel):
        @classmethod
        def from_training(cls, data, ctx):
            return cls.fit(data.float_patches()[:, 1:], data.vertices, latent_dim=2)

    head = tmp_path / "head"
    with pytest.raises(TrainingError, match=r"the model's patch \(15, 24\) .* do not match the region's \(16, 24\)"):
        train_region(dataset, "mouth", Cropping, head, progress=False)
    assert not (head / "regions" / "mouth").exists()


def test_cli_parser_and_run(dataset, tmp_path, capsys):
    from facerig.cli.train import add_parser, run

    parser = argparse.ArgumentParser(prog="facerig")
    add_parser(parser.add_subparsers(dest="command"))
    head = tmp_path / "head"
    args = parser.parse_args(["train", str(dataset), "--region", "mouth", "--model", "vae", "--out", str(head),
                              "--preset", "tiny", "--epochs", "1", "--seed", "3", "--no-progress",
                              "--json", str(tmp_path / "s.json")])
    assert run(args) == 0
    out = capsys.readouterr().out
    assert "trained mouth with vae (preset tiny" in out and "s/step" in out
    assert json.loads((tmp_path / "s.json").read_text())["seed"] == 3
    bad = parser.parse_args(["train", str(tmp_path / "nothing"), "--region", "mouth", "--model", "vae",
                             "--out", str(head)])
    with pytest.raises(FacerigError, match="no such dataset folder"):
        run(bad)
    with pytest.raises(SystemExit):
        parser.parse_args(["train", str(dataset), "--region", "mouth", "--model", "vae", "--out", str(head),
                           "--epochs", "0"])


def test_cli_module_is_light():
    code = "import sys, facerig.cli.train; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_ddp_two_cpu_processes_on_gloo(dataset, tmp_path):
    script = tmp_path / "ddp_train.py"
    script.write_text(textwrap.dedent("""
        import json, sys
        from facerig.models.training import train_region
        s = train_region(sys.argv[1], "mouth", "vae", sys.argv[2], preset="tiny", epochs=2, progress=False)
        if s:
            s.pop("history")
            print("SUMMARY " + json.dumps(s))
    """))
    head = tmp_path / "head"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(script), str(dataset), str(head)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("SUMMARY ")]
    assert len(lines) == 1  # only rank 0 reports (and writes)
    summary = json.loads(lines[0][8:])
    assert summary["world_size"] == 2
    assert summary["steps_per_epoch"] == N_TRAIN // 2 // 4
    assert (head / "regions" / "mouth" / "model.safetensors").is_file()
    assert load_checkpoint(head / TRAIN_DIR / "mouth" / CHECKPOINT_FILE)[1]["world_size"] == 2
