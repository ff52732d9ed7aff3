"""The model campaign (``python -m facerig.models.campaign``): clips and datasets, train -> eval -> table on
a tiny synthetic dataset, what a second run skips and redoes, resuming an interrupted training, the
verdicts and the exit status."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from facerig.errors import FacerigError
from facerig.models import campaign
from facerig.region_model import TrainingError
from synthetic_dataset import make_dataset

TEX = 64  # synthetic_dataset's texture size


def _finished(root: Path) -> Path:
    """A synthetic dataset with the report facerig prepare writes last."""
    make_dataset(root)
    (root / "report.json").write_text("{}\n")
    return root


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """One campaign over a folder of one dataset, all three models (the VAE: tiny, one epoch)."""
    root = tmp_path_factory.mktemp("campaign")
    _finished(root / "data" / "clip_d1")
    out = root / "out"
    argv = [str(root / "data"), "--out", str(out), "--texture-size", str(TEX), "--preset", "tiny", "--epochs", "1"]
    code = campaign.main(argv)
    return root, out, argv, code


def test_a_campaign_trains_every_model_evaluates_and_writes_the_tables(ran):
    _, out, _, code = ran
    assert code == 0
    report = json.loads((out / "campaign.json").read_text())
    assert report["settings"]["epochs"] == 1 and report["settings"]["preset"] == "tiny"
    (row,) = report["clips"]
    assert row["clip"] == "clip_d1" and row["frames"] == 20 and row["texture_size"] == TEX
    mouth = row["regions"]["mouth"]
    assert set(mouth["models"]) == {"pca", "gplvm", "vae"}
    for m in mouth["models"].values():
        assert set(m["texture_mae"]) == {"train", "val"} and m["texture_mae"]["val"] is not None
        assert m["sharpness"]["val"] is not None and m["interpolation_score"] is not None
        assert m["training_seconds"] is not None and m["training_seconds"] >= 0
    assert mouth["models"]["vae"]["epochs"] == 1 and mouth["models"]["vae"]["preset"] == "tiny"
    assert mouth["judged"] is False and "frames" in mouth["not_judged_because"]  # 20 frames < 150
    assert set(mouth["checks"]) == {"vae_vs_pca", "vae_vs_mean_patch", "sharper_than_pca_and_gplvm",
                                    "interpolates_better_than_pca", "no_step_spike"}
    spike = mouth["models"]["vae"]["max_step_over_median"]
    assert spike >= 1 and mouth["checks"]["no_step_spike"]["value"] == spike  # from the training summary
    assert all(c["pass"] in (True, False) for c in mouth["checks"].values())
    blended = {m: mouth["models"][m]["blended_mae"]["val"] for m in ("vae", "pca")}
    assert mouth["reported"]["vae_vs_pca_blended"] == pytest.approx(blended["vae"] / blended["pca"])
    nearest = mouth["models"]["pca"]["nearest_training_mae"]["val"]
    assert nearest > 0 and mouth["models"]["vae"]["nearest_training_mae"]["val"] == nearest  # the data's, not a model's
    assert mouth["reported"]["nearest_training_vs_pca"] == pytest.approx(nearest / mouth["models"]["pca"]["texture_mae"]["val"])
    md = (out / "campaign.md").read_text()
    assert "## Metrics" in md and "## Verdicts" in md and "| clip_d1 | 20 | mouth | vae-2D |" in md
    assert "(clip_d1/figures/sharpness.png)" in md and "interpolation_nearest_mouth" in md
    for model in campaign.MODELS:
        assert json.loads((out / "clip_d1" / "eval" / f"{model}.json").read_text())["mouth"]["model"] == model
    assert (out / "clip_d1" / "figures" / "sharpness.png").is_file()
    # the checks per region, as numbers drawn (no patch of the data in it)
    assert (out / "campaign.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "(campaign.png)" in md
    log = (out / "campaign.log").read_text()
    assert "mouth: train vae" in log and "eval vae" in log and "epoch 1:" in log  # the VAE's per-epoch losses


def test_a_second_run_skips_what_is_done_and_redoes_what_changed(ran, monkeypatch):
    root, out, argv, _ = ran
    trained, evaluated = [], []
    real_train, real_eval = campaign.training.train_region, __import__(
        "facerig.models.evaluation", fromlist=["evaluate"]).evaluate

    def train(dataset, region, model, head, **kw):
        trained.append((model, region, kw))
        return real_train(dataset, region, model, head, **kw)

    def evaluate(head, dataset, **kw):
        evaluated.append(Path(head).name)
        return real_eval(head, dataset, **kw)

    monkeypatch.setattr(campaign.training, "train_region", train)
    monkeypatch.setattr("facerig.models.evaluation.evaluate", evaluate)
    before = (out / "clip_d1" / "eval" / "pca.json").stat().st_mtime_ns
    assert campaign.main(argv) == 0
    assert trained == [] and evaluated == []  # every model, eval and figure is current
    assert (out / "clip_d1" / "eval" / "pca.json").stat().st_mtime_ns == before
    # Other VAE epochs: the VAE alone is trained again (afresh: the finished run is not resumed) and evaluated.
    assert campaign.main([*argv[:-1], "2"]) == 0
    assert [(m, r, kw["epochs"], kw["resume"]) for m, r, kw in trained] == [("vae", "mouth", 2, False)]
    assert evaluated == ["vae"]
    assert json.loads((out / "campaign.json").read_text())["clips"][0]["regions"]["mouth"]["models"]["vae"][
        "epochs"] == 2


def test_an_interrupted_training_is_resumed_and_one_that_cannot_be_starts_afresh(tmp_path, monkeypatch):
    st = campaign.Settings(out=tmp_path / "out", texture_size=TEX, preset="tiny", epochs=3)
    clip = campaign.Clip("c", None)
    head = st.out / "c" / "heads" / "vae"
    ckpt = head / campaign.training.TRAIN_DIR / "mouth" / campaign.training.CHECKPOINT_FILE
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"checkpoint")
    started = st.out / "c" / "train" / "vae_mouth.started.json"
    started.parent.mkdir(parents=True)
    started.write_text(json.dumps({"options": {"preset": "tiny", "epochs": 2}}))  # the run that was cut off
    calls = []

    def train(dataset, region, model, head, resume, **kw):
        calls.append(resume)
        return {"seconds": 1.0, "latent_dim": 2, "resumed_from_epoch": 1 if resume else 0}

    monkeypatch.setattr(campaign.training, "train_region", train)
    record = campaign.train(clip, tmp_path, "vae", "mouth", st)
    assert calls == [True] and record["options"] == {"preset": "tiny", "epochs": 3}
    assert not started.exists() and (st.out / "c" / "train" / "vae_mouth.json").is_file()

    # A checkpoint of another preset is not resumed; one the plugin refuses is started afresh.
    (st.out / "c" / "train" / "vae_mouth.json").unlink()
    started.write_text(json.dumps({"options": {"preset": "cpu", "epochs": 3}}))
    calls.clear()
    campaign.train(clip, tmp_path, "vae", "mouth", st)
    assert calls == [False]

    def refuses(dataset, region, model, head, resume, **kw):
        calls.append(resume)
        if resume:
            raise TrainingError("the checkpoint has 5 epochs already")
        return {"seconds": 1.0}

    (st.out / "c" / "train" / "vae_mouth.json").unlink()
    started.write_text(json.dumps({"options": {"preset": "tiny", "epochs": 5}}))
    calls.clear()
    monkeypatch.setattr(campaign.training, "train_region", refuses)
    campaign.train(clip, tmp_path, "vae", "mouth", st)
    assert calls == [True, False]


def test_clips_are_picked_by_name_and_datasets_reused(tmp_path, monkeypatch):
    videos = tmp_path / "videos"
    videos.mkdir()
    for name in ("liveportrait_d1", "liveportrait_d2"):
        (videos / f"{name}.mp4").write_bytes(b"")  # never read: the dataset is reused
    assert [c.name for c in campaign.find_clips(videos)] == ["liveportrait_d1", "liveportrait_d2"]
    assert [c.name for c in campaign.find_clips(videos, ["d2"])] == ["liveportrait_d2"]
    with pytest.raises(FacerigError, match="no clip d9"):
        campaign.find_clips(videos, ["d9"])
    with pytest.raises(FacerigError, match="no .mp4 clips and no prepared datasets"):
        campaign.find_clips(tmp_path / "nowhere")

    reuse = tmp_path / "prepared"
    _finished(reuse / "d1")
    clip = campaign.find_clips(videos, ["d1"])[0]
    prepared = []

    class FakePrepare:
        def __init__(self, videos, out, options, progress):
            prepared.append((videos, Path(out), options.texture_size))

        def run(self):
            return {"frames_tracked": 1, "frames_total": 1, "train_frames": 1, "val_frames": 0}

    monkeypatch.setattr("facerig.capture.prepare.PrepareRun", FakePrepare)
    st = campaign.Settings(out=tmp_path / "out", texture_size=TEX, datasets=reuse)
    assert campaign.prepare(clip, st) == reuse / "d1" and prepared == []
    # At another texture size the dataset is not reused: the clip is prepared into OUT/CLIP/dataset.
    st = campaign.Settings(out=tmp_path / "out", texture_size=2 * TEX, datasets=reuse)
    assert campaign.prepare(clip, st) == tmp_path / "out" / "liveportrait_d1" / "dataset"
    assert prepared == [([videos / "liveportrait_d1.mp4"], tmp_path / "out" / "liveportrait_d1" / "dataset", 2 * TEX)]
    # A dataset given as FOLDER must match.
    with pytest.raises(FacerigError, match="texture 64, not 128"):
        campaign.prepare(campaign.Clip("d1", None, reuse / "d1"), st)


def test_verdicts_and_what_is_judged():
    def model(mae, sharp, interp, spike=None):
        return {"texture_mae": {"train": mae, "val": mae}, "sharpness_score": {"train": sharp, "val": sharp},
                "interpolation_score": interp, "max_step_over_median": spike}

    good = campaign.verdicts({"vae": model(0.020, 0.05, 0.010, 4.3), "pca": model(0.018, 0.10, 0.020),
                              "gplvm": model(0.030, 0.20, 0.015)}, mean_val=0.030)
    assert good["vae_vs_pca"]["value"] == pytest.approx(0.020 / 0.018) and good["vae_vs_pca"]["pass"]
    assert good["vae_vs_mean_patch"]["value"] == pytest.approx(2 / 3) and good["vae_vs_mean_patch"]["pass"]
    assert good["sharper_than_pca_and_gplvm"]["pass"] and good["interpolates_better_than_pca"]["pass"]
    assert good["no_step_spike"] == {"value": 4.3, "limit": 10.0, "pass": True}
    bad = campaign.verdicts({"vae": model(0.040, 0.15, 0.030, 10.5), "pca": model(0.018, 0.10, 0.020),
                             "gplvm": model(0.030, 0.20, 0.015)}, mean_val=0.045)
    assert [c["pass"] for c in bad.values()] == [False, False, False, False, False]
    missing = campaign.verdicts({"vae": model(0.02, 0.1, 0.01)}, mean_val=None)
    assert all(c["pass"] is None for c in missing.values())


def test_min_vae_gain_sets_the_exit_status(ran, tmp_path, capsys):
    root, out, argv, _ = ran
    copy = tmp_path / "out"
    shutil.copytree(out, copy)  # everything is done: only the verdict runs
    report = json.loads((copy / "campaign.json").read_text())
    epochs = str(report["settings"]["epochs"])  # as trained last (the test above may have changed it)
    base = [argv[0], "--out", str(copy), "--texture-size", str(TEX), "--preset", "tiny", "--epochs", epochs]
    # A VAE that halves the mean patch's error (its eval edited: newer than the model, so it is taken as is).
    path = copy / "clip_d1" / "eval" / "vae.json"
    res = json.loads(path.read_text())
    res["mouth"]["texture_mae"]["val"] = 0.5 * res["mouth"]["mean_patch_mae"]["val"]
    path.write_text(json.dumps(res))
    assert campaign.main([*base, "--min-vae-gain", "0.4"]) == 0
    assert "beats the mean patch's" in capsys.readouterr().err
    assert campaign.main([*base, "--min-vae-gain", "0.6"]) == 1
    assert "does not beat the mean patch's" in capsys.readouterr().err


def test_the_verdicts_figure_draws_what_is_missing_as_gaps_and_nothing_for_failed_clips(tmp_path):
    checks = campaign.verdicts({"vae": {"texture_mae": {"val": 0.02}}}, mean_val=None)  # all values None but one
    region = {"judged": False, "checks": checks, "reported": {"nearest_training_vs_pca": None}}
    rows = [{"clip": "clip_d1", "regions": {"mouth": region}}, {"clip": "clip_d2", "error": "no face"}]
    assert campaign.verdicts_figure(rows, tmp_path / "a.png") == tmp_path / "a.png"
    assert (tmp_path / "a.png").stat().st_size > 1000
    assert campaign.verdicts_figure(rows[1:], tmp_path / "b.png") is None and not (tmp_path / "b.png").exists()
