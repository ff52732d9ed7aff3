"""The region-model contract: what every registered region model must do, checked the same way for each.

:class:`RegionModelContract` is a reusable base (as diffusers' model tester mixins are): a test class per
plugin subclasses it, names the entry point and, where the plugin needs them, its training options and
tolerances.  Each class trains its plugin once through the real command (``python -m facerig train``, a
subprocess) on a small synthetic dataset, loads the result the way the server does, and checks it:
shapes and dtypes, bounds of at least -4..+4, whitened latents (for models that declare ``whitened``),
batched decode equal to single decodes, determinism, the save/load round trip, the declared hooks'
defaults, a light plugin import, and (for models trained in epochs) that --resume continues exactly.

The plugins: the built-in ``pca``, ``gplvm`` and ``vae`` (tiny preset, 2 epochs), and ``fake_linear``, a
small third-party model installed through the committed fake distribution in tests/fixtures/fake_site
(its dist-info registers the entry point; the subprocess finds it on PYTHONPATH).  A test checks that
every installed region model has a class here.  What is specific to one plugin stays in its own file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from safetensors.numpy import load_file

from facerig.head import load_head
from facerig.region_model import CONFIG_FILE, WEIGHTS_FILE, RegionModel
from facerig.registry import REGIONS, Registry, load_region_models
from synthetic_dataset import N_TRAIN, N_VAL, ROI, make_dataset

FAKE_SITE = Path(__file__).parents[1] / "fixtures" / "fake_site"
HEAVY = ("torch", "scipy", "matplotlib", "moderngl", "zmq")  # what listing plugins must not import


@pytest.fixture(scope="module")
def registry():
    """The installed plugins plus the fake distribution's: on sys.path while this file runs, its dist-info
    is found like any installed one's."""
    sys.path.insert(0, str(FAKE_SITE))
    reg = Registry()
    assert "fake_linear" in reg.names(REGIONS)
    yield reg
    sys.path.remove(str(FAKE_SITE))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("contract") / "ds")


def _env(third_party: bool) -> dict[str, str]:
    env = dict(os.environ)
    if third_party:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(FAKE_SITE), env.get("PYTHONPATH", "")) if p)
    return env


def facerig_cli(args: list[str], third_party: bool = False) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "facerig", *args], capture_output=True, text=True,
                          env=_env(third_party), timeout=600)


@dataclasses.dataclass
class Trained:
    """One plugin trained through the command line into a fresh head."""

    cls: type[RegionModel]
    head: Path
    summary: dict[str, Any]
    model: RegionModel
    patches: np.ndarray  # the training frames, float32 in [0, 1]
    vertices: np.ndarray


class RegionModelContract:
    """Checks that hold for every region model.  Subclass it as ``Test<Plugin>Contract`` and set ``plugin``."""

    plugin: ClassVar[str]  # the facerig.regions entry-point name
    train_args: ClassVar[tuple[str, ...]] = ()  # extra `facerig train` flags (keep the run to seconds)
    third_party: ClassVar[bool] = False  # installed through tests/fixtures/fake_site
    batch_atol: ClassVar[float] = 0.0  # batched vs single decodes; 0 = bit for bit
    whitening_atol: ClassVar[float] = 1e-3  # latent mean and covariance against 0 and the identity
    resume_epochs: ClassVar[tuple[int, int]] = (1, 2)  # train this many, then resume to that many
    resume_args: ClassVar[dict[str, Any]] = {}  # train_region keywords for the resume check
    resume_tolerance: ClassVar[tuple[float, float]] = (0.0, 0.0)  # (rtol, atol), resumed vs uninterrupted

    def training_latents(self, trained: Trained) -> np.ndarray:
        """The latents of the training frames as the model defines them (default: encoded)."""
        return trained.model.encode_batch(trained.patches, trained.vertices)

    # -- the one training run, through the command line ----------------------------------------------
    @pytest.fixture(scope="class")
    def trained(self, registry, dataset, tmp_path_factory) -> Trained:
        from facerig.capture.dataset import load_region_frames

        head = tmp_path_factory.mktemp(f"contract-{self.plugin}") / "head"
        summary_file = head.parent / "summary.json"
        res = facerig_cli(["train", str(dataset), "--region", "mouth", "--model", self.plugin, "--out", str(head),
                           "--no-progress", "--json", str(summary_file), *self.train_args], self.third_party)
        assert res.returncode == 0, f"facerig train --model {self.plugin} failed:\n{res.stderr[-3000:]}"
        model = load_region_models(load_head(head), registry)["mouth"]
        frames = load_region_frames(dataset, "mouth", "train")
        return Trained(registry.get(REGIONS, self.plugin), head, json.loads(summary_file.read_text()), model,
                       frames["patches"].astype(np.float32) / 255.0, frames["vertices"])

    def latents(self, model: RegionModel, n: int = 5, seed: int = 0) -> np.ndarray:
        """``n`` latents spread over the preview box -4..+4, corners included."""
        rng = np.random.default_rng(seed)
        z = rng.uniform(-4.0, 4.0, size=(n, model.latent_dim)).astype(np.float32)
        z[0], z[-1] = -4.0, 4.0
        return z

    # -- registration and declarations ---------------------------------------------------------------
    def test_registered_as_a_trainable_region_model(self, trained):
        cls = trained.cls
        assert isinstance(cls, type) and issubclass(cls, RegionModel)
        assert cls.plugin_name == self.plugin
        assert cls.is_trainable()
        assert isinstance(cls.presets, tuple) and all(isinstance(p, str) for p in cls.presets)
        for flag in (cls.whitened, cls.trains_in_epochs, cls.distributed_training):
            assert isinstance(flag, bool)
        assert type(trained.model) is cls

    def test_trains_through_the_cli_into_the_head(self, trained):
        spec = load_head(trained.head).region("mouth")
        assert (spec.plugin, spec.path, spec.roi) == (self.plugin, "regions/mouth", ROI)
        folder = trained.head / "regions" / "mouth"
        assert {CONFIG_FILE, WEIGHTS_FILE} <= {p.name for p in folder.iterdir()}
        s = trained.summary
        assert (s["region"], s["plugin"], s["model"]) == ("mouth", self.plugin, str(folder))
        assert s["latent_dim"] == trained.model.latent_dim
        assert (s["train_frames"], s["val_frames"]) == (N_TRAIN, N_VAL)
        for split in ("train", "val"):
            m = s["metrics"][split]
            assert 0 <= m["texture_mae"] < 0.5 and 0 <= m["geometry_mad_m"] < 0.1, (split, m)

    # -- the model ------------------------------------------------------------------------------------
    def test_shapes_and_dtypes(self, trained):
        model = trained.model
        h, w = model.patch_shape
        assert (h, w) == (ROI[3], ROI[2]) and model.vertex_count == trained.vertices.shape[1]
        assert isinstance(model.latent_dim, int) and model.latent_dim >= 1
        z = self.latents(model)
        patches, verts = model.decode_batch(z)
        assert patches.shape == (len(z), h, w, 3) and patches.dtype == np.float32
        assert verts.shape == (len(z), model.vertex_count, 3) and verts.dtype == np.float32
        assert patches.min() >= 0.0 and patches.max() <= 1.0 and np.all(np.isfinite(verts))
        p, v = model.decode(z[1])
        assert p.shape == (h, w, 3) and v.shape == (model.vertex_count, 3)
        one = model.encode(trained.patches[0], trained.vertices[0])
        assert one.shape == (model.latent_dim,) and one.dtype == np.float32
        many = model.encode_batch(trained.patches[:3], trained.vertices[:3])
        assert many.shape == (3, model.latent_dim) and many.dtype == np.float32

    def test_bounds_cover_the_preview_range(self, trained):
        bounds = np.asarray(trained.model.latent_bounds)
        assert bounds.shape == (trained.model.latent_dim, 2)
        assert np.all(bounds[:, 0] <= -4.0) and np.all(bounds[:, 1] >= 4.0)
        z = np.float32([[40.0] * trained.model.latent_dim])
        np.testing.assert_array_equal(trained.model.clamp(z), bounds[:, 1][None].astype(np.float32))

    def test_latents_are_whitened_over_the_training_frames(self, trained):
        if not trained.cls.whitened:
            pytest.skip(f"{self.plugin} does not declare whitened latents")
        z = np.asarray(self.training_latents(trained), np.float64)
        assert len(z) == N_TRAIN
        np.testing.assert_allclose(z.mean(0), 0.0, atol=self.whitening_atol)
        np.testing.assert_allclose(np.cov(z, rowvar=False, bias=True).reshape(z.shape[1], z.shape[1]),
                                   np.eye(z.shape[1]), atol=self.whitening_atol)

    def test_batched_decode_equals_single_decodes(self, trained):
        model = trained.model
        z = self.latents(model, n=6, seed=1)
        patches, verts = model.decode_batch(z)
        for i in range(len(z)):
            p, v = model.decode(z[i])
            np.testing.assert_allclose(p, patches[i], rtol=0, atol=self.batch_atol)
            np.testing.assert_allclose(v, verts[i], rtol=0, atol=self.batch_atol)

    def test_same_input_same_output(self, trained):
        model = trained.model
        z = self.latents(model, seed=2)
        for a, b in zip(model.decode_batch(z), model.decode_batch(z), strict=True):
            np.testing.assert_array_equal(a, b)
        first = model.encode_batch(trained.patches[:4], trained.vertices[:4])
        np.testing.assert_array_equal(first, model.encode_batch(trained.patches[:4], trained.vertices[:4]))

    def test_save_load_round_trip_is_exact(self, trained, tmp_path):
        model = trained.model
        folder = model.save(tmp_path / "saved")
        config = json.loads((folder / CONFIG_FILE).read_text())
        assert config["plugin"] == self.plugin and config["class_name"] == type(model).__name__
        assert config["latent_dim"] == model.latent_dim and config["patch_shape"] == list(model.patch_shape)
        loaded = trained.cls.load(folder)
        z = self.latents(model, seed=3)
        for a, b in zip(model.decode_batch(z), loaded.decode_batch(z), strict=True):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(model.encode_batch(trained.patches[:4], trained.vertices[:4]),
                                      loaded.encode_batch(trained.patches[:4], trained.vertices[:4]))
        again = loaded.save(tmp_path / "again")
        first, second = load_file(str(folder / WEIGHTS_FILE)), load_file(str(again / WEIGHTS_FILE))
        assert set(first) == set(second)
        for key in first:
            np.testing.assert_array_equal(first[key], second[key], err_msg=key)

    def test_declared_hooks(self, trained):
        """``to`` returns the model; ``reduced_precision`` is None or a context in which decode still works."""
        model = trained.model
        assert model.to("cpu") is model
        z = self.latents(model, seed=4)
        exact = model.decode_batch(z)
        low = model.reduced_precision("cpu")
        if low is None:
            return
        assert isinstance(low, AbstractContextManager)
        with low:
            patches, verts = model.decode_batch(z)
        assert patches.shape == exact[0].shape and verts.shape == exact[1].shape
        assert float(np.abs(patches - exact[0]).mean()) < 0.05

    def test_plugin_module_imports_light(self, trained):
        module = trained.cls.__module__
        code = (f"import sys, importlib; importlib.import_module({module!r}); "
                f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                             env=_env(self.third_party))
        assert res.returncode == 0, res.stderr
        assert res.stdout.strip() == "[]", f"importing {module} pulled {res.stdout.strip()}"

    def test_resume_continues_like_an_uninterrupted_run(self, trained, registry, dataset, tmp_path):
        if not trained.cls.trains_in_epochs:
            pytest.skip(f"{self.plugin} is fitted in one step")
        from facerig.models.training import train_region

        first, total = self.resume_epochs

        def run(head: Path, epochs: int, resume: bool = False) -> Path:
            train_region(dataset, "mouth", self.plugin, head, epochs=epochs, resume=resume, progress=False,
                         registry=registry, **({} if resume else self.resume_args))
            return head / "regions" / "mouth" / WEIGHTS_FILE

        straight = load_file(str(run(tmp_path / "straight", total)))
        run(tmp_path / "resumed", first)
        resumed = load_file(str(run(tmp_path / "resumed", total, resume=True)))
        assert set(straight) == set(resumed)
        for key in straight:
            rtol, atol = self.resume_tolerance
            np.testing.assert_allclose(resumed[key], straight[key], rtol=rtol, atol=atol, err_msg=key)


# -- the plugins ----------------------------------------------------------------------------------------------
class TestPCAContract(RegionModelContract):
    plugin = "pca"


class TestGPLVMContract(RegionModelContract):
    plugin = "gplvm"
    batch_atol = 1e-5  # matrix products over batches of different sizes may round differently (float32 ulp at
    #                    the vertices' ~50 mesh units is 4e-6; measured 0 here)

    def training_latents(self, trained: Trained) -> np.ndarray:
        # The GP's own latents of its training frames: encoding optimises a reconstruction error, which
        # lands near them, not on them.
        return trained.model.training_latents


class TestVAEContract(RegionModelContract):
    plugin = "vae"
    train_args = ("--preset", "tiny", "--epochs", "2")
    batch_atol = 1e-6  # convolutions over batches of different sizes round differently (measured 6e-8)
    resume_args = {"preset": "tiny"}
    resume_tolerance = (1e-5, 1e-6)


class TestThirdPartyContract(RegionModelContract):
    plugin = "fake_linear"
    third_party = True
    train_args = ("--preset", "quick")
    resume_epochs = (2, 4)


def test_every_installed_region_model_has_a_contract_class():
    covered = {c.plugin for c in RegionModelContract.__subclasses__()}
    installed = {i.name for i in Registry().all()
                 if i.group == REGIONS and i.ok and i.distribution != "facerig-fake-plugins"}
    assert {"pca", "gplvm", "vae"} <= installed <= covered
    assert "fake_linear" in covered  # a model from another distribution goes through the same checks


def test_a_model_without_the_training_hook_is_one_clear_line_through_the_cli(dataset, tmp_path):
    head = tmp_path / "head"
    res = facerig_cli(["train", str(dataset), "--region", "mouth", "--model", "fake_region", "--out", str(head)],
                      third_party=True)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines()[-1] == (
        "facerig train: error: plugin 'fake_region' cannot be trained: facerig_fake_plugins.FakeRegion does not "
        "implement RegionModel.from_training")
    assert not head.exists()
