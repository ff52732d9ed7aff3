"""The control wire format: JSON and msgpack objects, validation reasons, fuzzing."""

import json
import math
import random

import msgpack
import pytest

from facerig.wire import control

DIMS = {"eyes": 2, "mouth": 2, "jaw": 4}


def test_json_message_decodes():
    data = b'{"eyes": [0.5, -1.0], "mouth": [2, 0.0], "seq": 17, "t": 1765564800.123}'
    m = control.decode_control(data, DIMS)
    assert m.axes == (("eyes", 0, 0.5), ("eyes", 1, -1.0), ("mouth", 0, 2.0), ("mouth", 1, 0.0))
    assert m.seq == 17 and m.t == 1765564800.123 and m.smoothing is None
    assert all(isinstance(v, float) for _, _, v in m.axes)


def test_msgpack_message_decodes_the_same():
    obj = {"eyes": [0.5, -1.0], "seq": 3}
    assert control.decode_control(msgpack.packb(obj), DIMS) == control.decode_control(json.dumps(obj).encode(), DIMS)


def test_json_detected_after_whitespace_and_fewer_axes_set_the_first():
    m = control.decode_control(b' \n\t{"jaw": [1]}', DIMS)
    assert m.axes == (("jaw", 0, 1.0),)


def test_smoothing_alone_is_a_message():
    m = control.decode_control(b'{"smoothing": 0.05}', DIMS)
    assert m.smoothing == 0.05 and m.axes == ()


@pytest.mark.parametrize("fmt", ["json", "msgpack"])
def test_encode_round_trip(fmt):
    obj = {"mouth": [1.5, -2.0], "seq": 9, "t": 12.5, "smoothing": 0.0}
    assert control.decode_object(control.encode_control(obj, fmt)) == obj


def test_encode_refuses_nan_and_unknown_format():
    with pytest.raises(ValueError):
        control.encode_control({"eyes": [math.nan]})
    with pytest.raises(ValueError):
        control.encode_control({}, "xml")


BAD = [
    (b"", "malformed"),
    (b"{not json", "malformed"),
    (b"\xc1", "malformed"),  # msgpack's never-used byte
    (msgpack.packb({"eyes": [1.0]}) + b"\x00", "malformed"),  # extra data
    (b"[1, 2]", "not_object"),
    (msgpack.packb([1, 2]), "not_object"),
    (msgpack.packb(3), "not_object"),
    (b"{" + b'"a":' * 1 + b"[" * 100_000 + b"]" * 100_000 + b"}", "oversize"),
    (b'{"nose": [1.0]}', "unknown_region"),
    (b'{"eyes": [1, 2, 3]}', "too_many_axes"),
    (b'{"eyes": ["1"]}', "wrong_type"),
    (b'{"eyes": [true]}', "wrong_type"),
    (b'{"eyes": 1.0}', "wrong_type"),
    (b'{"eyes": [[1]]}', "wrong_type"),
    (b'{"eyes": [NaN]}', "not_finite"),
    (b'{"eyes": [Infinity, 0]}', "not_finite"),
    (b'{"eyes": [1e999]}', "not_finite"),
    (msgpack.packb({"eyes": [float("-inf")]}), "not_finite"),
    (b'{"eyes": [1], "seq": 1.5}', "bad_seq"),
    (b'{"eyes": [1], "seq": "1"}', "bad_seq"),
    (b'{"eyes": [1], "seq": true}', "bad_seq"),
    (b'{"eyes": [1], "seq": 99999999999999999999999}', "bad_seq"),
    (b'{"eyes": [1], "t": NaN}', "bad_t"),
    (b'{"eyes": [1], "t": "now"}', "bad_t"),
    (b'{"smoothing": -0.1}', "bad_smoothing"),
    (b'{"smoothing": "fast"}', "wrong_type"),
    (b'{"seq": 4}', "empty"),
    (b"{}", "empty"),
    (msgpack.packb({b"eyes": [1.0]}, use_bin_type=True), "wrong_type"),
    (msgpack.packb({1: [1.0]}, use_bin_type=True), "malformed"),  # msgpack refuses non-str keys
]


@pytest.mark.parametrize("data,reason", BAD, ids=[r for _, r in BAD])
def test_bad_messages_give_their_reason(data, reason):
    with pytest.raises(control.ControlDecodeError) as info:
        control.decode_control(data, DIMS, max_size=4096)
    assert info.value.reason == reason
    assert isinstance(info.value, ValueError)


def test_deep_json_nesting_is_malformed_not_a_crash():
    data = b'{"eyes": ' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    with pytest.raises(control.ControlDecodeError) as info:
        control.decode_control(data, DIMS, max_size=len(data))
    assert info.value.reason in ("malformed", "wrong_type")


def test_shared_checks():
    assert control.check_number(3) == 3.0 and isinstance(control.check_number(3), float)
    with pytest.raises(control.ControlDecodeError, match="not_finite"):
        control.check_number(10**400)
    assert control.region_axes("jaw", [1, 2], DIMS, first_axis=2) == (("jaw", 2, 1.0), ("jaw", 3, 2.0))
    with pytest.raises(control.ControlDecodeError, match="too_many_axes"):
        control.region_axes("eyes", [1], DIMS, first_axis=2)


def test_fuzz_only_decode_errors():
    rng = random.Random(99)
    seeds = [control.encode_control({"eyes": [0.5, -1.0], "seq": 1, "t": 2.0}, f) for f in ("json", "msgpack")]
    results = {"ok": 0, "bad": 0}
    for i in range(3000):
        data = bytearray(rng.choice(seeds))
        if i % 5 == 0:
            data = bytearray(rng.randrange(256) for _ in range(rng.randint(0, 40)))
        for _ in range(rng.randint(1, 3)):
            if data:
                data[rng.randrange(len(data))] = rng.randrange(256)
        try:
            m = control.decode_control(bytes(data), DIMS)
            assert all(math.isfinite(v) for _, _, v in m.axes)
            results["ok"] += 1
        except control.ControlDecodeError as e:
            assert e.reason
            results["bad"] += 1
    assert sum(results.values()) == 3000 and results["bad"] > 0
