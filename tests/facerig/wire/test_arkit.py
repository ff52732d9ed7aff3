"""ARKit names and spellings, the coefficient <-> latent mapping (default, file, fit), the head pose's
conventions, the VMC frame encoder and the Live Link Face packet."""

import json
import struct

import numpy as np
import pytest
from avatar_bus import unity_euler

from facerig.errors import FacerigError
from facerig.wire import arkit, livelink, osc, pose, vmc
from facerig.wire import arkit_map as am

DIMS = {"eyes": 2, "mouth": 2}


def coeffs(**values):
    c = np.zeros(arkit.COUNT)
    for name, v in values.items():
        c[arkit.index(name)] = v
    return c


# -- names ----------------------------------------------------------------------------------------------
def test_the_52_names_in_spec_order_and_their_three_spellings():
    assert arkit.COUNT == 52 and len(set(arkit.NAMES)) == 52
    assert arkit.NAMES[0] == "eyeBlinkLeft" and arkit.NAMES[17] == "jawOpen" and arkit.NAMES[51] == "tongueOut"
    assert arkit.NAMES[24] == "mouthSmileRight" and arkit.NAMES[43] == "browInnerUp"
    assert arkit.spell(0, "UpperCamel") == "EyeBlinkLeft" and arkit.spell(23, "raw") == "mouthSmile_L"
    # Whole-part moves keep Left/Right in ARKit's own strings.
    assert [arkit.spell(i, "raw") for i in (15, 16, 21, 22)] == ["jawLeft", "jawRight", "mouthLeft", "mouthRight"]
    assert arkit.spell(44, "raw") == "browOuterUp_L" and arkit.spell(50, "raw") == "noseSneer_R"
    for spelling in arkit.SPELLINGS:
        assert [arkit.index(n) for n in arkit.names(spelling)] == list(range(52))
    assert arkit.index("EYEBLINK_l") == 0 and arkit.index("mouthsmileright") == 24  # case ignored
    assert arkit.index("Blink") is None and arkit.index("eyeBlink") is None
    with pytest.raises(ValueError, match="spelling"):
        arkit.spell(0, "snake_case")


def test_vrm_presets_map_onto_arkit_coefficients():
    assert arkit.preset("Blink_L") == "blink_l" and arkit.preset("aa") == "a" and arkit.preset("Joy") == "joy"
    assert arkit.preset("MyCustomClip") is None
    c = arkit.preset_coefficients({"blink": 1.0, "a": 0.5})
    assert c[arkit.index("eyeBlinkLeft")] == c[arkit.index("eyeBlinkRight")] == 1.0
    assert c[arkit.index("jawOpen")] == pytest.approx(0.4)
    assert arkit.preset_coefficients({"blink": 1.0, "blink_l": 1.0}).max() == 1.0  # clipped to 0..1
    joy = arkit.preset_coefficients({"joy": 1.0})
    assert joy[arkit.index("mouthSmileLeft")] == 1.0 and joy[arkit.index("jawOpen")] == 0.0


# -- the mapping ------------------------------------------------------------------------------------------
def test_the_default_mapping_follows_the_demo_heads_axes():
    m = am.default_mapping({**DIMS, "brows": 2, "cheeks": 3})
    assert set(m.regions) == {"eyes", "mouth"}  # only the built-in regions it was derived for
    z = m.to_latents(np.zeros(52))
    assert z["eyes"].tolist() == list(am.EYES_NEUTRAL) and z["mouth"].tolist() == list(am.MOUTH_NEUTRAL)
    assert m.to_latents(coeffs(eyeBlinkLeft=1, eyeBlinkRight=1))["eyes"][1] == pytest.approx(am.EYES_SHUT_Y)
    assert m.to_latents(coeffs(jawOpen=1))["mouth"][1] == pytest.approx(am.MOUTH_OPEN_Y)
    assert m.to_latents(coeffs(mouthSmileLeft=1, mouthSmileRight=1))["mouth"][0] == pytest.approx(am.MOUTH_SMILE_X)
    look = m.to_latents(coeffs(eyeLookOutLeft=1, eyeLookInRight=1))["eyes"]  # the subject's left: image right
    assert look[0] == pytest.approx(am.GAZE_X)
    assert m.to_latents(coeffs(jawOpen=1, mouthClose=1))["mouth"][1] == pytest.approx(am.MOUTH_NEUTRAL[1])
    assert m.to_latents(coeffs(mouthPucker=1))["mouth"][0] < am.MOUTH_NEUTRAL[0]  # narrower


def test_latents_to_coefficients_and_back_is_the_identity_within_the_mapped_range():
    m = am.default_mapping(DIMS)
    rng = np.random.default_rng(1)
    for _ in range(50):
        z = {"eyes": rng.uniform([-am.GAZE_X, am.EYES_SHUT_Y], [am.GAZE_X, am.EYES_WIDE_Y]),
             "mouth": rng.uniform([-2.5, -2.8], [am.MOUTH_SMILE_X, am.MOUTH_OPEN_Y])}
        c = m.to_coefficients(z)
        assert c.min() >= 0 and c.max() <= 1
        back = m.to_latents(c)
        for r in z:
            assert np.allclose(back[r], z[r], atol=1e-9)
    c = m.to_coefficients({"eyes": [0.0, am.EYES_SHUT_Y], "mouth": [am.MOUTH_SMILE_X, am.MOUTH_OPEN_Y]})
    assert c[arkit.index("eyeBlinkLeft")] == pytest.approx(1) and c[arkit.index("eyeWideLeft")] == 0
    assert c[arkit.index("jawOpen")] == pytest.approx(1) and c[arkit.index("mouthSmileRight")] == pytest.approx(1)
    assert m.to_coefficients({"eyes": [0.0, 4.0]})[arkit.index("eyeWideRight")] == 1.0  # clipped


def test_the_mapping_file_round_trips_and_any_spelling_is_read(tmp_path):
    m = am.default_mapping(DIMS)
    path = am.save_mapping(m, tmp_path / am.FILE_NAME)
    back = am.mapping_for_head(tmp_path, DIMS)
    assert back.source == str(path)
    c = coeffs(eyeBlinkLeft=0.3, jawOpen=0.7, mouthSmileRight=0.2)
    assert all(np.allclose(back.to_latents(c)[r], m.to_latents(c)[r]) for r in DIMS)
    data = json.loads(path.read_text())
    data["regions"]["eyes"]["to_latents"]["inputs"] = [arkit.spell(arkit.index(n), "raw")
                                                      for n in data["regions"]["eyes"]["to_latents"]["inputs"]]
    path.write_text(json.dumps(data))
    assert np.allclose(am.load_mapping(path).to_latents(c)["eyes"], m.to_latents(c)["eyes"])
    assert am.mapping_for_head(tmp_path / "nothing", DIMS).source == "default"


@pytest.mark.parametrize("edit, where", [
    (lambda d: d.update(version=2), "version"),
    (lambda d: d.update(extra=1), "extra"),
    (lambda d: d["regions"]["eyes"]["to_latents"]["inputs"].__setitem__(0, "eyeBlonk"), "to_latents.inputs"),
    (lambda d: d["regions"]["eyes"]["to_latents"]["matrix"].pop(), "to_latents.matrix"),
    (lambda d: d["regions"]["mouth"]["to_coefficients"].update(offset=[1.0]), "to_coefficients.offset"),
    (lambda d: d["regions"]["mouth"].update(latent_dim=3), "latent_dim"),
    (lambda d: d["regions"].update(nose=d["regions"]["eyes"]), "regions.nose"),
    (lambda d: d["regions"]["eyes"]["to_latents"]["matrix"][0].__setitem__(0, "x"), "to_latents.matrix"),
])
def test_a_bad_mapping_file_names_the_file_and_the_field(tmp_path, edit, where):
    path = am.save_mapping(am.default_mapping(DIMS), tmp_path / am.FILE_NAME)
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))
    with pytest.raises(FacerigError, match=where) as e:
        am.load_mapping(path, DIMS)
    assert str(path) in str(e.value)


def test_fit_recovers_an_affine_map_from_paired_samples():
    rng = np.random.default_rng(0)
    n = 300
    c = np.zeros((n, 52))
    used = [arkit.index(x) for x in ("eyeBlinkLeft", "eyeBlinkRight", "jawOpen", "mouthSmileLeft", "mouthPucker")]
    c[:, used] = rng.uniform(0, 1, (n, len(used)))
    a_eyes = np.zeros((2, 52))
    a_eyes[1, used[:2]] = -1.3
    a_mouth = np.zeros((2, 52))
    a_mouth[1, used[2]], a_mouth[0, used[3]], a_mouth[0, used[4]] = 3.0, 2.0, -1.5
    z = {"eyes": c @ a_eyes.T + [0.1, 0.5], "mouth": c @ a_mouth.T + [-1.0, -1.8] + rng.normal(0, 0.01, (n, 2))}
    m = am.fit_mapping(c, z, ridge=1e-6)
    for region, a in (("eyes", a_eyes), ("mouth", a_mouth)):
        r = m.regions[region]
        assert np.allclose(r.to_latents, a[:, list(r.inputs)], atol=0.02)
    assert np.allclose(m.to_latents(c[0])["mouth"], z["mouth"][0], atol=0.05)
    # Each coefficient goes to the region whose latents explain it: blinks to the eyes, jaw to the mouth.
    assert {arkit.NAMES[i] for i in m.regions["eyes"].outputs} == {"eyeBlinkLeft", "eyeBlinkRight"}
    assert "jawOpen" in {arkit.NAMES[i] for i in m.regions["mouth"].outputs}
    assert m.fit["samples"] == n and m.fit["regions"]["mouth"]["to_latents_r2"][1] > 0.99
    with pytest.raises(ValueError, match="52"):
        am.fit_mapping(np.zeros((5, 3)), z)


def _curved_samples(n, seed=0):
    """Coefficients in time order and a latent that is not linear in them (a VAE axis bends like this)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 6 * np.pi, n)
    c = np.zeros((n, 52))
    blink, jaw = arkit.index("eyeBlinkLeft"), arkit.index("jawOpen")
    c[:, blink] = 0.5 + 0.45 * np.sin(t)
    c[:, jaw] = 0.5 + 0.45 * np.sin(1.7 * t + 1.0)
    z = np.stack([np.sin(3.0 * c[:, blink]) * np.cos(2.0 * c[:, jaw]), 2.0 * c[:, jaw] ** 2], 1)
    return c, {"mouth": z + rng.normal(0, 0.01, z.shape)}


def test_each_built_in_region_is_fitted_on_its_own_part_of_the_face():
    from facerig.control.calibration import SUPPORTED

    eyes, mouth = am.region_inputs("eyes", SUPPORTED), am.region_inputs("mouth", SUPPORTED)
    assert {"eyeBlinkLeft", "eyeLookUpRight", "browInnerUp", "mouthSmileLeft"} <= set(eyes)
    assert not {"jawOpen", "mouthPucker", "mouthFrownLeft"} & set(eyes)
    assert {"jawOpen", "mouthSmileLeft", "mouthFrownRight", "mouthPressLeft", "mouthPucker"} <= set(mouth)
    assert not [n for n in mouth if n.startswith(("eye", "brow"))]
    assert am.region_inputs("nose", SUPPORTED) == list(SUPPORTED)  # a region the table does not know: all
    assert am.region_inputs("eyes", SUPPORTED, {"eyes": ("eyeBlink",)}) == ["eyeBlinkLeft", "eyeBlinkRight"]


def test_the_kernel_fits_what_the_affine_map_cannot_and_the_file_keeps_it(tmp_path):
    c, z = _curved_samples(300)
    inputs = {"mouth": ["eyeBlinkLeft", "jawOpen"]}
    affine = am.fit_mapping(c, z, inputs=inputs)
    curved = am.fit_mapping(c, z, inputs=inputs, kernel=True)
    rep = curved.fit["regions"]["mouth"]["kernel"]
    assert rep["cv_r2_kernel"] > rep["cv_r2_affine"] + 0.1 and curved.regions["mouth"].kernel is not None
    held_c, held_z = _curved_samples(100, seed=1)  # new samples of the same curve
    err = {name: np.abs(np.array([m.to_latents(x)["mouth"] for x in held_c]) - held_z["mouth"]).mean()
           for name, m in (("affine", affine), ("kernel", curved))}
    assert err["kernel"] < 0.5 * err["affine"]
    path = am.save_mapping(curved, tmp_path / am.FILE_NAME)
    back = am.load_mapping(path, {"mouth": 2})
    assert np.allclose(back.to_latents(held_c[3])["mouth"], curved.to_latents(held_c[3])["mouth"])
    # Far from every sample the kernel fades: the map is the affine part there.
    r = back.regions["mouth"]
    far = np.zeros(52)
    assert np.allclose(r.kernel(far[list(r.inputs)] + 40.0), 0.0)


def test_a_kernel_that_does_not_help_is_left_out():
    rng = np.random.default_rng(2)
    c = np.zeros((200, 52))
    c[:, arkit.index("jawOpen")] = rng.uniform(0, 1, 200)
    z = {"mouth": np.stack([c[:, arkit.index("jawOpen")] * 2.0, -c[:, arkit.index("jawOpen")]], 1)
         + rng.normal(0, 0.05, (200, 2))}
    m = am.fit_mapping(c, z, inputs={"mouth": ["jawOpen"]}, kernel=True)
    assert m.regions["mouth"].kernel is None
    assert m.fit["regions"]["mouth"]["kernel"]["kernel"] == "no better than the affine map"


@pytest.mark.parametrize("edit, where", [
    (lambda k: k.update(width=-1), "kernel.width"),
    (lambda k: k.update(scale=[0.0] * len(k["scale"])), "kernel.scale"),
    (lambda k: k["weights"].pop(), "kernel.weights"),
    (lambda k: k.update(centres=[]), "kernel.centres"),
    (lambda k: k.update(spread=1), "kernel.spread"),
])
def test_a_bad_kernel_names_its_field(tmp_path, edit, where):
    c, z = _curved_samples(120)
    path = am.save_mapping(am.fit_mapping(c, z, inputs={"mouth": ["eyeBlinkLeft", "jawOpen"]}, kernel=True),
                           tmp_path / am.FILE_NAME)
    data = json.loads(path.read_text())
    edit(data["regions"]["mouth"]["to_latents"]["kernel"])
    path.write_text(json.dumps(data))
    with pytest.raises(FacerigError, match=where):
        am.load_mapping(path, {"mouth": 2})


# -- the head pose ----------------------------------------------------------------------------------------
def test_head_pose_conventions():
    r = pose.head_rotation(30, 0, 0)
    assert (r @ [0, 0, 1])[0] > 0.4  # the face turns towards the image's right
    assert (pose.head_rotation(0, 20, 0) @ [0, 0, 1])[1] > 0.3  # looks up
    assert (pose.head_rotation(0, 0, 20) @ [0, 1, 0])[0] > 0.3  # the top tilts to the image's right
    for ypr in [(10, -20, 5), (-44, 29, -29), (0, 0, 0)]:
        assert np.allclose(pose.rotation_to_ypr(pose.head_rotation(*ypr)), ypr)
        assert np.allclose(pose.unity_quaternion_to_ypr(pose.ypr_to_unity_quaternion(*ypr)), ypr)
    # Unity: the avatar faces +z, +x is its right; Euler y - turns it to its own left (the image's
    # right, as the viewer faces it), x - looks up, z + tilts its top towards its left (the image's right).
    assert np.allclose(pose.unity_quaternion_to_ypr(unity_euler(0, -20, 0)), (20, 0, 0))
    assert np.allclose(pose.unity_quaternion_to_ypr(unity_euler(-15, 0, 0)), (0, 15, 0))
    assert np.allclose(pose.unity_quaternion_to_ypr(unity_euler(0, 0, 10)), (0, 0, 10))
    assert np.allclose(pose.unity_quaternion_to_ypr(unity_euler(-15, -20, 10)), (20, 15, 10))
    with pytest.raises(ValueError):
        pose.quaternion_to_matrix((0, 0, 0, 0))


def test_eye_rotations_and_eye_look_coefficients_convert_both_ways():
    full = pose.EYE_LOOK_FULL_DEG
    c = pose.eye_look_from_rotations((full, 0.0), (full, -full / 2))  # both to the subject's left; right eye down
    assert set(c) == set(pose.EYE_LOOK_INDICES)
    on = {arkit.NAMES[i]: v for i, v in c.items() if v}
    assert on == {"eyeLookOutLeft": 1.0, "eyeLookInRight": 1.0, "eyeLookDownRight": 0.5}
    assert pose.eye_look_from_rotations((3 * full, 0.0), (0.0, 0.0))[arkit.index("eyeLookOutLeft")] == 1.0  # clipped
    for left, right in [((10.0, -5.0), (12.0, -4.0)), ((-30.0, 20.0), (-25.0, 0.0)), ((0.0, 0.0), (0.0, 0.0))]:
        coeffs = np.zeros(arkit.COUNT)
        for i, v in pose.eye_look_from_rotations(left, right).items():
            coeffs[i] = v
        assert np.allclose(pose.eye_rotations_from_look(coeffs), (left, right))


# -- VMC frames and Live Link packets --------------------------------------------------------------------
def test_a_vmc_frame_is_one_bundle_as_vmc_senders_send_it():
    c = np.linspace(0, 1, 52)
    data = vmc.FrameEncoder("raw").encode(c, (20, 0, 0), 12.5)
    msgs = osc.decode_packet(data)  # python-osc's parser reads it: a well-formed bundle
    assert [m.address for m in msgs[:2]] == [vmc.ROOT_POS, vmc.BONE_POS] and msgs[1].args[0] == "Head"
    assert np.allclose(pose.unity_quaternion_to_ypr(msgs[1].args[4:8]), (20, 0, 0), atol=1e-4)
    vals = [m for m in msgs if m.address == vmc.BLEND_VAL]
    assert [m.args[0] for m in vals] == list(arkit.names("raw"))
    assert np.allclose([m.args[1] for m in vals], c, atol=1e-6)
    assert [(m.address, m.args) for m in msgs[-3:]] == [(vmc.BLEND_APPLY, ()), (vmc.OK, (1,)), (vmc.TIME, (12.5,))]


def test_live_link_packets_round_trip_and_bad_ones_name_their_reason():
    values = np.arange(61, dtype=np.float32) / 100
    data = livelink.encode(values, subject="iPhone", device_id="$0123", frame=42, subframe=0.5, fps=(60, 1))
    assert struct.unpack_from("<I", data)[0] == 6 and data[4:9] == b"$0123"  # the only little-endian field
    p = livelink.decode(data)
    assert (p.subject, p.device_id, p.frame, p.subframe, p.fps) == ("iPhone", "$0123", 42, 0.5, (60, 1))
    assert np.array_equal(p.values, values) and p.head_ypr_rad == pytest.approx((0.52, 0.53, 0.54))
    assert livelink.decode(livelink.encode(None, subject="iPhone")).values is None  # no face: the header alone
    assert len(data) == 4 + 37 + 4 + 6 + 16 + 1 + 61 * 4
    for bad, reason in [(data[:-4], "wrong_length"), (data + b"\0", "wrong_length"), (data[:3], "wrong_length"),
                        (struct.pack("<I", 5) + data[4:], "wrong_version"),
                        (data[:41] + struct.pack(">i", 10**6) + data[45:], "wrong_length"),
                        (data[:67] + b"\x34" + data[68:], "wrong_count")]:
        with pytest.raises(livelink.LiveLinkDecodeError) as e:
            livelink.decode(bad)
        assert e.value.reason == reason, bad
