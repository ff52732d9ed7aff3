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
