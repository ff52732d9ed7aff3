"""Property tests of every parser that takes bytes from outside (issue 15 part 5): for any input, a parser
returns a value of its type or raises its own documented error, nothing else; and what facerig encodes
decodes to what was encoded.  Hypothesis runs a bounded number of examples per property (the normal
suite); the coverage-guided campaign is a separate command (docs/reliability.md)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facerig.wire import control, livelink, midi, osc, stream

# derandomize: the same examples every run, so the suite cannot flake; exploring is the campaign's job
FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])
DIMS = {"eyes": 2, "mouth": 2}


# -- OSC -----------------------------------------------------------------------------------------------
def _osc_like() -> st.SearchStrategy[bytes]:
    """Bytes that are often nearly OSC: a real message or bundle, cut or with bytes flipped."""
    address = st.from_regex(r"/[a-z/]{0,20}", fullmatch=True)
    text = st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=12)
    arg = st.one_of(st.integers(-2**31, 2**31 - 1), st.floats(allow_nan=False, width=32), text)
    msg = st.builds(lambda a, xs: osc.encode_message(a, xs), address, st.lists(arg, max_size=4))
    bundle = st.builds(lambda ms: osc.encode_bundle(ms, None), st.lists(msg, max_size=3))
    real = st.one_of(msg, bundle)

    def damage(data: bytes, cut: int, flips: list[tuple[int, int]]) -> bytes:
        b = bytearray(data[: max(0, len(data) - cut)])
        for i, v in flips:
            if b:
                b[i % len(b)] = v
        return bytes(b)

    return st.one_of(st.binary(max_size=200),
                     st.builds(damage, real, st.integers(0, 8), st.lists(st.tuples(st.integers(0, 500),
                                                                                     st.integers(0, 255)), max_size=3)))


@FUZZ
@given(_osc_like())
def test_osc_decode_returns_messages_or_its_own_error(data):
    try:
        messages = osc.decode_packet(data)
    except osc.OSCDecodeError:
        return
    assert all(m.address.startswith("/") for m in messages)


def _numbers_only() -> st.SearchStrategy[bytes]:
    """Messages whose arguments are all i, f or d (the decoder's fast path), often damaged."""
    address = st.from_regex(r"/[a-z/]{0,20}", fullmatch=True)
    tag = st.sampled_from("ifd")

    def build(a: str, tags: list[str], values: list[float], cut: int, flips: list[tuple[int, int]]) -> bytes:
        head = osc.encode_message(a, [])[:-4]  # the address, padded
        tag_bytes = ("," + "".join(tags)).encode()
        body = b"".join(struct.pack(">" + t, int(v) if t == "i" else v) for t, v in zip(tags, values, strict=False))
        b = bytearray(head + tag_bytes + b"\x00" * (4 - len(tag_bytes) % 4) + body)
        b = b[: max(0, len(b) - cut)]
        for i, v in flips:
            if b:
                b[i % len(b)] = v
        return bytes(b)

    return st.builds(build, address, st.lists(tag, min_size=1, max_size=4),
                     st.lists(st.floats(-1e6, 1e6, width=32), min_size=4, max_size=4), st.sampled_from([0, 0, 1, 4]),
                     st.lists(st.tuples(st.integers(0, 80), st.integers(0, 255)), max_size=2))


@FUZZ
@given(_numbers_only())
def test_osc_fast_path_agrees_with_python_osc(data):
    """Numbers-only messages are unpacked by facerig itself: whatever it accepts, python-osc's parser
    reads as the same address and the same values of the same types."""
    from pythonosc import osc_message

    try:
        (ours,) = osc.decode_packet(data)
    except osc.OSCDecodeError:
        return
    theirs = osc_message.OscMessage(data)
    assert ours.address == theirs.address
    assert [type(v) for v in ours.args] == [type(v) for v in theirs.params]
    assert all(a == b or (a != a and b != b) for a, b in zip(ours.args, theirs.params, strict=True))


@FUZZ
@given(st.sampled_from([None, osc.SLIP, osc.LENGTH]), st.lists(st.binary(max_size=64), max_size=8))
def test_osc_stream_framing_returns_packets_or_its_own_error(framing, chunks):
    dec = osc.StreamDecoder(framing=framing, max_packet=256)
    try:
        for chunk in chunks:
            for packet in dec.feed(chunk):
                assert 0 < len(packet) <= 256
    except osc.FramingError:
        return
    assert all(n >= 0 for n in dec.take_dropped().values())


@FUZZ
@given(st.from_regex(r"/[a-z]{1,8}(/[a-z]{1,8}){0,3}", fullmatch=True),
       st.lists(st.one_of(st.integers(-2**31, 2**31 - 1), st.floats(allow_nan=False, allow_infinity=False, width=32),
                          st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=16)),
                max_size=6))
def test_osc_messages_round_trip(address, args):
    (m,) = osc.decode_packet(osc.encode_message(address, args))
    assert m.address == address and len(m.args) == len(args)
    for got, want in zip(m.args, args, strict=True):
        assert got == want or (isinstance(want, float) and math.isclose(got, want, rel_tol=1e-6, abs_tol=1e-30))


@FUZZ
@given(st.sampled_from([osc.SLIP, osc.LENGTH]), st.lists(st.binary(min_size=1, max_size=40), min_size=1, max_size=5),
       st.integers(1, 7))
def test_osc_framed_packets_arrive_whole_in_any_chunking(framing, packets, step):
    wire_bytes = b"".join(osc.frame(p, framing) for p in packets)
    dec = osc.StreamDecoder(framing=framing)
    got = []
    for i in range(0, len(wire_bytes), step):
        got += dec.feed(wire_bytes[i : i + step])
    assert got == packets


def test_a_nul_in_an_osc_string_is_refused_when_encoding():
    """Found by the property above: python-osc builds such a message, then fails to parse its own bytes
    with a UnicodeDecodeError; facerig refuses it with a ValueError instead."""
    for address, args in (("/a\0b", []), ("/facerig/cue/go", ["1\0\x80"])):
        with pytest.raises(ValueError, match="NUL"):
            osc.encode_message(address, args)


# -- Live Link Face ------------------------------------------------------------------------------------
@FUZZ
@given(st.one_of(st.binary(max_size=300),
                 st.builds(lambda cut: livelink.encode(np.zeros(61, np.float32), subject="iPhone")[:cut],
                           st.integers(0, 300))))
def test_live_link_decode_returns_a_packet_or_its_own_error(data):
    try:
        packet = livelink.decode(data)
    except livelink.LiveLinkDecodeError:
        return
    assert packet.values is None or packet.values.shape == (61,)


@FUZZ
@given(st.lists(st.floats(-10, 10, width=32), min_size=61, max_size=61),
       st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=30), st.integers(0, 2**31 - 1))
def test_live_link_packets_round_trip(values, subject, frame):
    p = livelink.decode(livelink.encode(values, subject=subject, frame=frame))
    assert p.subject == subject and p.frame == frame
    np.testing.assert_array_equal(p.values, np.asarray(values, np.float32))


# -- ZeroMQ control (JSON and msgpack) -----------------------------------------------------------------
_json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True), st.text(max_size=8)),
    lambda children: st.one_of(st.lists(children, max_size=4), st.dictionaries(st.text(max_size=8), children, max_size=4)),
    max_leaves=12)


def _encoded(obj: dict, fmt: str) -> bytes:
    try:
        return control.encode_control(obj, fmt)
    except ValueError:  # JSON has no NaN: the encoder refuses it; a sender's own bytes may hold anything
        return b'{"eyes": [NaN, 1]}'


@FUZZ
@given(st.one_of(st.binary(max_size=200),
                 st.builds(_encoded,
                           st.dictionaries(st.sampled_from(["eyes", "mouth", "smoothing", "seq", "t", "nose", "x"]),
                                           _json_values, max_size=4),
                           st.sampled_from(["json", "msgpack"]))))
def test_zmq_control_decode_returns_a_message_or_its_own_error(data):
    try:
        m = control.decode_control(data, DIMS)
    except control.ControlDecodeError:
        return
    for region, k, v in m.axes:
        assert region in DIMS and 0 <= k < DIMS[region] and math.isfinite(v)


# -- MIDI Show Control, MIDI Time Code ---------------------------------------------------------------
@FUZZ
@given(st.one_of(st.binary(max_size=40),
                 st.builds(lambda body: bytes([0xF0, 0x7F, 0x7F, 0x02, 0x01]) + body + b"\xf7", st.binary(max_size=20))))
def test_msc_and_mtc_parsers_return_a_value_or_their_own_error(data):
    try:
        midi.parse_msc(data)
    except midi.MidiFormatError:
        pass
    try:
        midi.parse_mtc_full_frame(data)
    except midi.MidiFormatError:
        pass


# -- the frame stream (a consumer's side, and the capture source's ZeroMQ input) -----------------------
@FUZZ
@given(st.lists(st.binary(max_size=80), max_size=4), st.booleans())
def test_stream_decode_returns_a_message_or_its_own_error(parts, jpeg):
    try:
        stream.decode(parts, decode_jpeg=jpeg)
    except stream.WireError:
        pass


@pytest.mark.parametrize("kind", ["frame", "mesh"])
def test_a_real_stream_message_with_a_damaged_header_is_a_wire_error(kind):
    pixels = np.zeros((4, 4, 3), np.uint8)
    parts = (stream.encode_frame(pixels, 1, 0.0, {"eyes": [0.0, 0.0]}, 1, 0.0) if kind == "frame"
             else stream.encode_mesh(np.zeros((3, 3), np.float32), 1, 0.0, {"eyes": [0.0, 0.0]}, 1, 0.0))
    parts = [bytes(p) for p in parts]
    for header in (b"{", b"[]", b'{"seq": "x"}', b"\xff\xfe"):
        with pytest.raises(stream.WireError):
            stream.decode([parts[0], header, *parts[2:]])
