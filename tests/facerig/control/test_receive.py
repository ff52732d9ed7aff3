"""The receive-process machinery: batches on the wire, merging and forwarding, start-up errors."""

import pytest

from facerig.control.receive import Batch, Gatherer, Reader, ReceiveProcess, decode_batch, encode_batch, serve
from facerig.errors import FacerigError


def test_a_batch_round_trips_in_order():
    b = Batch(items=[("axes", (("eyes", 0, 1.5), ("head", 2, -3.25)), 1765564800.5, 7, 1765564800.25),
                     ("raw", b"\x00\xffbytes", [["127.0.0.1", 9000], 8]),
                     ("axes", (("mouth", 1, 0.1),), 2.0, None, None)],
              counts={"received": 3, "coalesced": 2}, bad={"malformed": 4}, details={"malformed": "cut short"},
              kernel_dropped=11)
    assert decode_batch(encode_batch(b)) == b


@pytest.mark.parametrize("junk", [b"", b"B", b"Bxxxx{}", b"H{}", encode_batch(Batch())[:-1] + b"x" + b"extra"])
def test_bytes_that_are_not_a_batch_are_refused(junk):
    with pytest.raises(ValueError):
        decode_batch(junk)


def test_merging_keeps_the_newest_value_per_axis_and_counts_the_rest():
    g = Gatherer()
    g.merge((("eyes", 0, 1.0), ("eyes", 1, 1.0)), 1.0, seq=1)
    g.merge((("eyes", 0, 2.0),), 2.0, seq=2, t=1.5)
    assert g.pending
    b = g.batch()
    assert b.items == [("axes", (("eyes", 0, 2.0), ("eyes", 1, 1.0)), 2.0, 2, 1.5)]
    assert b.counts == {"coalesced": 1}
    assert not g.pending and g.batch().items == []


def test_a_forwarded_message_keeps_its_place_between_merged_values():
    """A preset recall between two sets of values: the values before it, it, then the values after it."""
    g = Gatherer()
    g.merge((("eyes", 0, 1.0),), 1.0)
    assert g.forward(b"recall", ["meta"])
    g.merge((("eyes", 0, 3.0),), 2.0)
    assert [i[0] for i in g.batch().items] == ["axes", "raw", "axes"]


def test_forwarding_beyond_the_limit_is_dropped_and_counted():
    g = Gatherer(max_forward=2, max_forward_bytes=100)
    assert g.forward(b"a") and g.forward(b"b") and not g.forward(b"c")
    b = g.batch()
    assert [i[1] for i in b.items] == [b"a", b"b"] and b.counts == {"forward_dropped": 1}
    assert g.forward(b"x" * 100) and not g.forward(b"y")  # the byte limit; a new batch starts afresh
    assert g.batch().counts == {"forward_dropped": 1}


def _failing_reader() -> Reader:
    raise FacerigError("thing: cannot bind tcp://127.0.0.1:1: Address already in use; choose another")


def _refuse(conn):
    serve(conn, _failing_reader, 0.005)


def test_a_process_that_cannot_open_its_socket_gives_its_one_line():
    proc = ReceiveProcess("thing", _refuse, ())
    with pytest.raises(FacerigError, match="^thing: cannot bind tcp://127.0.0.1:1: Address already in use"):
        proc.start()
    assert proc.pid is None  # stopped and reaped


def _exit(conn):
    conn.close()


def test_a_process_that_ends_at_start_is_an_error():
    with pytest.raises(FacerigError, match="ended at start"):
        ReceiveProcess("thing", _exit, ()).start()
