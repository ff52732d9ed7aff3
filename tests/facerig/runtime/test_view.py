"""ServerView: what a control page reads (frames, manifolds), without a server or a browser."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from facerig.compose.decodecache import build_grid
from facerig.runtime.view import ServerView
from facerig.sinks.base import Frame
from waiting import returns


class Model:
    def __init__(self, dims: int) -> None:
        self.latent_dim = dims
        self.latent_bounds = np.array([[-4.0, 4.0]] * dims, np.float32)
        self.decodes = 0

    def decode_batch(self, z):
        self.decodes += len(z)
        z = np.asarray(z, np.float32)
        p = np.zeros((len(z), 2, 3, 3), np.float32)
        p[..., 0] = ((z[:, 0] + 4) / 8)[:, None, None]
        p[..., 1] = ((z[:, -1] + 4) / 8)[:, None, None]
        return p, np.zeros((len(z), 1, 3), np.float32)


def frame(seq: int) -> Frame:
    return Frame(seq, 0.0, np.zeros((2, 2, 3), np.uint8), np.zeros((1, 3), np.float32), {}, 0, 0.0)


def test_manifold_from_the_grid_and_while_it_is_built():
    model = Model(2)
    grids: dict = {}
    pending = {"mouth"}
    view = ServerView({"mouth": model}, grids.get, lambda n: n in pending)
    assert view.manifold("mouth") is None and model.decodes == 0  # the grid is on its way: no second decode
    grids["mouth"] = build_grid(model.decode_batch, np.array([-4, -4]), np.array([4, 4]), cells=17)
    pending.clear()
    decodes = model.decodes
    m = view.manifold("mouth", cells=9)
    assert m.shape == (9, 9, 2, 3, 3) and m.dtype == np.uint8 and model.decodes == decodes  # looked up, not decoded
    assert m[0, 0, 0, 0, 0] == 0 and m[8, 0, 0, 0, 0] == 255 and m[0, 8, 0, 0, 1] == 255
    swapped = view.manifold("mouth", axes=(1, 0), cells=9)
    assert swapped[8, 0, 0, 0, 1] == 255  # [i, j]: axes[0] at i


def test_manifold_of_more_axes_is_decoded_once_with_the_rest_at_zero():
    model = Model(3)
    view = ServerView({"brow": model}, lambda n: None, lambda n: False)
    m = view.manifold("brow", axes=(0, 2), cells=5)
    assert m.shape == (5, 5, 2, 3, 3) and model.decodes == 25
    assert m[4, 0, 0, 0, 0] == 255 and m[0, 4, 0, 0, 1] == 255
    view.manifold("brow", axes=(0, 2), cells=5)
    assert model.decodes == 25
    for bad in ({"axes": (0, 0)}, {"axes": (0, 3)}, {"cells": 1}, {"cells": 99}, {"view": (4.0, -4.0)}):
        with pytest.raises(ValueError):
            view.manifold("brow", **bad)
    with pytest.raises(KeyError):
        view.manifold("nose")
    assert view.regions() == {"brow": {"dims": 3, "bounds": [[-4.0, 4.0]] * 3}}


def test_wait_frame_wakes_on_an_offer_and_skips_seen_frames():
    view = ServerView({}, lambda n: None, lambda n: False)
    assert view.wait_frame(-1, 0.0) is None
    view.offer(frame(0))
    assert view.wait_frame(-1, 0.0).seq == 0 and view.wait_frame(0, 0.0) is None
    offered = threading.Event()

    def later():
        offered.wait()
        view.offer(frame(1))
    t = threading.Thread(target=later)
    t.start()
    offered.set()
    got = returns(view.wait_frame, 0, 60.0, what="wait_frame woken by offer")
    t.join()
    assert got.seq == 1 and view.latest_frame().seq == 1
