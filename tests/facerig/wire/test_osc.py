"""OSC wire helpers: encode/decode round trips, malformed packets, TCP framing, time tags."""

import math
import random
import struct

import pytest

from facerig.wire import osc


def msg(address, *args):
    return osc.encode_message(address, list(args))


# -- encode / decode ------------------------------------------------------------------------------------
def test_message_round_trip_ints_floats_strings():
    data = msg("/facerig/eyes/xy", 1, 0.5, "hi", -3, 2**40)
    assert len(data) % 4 == 0
    (m,) = osc.decode_packet(data)
    assert m.address == "/facerig/eyes/xy"
    assert m.args == (1, 0.5, "hi", -3, 2**40)
    assert m.timetag is None
    assert isinstance(m.args[0], int) and isinstance(m.args[1], float)


def test_message_without_args_round_trips():
    assert osc.decode_packet(msg("/facerig/ping")) == [osc.Message("/facerig/ping", (), None)]
    # An address with no type tag string at all is legal OSC 1.0.
    assert osc.decode_packet(b"/a\x00\x00") == [osc.Message("/a", (), None)]


@pytest.mark.parametrize("address", ["facerig/ping", "", 5])
def test_encode_refuses_bad_address(address):
    with pytest.raises(ValueError, match="must start with '/'"):
        osc.encode_message(address, [])


@pytest.mark.parametrize("arg", [True, None, b"x", [1], 2**64])
def test_encode_refuses_unsupported_args(arg):
    with pytest.raises(ValueError):
        osc.encode_message("/a", [arg])


def test_nested_bundles_flatten_with_their_own_time_tags():
    inner = osc.encode_bundle([msg("/b", 2.0)], at=1_800_000_000.5)
    data = osc.encode_bundle([msg("/a", 1.0), inner, msg("/c")])
    out = osc.decode_packet(data)
    assert [m.address for m in out] == ["/a", "/b", "/c"]
    assert out[0].timetag is None and out[2].timetag is None
    assert out[1].timetag == pytest.approx(1_800_000_000.5, abs=1e-6)


def test_empty_bundle_has_no_messages():
    assert osc.decode_packet(osc.encode_bundle([])) == []


# -- time tags -------------------------------------------------------------------------------------------
def test_ntp_conversion():
    assert osc.ntp_to_unix(osc.IMMEDIATELY) is None
    assert osc.unix_to_ntp(None) == osc.IMMEDIATELY
    assert osc.ntp_to_unix(2208988800 << 32) == 0.0
    assert osc.ntp_to_unix((2208988800 << 32) + (1 << 31)) == 0.5
    for t in (0.0, 1.25, 1_765_564_800.123):
        assert osc.ntp_to_unix(osc.unix_to_ntp(t)) == pytest.approx(t, abs=1e-6)
    with pytest.raises(ValueError):
        osc.unix_to_ntp(math.nan)
    with pytest.raises(ValueError):
        osc.unix_to_ntp(-3e9)  # before 1900


# -- malformed packets -----------------------------------------------------------------------------------
BAD_PACKETS = {
    "empty": b"",
    "garbage": b"\x01\x02\x03\x04garbage!",
    "no_slash": b"abc\x00",
    "unterminated_address": b"/abcdefg",
    "unaligned": b"/a\x00\x00,f\x00\x00\x00\x00\x00",
    "tags_without_comma": b"/a\x00\x00f\x00\x00\x00\x00\x00\x00\x00",
    "unknown_type_tag": b"/a\x00\x00,x\x00\x00\x00\x00\x00\x01",
    "truncated_int": b"/a\x00\x00,ii\x00\x00\x00\x00\x00\x01",
    "truncated_string": b"/a\x00\x00,s\x00\x00abcd",
    "bad_utf8_address": b"/\xff\xfe\x00,\x00\x00\x00",
    "unclosed_array": b"/a\x00\x00,[i\x00\x00\x00\x00\x01",
    "bundle_short_header": b"#bundle\x00\x00\x00",
    "bundle_negative_size": b"#bundle\x00" + struct.pack(">Q", 1) + struct.pack(">i", -4) + b"/a\x00\x00",
    "bundle_zero_size": b"#bundle\x00" + struct.pack(">Q", 1) + struct.pack(">i", 0),
    "bundle_size_past_end": b"#bundle\x00" + struct.pack(">Q", 1) + struct.pack(">i", 64) + b"/a\x00\x00",
    "bundle_truncated_size": b"#bundle\x00" + struct.pack(">Q", 1) + b"\x00\x00",
    "bundle_unknown_element": osc.encode_bundle([b"xyz\x00"]),
    "bundle_huge_size": b"#bundle\x00" + struct.pack(">Q", 1) + struct.pack(">i", 2**31 - 4) + b"/a\x00\x00",
}


@pytest.mark.parametrize("name", sorted(BAD_PACKETS))
def test_malformed_packets_raise_one_error_type(name):
    with pytest.raises(osc.OSCDecodeError) as info:
        osc.decode_packet(BAD_PACKETS[name])
    assert isinstance(info.value, ValueError)
    assert info.value.reason == "malformed"


def test_bundles_nested_too_deep_are_malformed():
    data = msg("/a")
    for _ in range(osc.MAX_BUNDLE_DEPTH + 1):
        data = osc.encode_bundle([data])
    with pytest.raises(osc.OSCDecodeError, match="deeper"):
        osc.decode_packet(data)


def test_nan_and_inf_decode_as_values():
    # The codec carries them; the router drops them (they are valid OSC floats).
    (m,) = osc.decode_packet(msg("/a", math.nan, math.inf))
    assert math.isnan(m.args[0]) and m.args[1] == math.inf


def test_every_truncation_of_a_bundle_is_handled():
    data = osc.encode_bundle([msg("/facerig/eyes/xy", 1.0, 2.0), osc.encode_bundle([msg("/x", "s")])])
    for n in range(len(data)):
        try:
            osc.decode_packet(data[:n])
        except osc.OSCDecodeError:
            pass


def _mutations(rng, seeds, n):
    for _ in range(n):
        data = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(1, 4)):
            op = rng.random()
            if op < 0.4 and data:
                data[rng.randrange(len(data))] = rng.randrange(256)
            elif op < 0.6 and data:
                del data[rng.randrange(len(data)):]
            elif op < 0.8:
                data[rng.randrange(len(data) + 1):0] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
            else:
                pos = rng.randrange(len(data) + 1)
                data[pos:pos] = struct.pack(">i", rng.choice([-8, -4, 0, 4, 8, 2**31 - 1]))
        yield bytes(data)
    for _ in range(n // 4):
        yield bytes(rng.randrange(256) for _ in range(rng.randint(0, 64)))


def test_fuzz_decode_only_raises_decode_errors():
    rng = random.Random(1234)
    seeds = [
        msg("/facerig/eyes/xy", 0.5, -1.0),
        msg("/facerig/mouth/z", 1, 2, 3.5),
        msg("/facerig/status", "x"),
        osc.encode_bundle([msg("/facerig/eyes/x", 1.0), osc.encode_bundle([msg("/a", "b")], at=1e9)]),
    ]
    ok = bad = 0
    for data in _mutations(rng, seeds, 4000):
        try:
            for m in osc.decode_packet(data):
                assert isinstance(m.address, str) and isinstance(m.args, tuple)
            ok += 1
        except osc.OSCDecodeError:
            bad += 1
    assert ok + bad == 5000 and ok > 0 and bad > 0


# -- TCP framing ---------------------------------------------------------------------------------------
PACKETS = [msg("/a", 1.0), msg("/b", "\xc0\xdb"), osc.encode_bundle([msg("/c", 3)]), bytes([0xC0, 0xDB] * 8)]


@pytest.mark.parametrize("framing", [osc.SLIP, osc.LENGTH])
def test_stream_round_trip_byte_by_byte(framing):
    stream = b"".join(osc.frame(p, framing) for p in PACKETS)
    dec = osc.StreamDecoder()
    out = []
    for i in range(len(stream)):
        out += dec.feed(stream[i:i + 1])
    assert out == PACKETS
    assert dec.framing == framing
    assert dec.take_dropped() == {}


@pytest.mark.parametrize("framing", [osc.SLIP, osc.LENGTH])
def test_stream_round_trip_in_one_chunk(framing):
    dec = osc.StreamDecoder(framing)
    assert dec.feed(b"".join(osc.frame(p, framing) for p in PACKETS)) == PACKETS


def test_slip_detection_from_first_byte():
    dec = osc.StreamDecoder()
    assert dec.feed(b"") == [] and dec.framing is None
    dec.feed(b"\xc0")
    assert dec.framing == osc.SLIP
    dec = osc.StreamDecoder()
    dec.feed(b"\x00")
    assert dec.framing == osc.LENGTH


def test_slip_single_end_and_empty_frames():
    dec = osc.StreamDecoder(osc.SLIP)
    p = msg("/a")
    assert dec.feed(b"\xc0\xc0\xc0" + p + b"\xc0" + p + b"\xc0\xc0") == [p, p]


def test_length_prefix_oversize_breaks_the_stream():
    dec = osc.StreamDecoder(osc.LENGTH, max_packet=64)
    assert dec.feed(osc.frame_length_prefixed(b"x" * 64)) == [b"x" * 64]
    with pytest.raises(osc.FramingError) as info:
        dec.feed(struct.pack(">I", 65) + b"x" * 65)
    assert info.value.reason == "oversize" and isinstance(info.value, osc.OSCDecodeError)
    with pytest.raises(osc.FramingError):
        dec.feed(osc.frame_length_prefixed(b"ok"))
    # A bogus 4 GB length is refused before anything is buffered.
    with pytest.raises(osc.FramingError):
        osc.StreamDecoder(osc.LENGTH).feed(b"\xff\xff\xff\xff")


def test_slip_oversize_frame_is_dropped_and_stream_resyncs():
    dec = osc.StreamDecoder(osc.SLIP, max_packet=32)
    out = dec.feed(b"\xc0" + b"y" * 1000)
    out += dec.feed(b"y" * 100_000)
    assert dec._buf == b""  # bounded: nothing of the oversize frame is kept
    out += dec.feed(b"\xc0" + b"ok" + b"\xc0")
    assert out == [b"ok"]
    assert dec.take_dropped() == {"oversize": 1}
    assert dec.take_dropped() == {}
    # Just over the limit after unescaping: dropped too.
    dec.feed(osc.frame_slip(b"z" * 33))
    assert dec.take_dropped() == {"oversize": 1}


def test_slip_bad_escape_is_dropped():
    dec = osc.StreamDecoder(osc.SLIP)
    assert dec.feed(b"\xc0ab\xdbz\xc0" + b"\xc0cd\xdb\xc0" + osc.frame_slip(b"ok")) == [b"ok"]
    assert dec.take_dropped() == {"malformed": 2}


def test_fuzz_stream_decoder_never_raises_for_slip():
    rng = random.Random(7)
    dec = osc.StreamDecoder(osc.SLIP, max_packet=256)
    for _ in range(2000):
        chunk = bytes(rng.choice([0xC0, 0xDB, 0xDC, 0xDD, rng.randrange(256)]) for _ in range(rng.randint(0, 40)))
        for p in dec.feed(chunk):
            assert 0 < len(p) <= 256
        assert len(dec._buf) <= 2 * 256 + 1
