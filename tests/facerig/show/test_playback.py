"""Clip playback on its own clock and concatenation at the best-matching frames (paper §6), on synthetic
tracks whose answers are known."""

import json

import numpy as np
import pytest

from facerig.show.playback import (
    ClipError,
    ClipVoice,
    LoadedClip,
    TransitionVoice,
    best_pair,
    load_clip,
    smoothstep,
)

DIMS = {"eyes": 2, "mouth": 2}
FPS = 10.0


def clip_of(name, eyes, mouth=None, fps=FPS):
    """A clip from per-frame eye latents (and mouth ones, default 0), frames 1/fps apart."""
    eyes = np.asarray(eyes, dtype=np.float64).reshape(len(eyes), -1)
    if eyes.shape[1] == 1:
        eyes = np.c_[eyes, np.zeros(len(eyes))]
    latents = {"eyes": eyes}
    if mouth is not None:
        m = np.asarray(mouth, dtype=np.float64).reshape(len(mouth), -1)
        latents["mouth"] = np.c_[m, np.zeros(len(m))] if m.shape[1] == 1 else m
    return LoadedClip(name, f"{name}.jsonl", np.arange(len(eyes)) / fps, latents)


def run(voice, seconds, dt=1 / FPS):
    """Advance ``voice`` frame by frame; its eyes' axis 0 after each step."""
    out = []
    for _ in range(round(seconds / dt)):
        voice.advance(dt, dt)
        out.append(float(voice.values()["eyes"][0]))
    return out


def test_sampling_interpolates_between_frames_and_across_the_loop_seam():
    c = clip_of("ramp", [0.0, 1.0, 2.0, 3.0])
    assert c.last == pytest.approx(0.3) and c.period == pytest.approx(0.4)
    assert c.sample(0.15, False, ["eyes"])["eyes"][0] == pytest.approx(1.5)
    assert c.sample(9.0, False, ["eyes"])["eyes"][0] == pytest.approx(3.0)  # once: holds the last frame
    assert c.sample(0.35, True, ["eyes"])["eyes"][0] == pytest.approx(1.5)  # seam: from 3 back towards 0
    assert c.sample(0.45, True, ["eyes"])["eyes"][0] == pytest.approx(0.5)  # second time round


def test_once_ends_on_its_last_frame_and_a_loop_comes_round():
    c = clip_of("ramp", [0.0, 1.0, 2.0, 3.0])
    once = ClipVoice(c, ["eyes"])
    assert run(once, 0.5) == pytest.approx([1, 2, 3, 3, 3])
    assert once.done
    looped = ClipVoice(c, ["eyes"], loop=True)
    assert run(looped, 0.9) == pytest.approx([1, 2, 3, 0, 1, 2, 3, 0, 1])
    assert not looped.done


@pytest.mark.parametrize("speed,expected", [(2.0, [2, 0, 2, 0]), (0.5, [0.5, 1, 1.5, 2]), (-1.0, [2, 1, 0, 0])])
def test_speed_scales_the_clip_clock_and_a_negative_one_plays_it_backwards(speed, expected):
    c = clip_of("ramp", [0.0, 1.0, 2.0, 3.0])
    v = ClipVoice(c, ["eyes"], speed=speed, loop=speed == 2.0)
    assert run(v, 0.4) == pytest.approx(expected)


def test_a_clip_plays_only_its_regions():
    c = clip_of("both", [1.0, 2.0], mouth=[5.0, 6.0])
    v = ClipVoice(c, ["eyes"])
    v.advance(0.1, 0.1)
    assert set(v.values()) == {"eyes"}


def test_best_pair_is_the_closest_and_the_earliest_of_equals():
    a = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [1.0, 1.0]])
    b = np.array([[5.0, 5.0], [1.1, 0.9], [1.0, 1.0]])
    assert best_pair(a, b) == (1, 2)  # exact match at a[1]/b[2]; a[3] matches as well but comes later


def test_concatenation_joins_at_the_known_best_pair_and_blends_in_latent_space():
    """A rises 0..9 over 1 s; B starts at 20 and passes 4 at its frame 3.  With A at 0.2 s (value 2) and a
    0.5 s window, A's reachable frames are values 2..7 and B's first frames 20, 12, 8, 4, 0, -4: the only
    exact match is A's 4 (0.2 s on) with B's frame 3.  A plays to 4, B starts from its frame 3 (0.3 s)."""
    a = clip_of("a", np.arange(10.0))
    b = clip_of("b", [20.0, 12.0, 8.0, 4.0, 0.0, -4.0, -8.0, -8.0, -8.0, -8.0])
    va = ClipVoice(a, ["eyes"])
    run(va, 0.2)
    vb = ClipVoice(b, ["eyes"])
    wait, start = vb.follow(va.restricted(["eyes"]), {}, window=0.5, blend_s=0.4)
    assert wait == pytest.approx(0.2) and start == pytest.approx(0.3)
    seen = run(vb, 0.8)
    # A carries on to 3, then 4: the join, where A and B's frame 3 agree.  Then a 0.4 s S-curve fade from A
    # (still moving: 5, 6, 7) to B (from its frame 4: 0, -4, -8), then B alone.
    w = [smoothstep(x) for x in (0.25, 0.5, 0.75)]
    assert seen[:2] == pytest.approx([3.0, 4.0])
    assert seen[2:5] == pytest.approx([(1 - w[0]) * 5 + w[0] * 0, (1 - w[1]) * 6 + w[1] * -4,
                                       (1 - w[2]) * 7 + w[2] * -8])
    assert seen[5:] == pytest.approx([-8.0, -8.0, -8.0])


def test_the_join_looks_around_a_loop_and_only_on_the_shared_regions():
    """A loops 0,1,2,3; B's eyes start at 3 then 1, its mouth is far away (not shared: ignored)."""
    a = clip_of("a", [0.0, 1.0, 2.0, 3.0])
    b = clip_of("b", [3.0, 1.0], mouth=[100.0, 100.0])
    va = ClipVoice(a, ["eyes"], loop=True)
    run(va, 0.3)  # at 3: next frames round the seam are 0, 1, 2
    vb = ClipVoice(b, ["eyes", "mouth"])
    wait, start = vb.follow(va.restricted(["eyes"]), {"mouth": np.zeros(2)}, window=0.35, blend_s=0.2)
    assert wait == 0.0 and start == 0.0  # A is at 3 right now and B's frame 0 is 3: join at once
    assert vb.values()["mouth"] == pytest.approx([0.0, 0.0])  # no source there: it fades in from the face
    vb.advance(0.1, 0.1)
    assert vb.values()["mouth"][0] == pytest.approx(100.0 * smoothstep(0.5))


def test_a_clip_starting_from_a_still_face_fades_in_from_it():
    c = clip_of("c", [2.0] * 10)
    v = ClipVoice(c, ["eyes"])
    assert v.follow(None, {"eyes": np.array([0.0, 0.0])}, window=0.5, blend_s=0.4) is None
    seen = run(v, 0.5)
    assert seen[0] == pytest.approx(2.0 * smoothstep(0.25)) and seen[-1] == pytest.approx(2.0)
    assert all(x <= y for x, y in zip(seen, seen[1:], strict=False))


def test_a_transition_moves_from_the_face_to_the_preset_and_stops_there():
    t = TransitionVoice("p", {"eyes": np.zeros(2)}, {"eyes": np.array([2.0, -2.0])}, 1.0)
    seen = []
    for _ in range(12):
        t.advance(0.0, 0.1)
        seen.append(float(t.values()["eyes"][0]))
    assert seen[4] == pytest.approx(2.0 * smoothstep(0.5)) and seen[-1] == 2.0 and t.done
    assert all(x <= y for x, y in zip(seen, seen[1:], strict=False))
    paused = TransitionVoice("p", {"eyes": np.zeros(2)}, {"eyes": np.ones(2)}, 1.0)
    paused.paused = True
    paused.advance(0.0, 5.0)
    assert paused.progress == 0.0


def test_loading_a_clip_file_and_what_is_refused(tmp_path):
    p = tmp_path / "a.jsonl"
    p.write_text("".join(json.dumps({"t": 1.0 + i / 10, "eyes": [i, 0], "mouth": [0, i], "nose": [1]}) + "\n"
                         for i in range(5)))
    c = load_clip("a", p, (), DIMS, 30.0)
    assert c.regions == ("eyes", "mouth")  # the head's regions only
    assert c.times[0] == 0.0 and c.last == pytest.approx(0.4)  # from its first frame
    assert load_clip("a", p, ["mouth"], DIMS, 30.0).regions == ("mouth",)
    (tmp_path / "m.csv").write_text("t,mouth.0,mouth.1\n0,1,2\n0.1,1,2\n")
    with pytest.raises(ClipError, match="no 'eyes' latents"):
        load_clip("m", tmp_path / "m.csv", ["eyes"], DIMS, 30.0)
    (tmp_path / "b.jsonl").write_text(json.dumps({"mouth": [1, 2, 3]}) + "\n")
    with pytest.raises(ClipError, match="3 latent axes"):
        load_clip("b", tmp_path / "b.jsonl", (), DIMS, 30.0)
    with pytest.raises(ClipError, match="none of the track's regions"):
        load_clip("a", p, (), {"lips": 2}, 30.0)
