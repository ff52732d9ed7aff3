"""Property tests of the files facerig reads from outside (issue 15 part 5): a show file, a parameter
track and a head.toml, each as random text or a real one damaged, give their value or one
FacerigError (a ConfigError, ShowFileError or TrackError naming the file), never anything else."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facerig.errors import FacerigError
from facerig.head import load_head
from facerig.show.showfile import parse_show_text
from facerig.tools import fuzz_targets
from facerig.wire.track import read_track

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
DIMS = {"eyes": 2, "mouth": 2}
_chars = st.characters(blacklist_categories=("Cs",))

SHOW = fuzz_targets.SHOW.decode()  # the campaign's seed: one show file for both


def _damaged(text: str) -> st.SearchStrategy[str]:
    """The text cut somewhere, with a few characters replaced."""
    def damage(cut: int, edits: list[tuple[int, str]]) -> str:
        t = list(text[: max(0, len(text) - cut)])
        for i, c in edits:
            if t:
                t[i % len(t)] = c
        return "".join(t)

    return st.builds(damage, st.integers(0, len(text)), st.lists(st.tuples(st.integers(0, 10_000),
                                                                             st.sampled_from('"[]=.,{}0-\nab')),
                                                                   max_size=4))


@FUZZ
@given(st.one_of(st.text(_chars, max_size=200), _damaged(SHOW)))
def test_a_show_file_parses_or_is_one_show_file_error(text):
    try:
        parse_show_text(text, "show.toml", DIMS)
    except FacerigError as exc:
        assert "show.toml" in str(exc)


TRACK = '{"t": 0.0, "eyes": [0.5, 1.0], "mouth": [0.0, 0.0]}\n{"t": 0.04, "eyes": [0.6, 1.1], "mouth": [0.1, 0.0]}\n'
CSV = "t,eyes.0,eyes.1,tracked\n0.0,0.5,1.0,1\n0.04,0.6,1.1,1\n"


@FUZZ
@given(st.sampled_from([".jsonl", ".csv"]), st.one_of(st.text(_chars, max_size=200), _damaged(TRACK), _damaged(CSV)))
def test_a_track_reads_or_is_one_track_error(suffix, text):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"t{suffix}"
        path.write_text(text, encoding="utf-8")
        try:
            track = read_track(path)
        except FacerigError as exc:
            assert str(path) in str(exc)
            return
        assert len(track) >= 1


@FUZZ
@given(st.data())
def test_a_head_toml_loads_or_is_one_config_error(synthetic_head, data):
    original = (synthetic_head / "head.toml").read_text()
    text = data.draw(st.one_of(st.text(_chars, max_size=120), _damaged(original)))
    with tempfile.TemporaryDirectory() as tmp:
        head = Path(tmp) / "h"
        shutil.copytree(synthetic_head, head)
        (head / "head.toml").write_text(text, encoding="utf-8")
        try:
            load_head(head)
        except FacerigError as exc:
            assert "head.toml" in str(exc) or str(head) in str(exc)


def _folder_bytes(plugin: str) -> st.SearchStrategy[bytes]:
    """The campaign's model-folder input: ``c`` + a config.json or ``m`` + a model.safetensors, each random
    or the shipped one cut and with bytes flipped."""
    seeds = fuzz_targets.TARGETS[f"model_{plugin}"].seeds()

    def damage(seed: bytes, cut: int, flips: list[tuple[int, int]]) -> bytes:
        b = bytearray(seed[: max(1, len(seed) - cut)])
        for i, v in flips:
            if len(b) > 1:
                b[1 + i % (len(b) - 1)] = v
        return bytes(b)

    return st.one_of(st.builds(lambda k, b: k + b, st.sampled_from([b"c", b"m"]), st.binary(max_size=300)),
                     st.builds(damage, st.sampled_from(seeds), st.integers(0, 4000),
                               st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=4)))


_model_folder_inputs: dict[str, object] = {}


def _model_target(plugin: str):
    """One loader per plugin for the module (copying the folder once): the campaign's own target."""
    if plugin not in _model_folder_inputs:
        _model_folder_inputs[plugin] = fuzz_targets.TARGETS[f"model_{plugin}"].make(Path(tempfile.mkdtemp()))
    return _model_folder_inputs[plugin]


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["pca", "vae"]).flatmap(lambda p: st.tuples(st.just(p), _folder_bytes(p))))
def test_a_model_folder_loads_and_decodes_or_is_one_plugin_error(case):
    """A region model folder whose config.json or safetensors is random or damaged: the plugin's load
    gives a model that decodes to its declared shapes, or one FacerigError; never another exception."""
    plugin, data = case
    _model_target(plugin)(data)


def _mapping_with_kernel() -> str:
    """A small fitted mapping with a kernel, as facerig map writes it: the seed the damage starts from."""
    import json

    import numpy as np

    from facerig.wire import arkit
    from facerig.wire.arkit_map import fit_mapping

    t = np.linspace(0, 6 * np.pi, 40)
    c = np.zeros((40, arkit.COUNT))
    c[:, arkit.index("jawOpen")] = 0.5 + 0.45 * np.sin(t)
    c[:, arkit.index("eyeBlinkLeft")] = 0.5 + 0.45 * np.sin(1.7 * t)
    z = np.stack([np.sin(3 * c[:, arkit.index("jawOpen")]), c[:, arkit.index("eyeBlinkLeft")] ** 2], 1)
    m = fit_mapping(c, {"mouth": z}, inputs={"mouth": ["jawOpen", "eyeBlinkLeft"]}, kernel=True)
    assert m.regions["mouth"].kernel is not None
    return json.dumps(m.to_json())


MAPPING = _mapping_with_kernel()


@FUZZ
@given(st.one_of(st.text(_chars, max_size=200), _damaged(MAPPING)))
def test_an_arkit_mapping_loads_and_maps_or_is_one_error_naming_the_file(text):
    import numpy as np

    from facerig.wire.arkit_map import load_mapping

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "arkit_mapping.json"
        path.write_text(text, encoding="utf-8")
        try:
            mapping = load_mapping(path, {"mouth": 2})
        except FacerigError as exc:
            assert str(path) in str(exc)
            return
        z = mapping.to_latents(np.full(52, 0.5))
        assert all(np.isfinite(v).all() for v in z.values())
