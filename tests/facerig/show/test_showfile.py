"""show.toml: what it may say, the errors that name file and key, and preset saves that keep comments."""

import tomllib

import pytest

from facerig.show.showfile import (
    ShowFileError,
    atomic_write,
    check_name,
    parse_show_text,
    read_show_file,
    text_with_preset,
)

DIMS = {"eyes": 2, "mouth": 2}

GOOD = """\
# The show: comments stay when a preset is saved.
title = "Act one"

[settings]
preset_seconds = 0.5   # a recall with no time fades this long

[presets.neutral]      # the rest pose
eyes = [0.0, 0.0]
mouth = [0.0, 0.0]

[presets.wide]
eyes = [0, 3]          # ints are numbers too

[clips.blink]
file = "clips/blink.jsonl"
regions = ["eyes"]
next = "idle"

[clips.idle]
file = "clips/idle.csv"
loop = true

[[cues]]
number = 2
clip = "idle"

[[cues]]
number = "1.5"
name = "eyes wide"
preset = "wide"
seconds = 2

[[cues]]
number = 10
actions = [{ preset = "neutral" }, { clip = "blink", speed = 2.0 }]

[[cues]]
number = 11
clip_stop = true
"""


def parse(text):
    return parse_show_text(text, "show.toml", DIMS)


def test_a_good_show_file():
    show = parse(GOOD)
    assert show.title == "Act one" and show.settings.preset_seconds == 0.5
    assert show.presets["wide"] == {"eyes": (0.0, 3.0)}
    assert show.clips["blink"].regions == ("eyes",) and show.clips["blink"].next == "idle"
    assert show.clips["idle"].loop and show.clips["idle"].regions == ()
    assert [c.number for c in show.cues] == ["1.5", "2", "10", "11"]  # as decimals: 10 after 2
    assert show.cues[0].name == "eyes wide" and show.cues[0].actions[0].seconds == 2.0
    assert [a.kind for a in show.cues[2].actions] == ["preset", "clip"]
    assert show.cues[3].actions[0].kind == "clip_stop"
    from decimal import Decimal

    assert show.cue(Decimal("1.50").normalize()).number == "1.5"


def test_a_missing_file_is_an_empty_show(tmp_path):
    show = read_show_file(tmp_path / "nowhere" / "show.toml", DIMS)
    assert not show.presets and not show.clips and not show.cues


BAD = [
    ("[presets.smile]\nnose = [1, 2]\n", "presets.smile.nose: no region 'nose'"),
    ("[presets.smile]\neyes = [1, 2, 3]\n", "presets.smile.eyes: expected a list of 2 numbers"),
    ("[presets.smile]\neyes = [1, \"a\"]\n", "presets.smile.eyes: expected finite numbers"),
    ("[presets.smile]\neyes = [1, nan]\n", "presets.smile.eyes: expected finite numbers"),
    ("[presets.smile]\n", "presets.smile: a preset sets at least one region"),
    ("[presets.save]\neyes = [1, 2]\n", "presets.save: preset name 'save': a word of the OSC address space"),
    ("[presets.eyes]\neyes = [1, 2]\n", "presets.eyes: preset name 'eyes'"),
    ("[presets.\"a/b\"]\neyes = [1, 2]\n", "presets.a/b: preset name 'a/b': use letters"),
    ("[presets.\"..\"]\neyes = [1, 2]\n", "presets..."),
    ("[clips.walk]\nregions = [\"eyes\"]\n", "clips.walk.file: missing"),
    ("[clips.walk]\nfile = \"/etc/passwd\"\n", "clips.walk.file: a path inside the show folder"),
    ("[clips.walk]\nfile = \"../x.jsonl\"\n", "clips.walk.file: a path inside the show folder"),
    ("[clips.walk]\nfile = \"w.jsonl\"\nregions = [\"nose\"]\n", "clips.walk.regions: no region 'nose'"),
    ("[clips.walk]\nfile = \"w.jsonl\"\nspeed = 1e9\n", "clips.walk.speed"),
    ("[clips.walk]\nfile = \"w.jsonl\"\nnext = \"run\"\n", "clips.walk.next: no clip 'run'"),
    ("[clips.walk]\nfile = \"w.jsonl\"\nlop = true\n", "clips.walk.lop: unknown key"),
    ("[settings]\nfps = 0\n", "settings.fps: must be in (0, 1000]"),
    ("[settings]\nblend = 1\n", "settings.blend: unknown key"),
    ("[setting]\nfps = 30\n", "setting: unknown key"),
    ("[[cues]]\npreset = \"x\"\n", "cues[0].number: missing"),
    ("[[cues]]\nnumber = \"1a\"\nclip_stop = true\n", "cues[0].number: cue number '1a': not a decimal"),
    ("[[cues]]\nnumber = -1\nclip_stop = true\n", "cues[0].number: cue number '-1'"),
    ("[[cues]]\nnumber = 1\npreset = \"x\"\n", "cues[0].preset: no preset 'x'"),
    ("[[cues]]\nnumber = 1\nclip = \"x\"\n", "cues[0].clip: no clip 'x'"),
    ("[[cues]]\nnumber = 1\n", "cues[0]: a cue action needs exactly one of"),
    ("[[cues]]\nnumber = 1\nclip_stop = true\nseconds = 2\n", "cues[0].seconds"),
    ("[[cues]]\nnumber = 1\nclip_stop = true\n[[cues]]\nnumber = \"1.0\"\nclip_stop = true\n",
     "cues[1].number: cue 1.0 is already cue 1"),
    ("[[cues]]\nnumber = 1\nactions = []\n", "cues[0].actions: expected a non-empty list"),
    ("[[cues]]\nnumber = 1\nclip_stop = true\nactions = [{clip_stop = true}]\n", "cues[0].clip_stop: a cue has "
                                                                                "either actions"),
    ("[[cues]]\nnumber = 1\nactions = [{clip = \"x\"}]\n", "cues[0].actions[0].clip: no clip 'x'"),
    ("cues = 3\n", "cues: expected [[cues]] tables"),
    ("title = 3\n", "title: expected a string"),
    ("presets = [\n", "invalid TOML"),
]


@pytest.mark.parametrize("text,needle", BAD, ids=[n.split(":")[0] + str(i) for i, (_, n) in enumerate(BAD)])
def test_errors_name_the_file_and_the_key(text, needle):
    with pytest.raises(ShowFileError) as info:
        parse(text)
    message = str(info.value)
    assert message.startswith("show.toml: ") and needle in message, message
    assert "\n" not in message


@pytest.mark.parametrize("name", ["save", "play", "go", "cue", "eyes", "a/b", "a.b", "", "a b", "x" * 65, "..",
                                  "-a", 3])
def test_names_that_are_refused(name):
    with pytest.raises(ValueError):
        check_name(name, "preset", ["eyes", "mouth"])


def test_names_that_are_fine():
    for name in ("smile", "Smile_2", "take-3", "1"):
        assert check_name(name, "preset", ["eyes"]) == name
    assert check_name("save", "take", reserved=False) == "save"  # takes only refuse path characters


def test_saving_a_preset_keeps_every_comment_and_the_file_stays_valid():
    new = text_with_preset(GOOD, "grin", {"eyes": (0.25, -1.0), "mouth": (3.0, 0.5)})
    for line in GOOD.splitlines():
        assert line in new  # nothing the operator wrote is lost or reordered
    show = parse(new)
    assert show.presets["grin"] == {"eyes": (0.25, -1.0), "mouth": (3.0, 0.5)}
    assert show.presets["wide"] == {"eyes": (0.0, 3.0)}
    again = text_with_preset(new, "neutral", {"eyes": (1.0, 1.0), "mouth": (0.0, 0.0)})  # overwrite one
    assert "[presets.neutral]      # the rest pose" in again and "# the rest pose" in again
    assert parse(again).presets["neutral"]["eyes"] == (1.0, 1.0)
    assert parse(again).presets["grin"] == show.presets["grin"]


def test_a_preset_into_a_new_file_and_into_a_file_without_presets():
    new = text_with_preset(None, "a", {"eyes": (1.0, 2.0)})
    assert new.startswith("# facerig show file") and parse(new).presets == {"a": {"eyes": (1.0, 2.0)}}
    text = "# only cues here\n[[cues]]\nnumber = 1\nclip_stop = true\n"
    new = text_with_preset(text, "b", {"mouth": (0.5, 0.5)})
    assert "# only cues here" in new and parse(new).presets == {"b": {"mouth": (0.5, 0.5)}}
    assert len(parse(new).cues) == 1


def test_a_file_that_is_not_toml_is_not_overwritten_by_a_save():
    with pytest.raises(ValueError, match="not valid TOML"):
        text_with_preset("presets = [\n", "a", {"eyes": (1.0, 2.0)})
    with pytest.raises(ValueError, match="presets: not a table"):
        text_with_preset("presets = 3\n", "a", {"eyes": (1.0, 2.0)})


def test_atomic_write_replaces_the_whole_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "show.toml"
    p.write_text("old = 1\n")
    p.chmod(0o640)
    atomic_write(p, "new = 2\n")
    assert tomllib.loads(p.read_text()) == {"new": 2}
    assert p.stat().st_mode & 0o777 == 0o640  # the operator's permissions stay
    assert [q.name for q in tmp_path.iterdir()] == ["show.toml"]
