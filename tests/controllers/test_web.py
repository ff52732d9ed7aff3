"""The web controller without a browser: real HTTP and WebSocket requests (aiohttp's client) against a
WebController on a free loopback port, with a real control state, a ServerView fed fake frames and a
fake show.  The page in a real browser is test_web_browser.py."""

from __future__ import annotations

import asyncio
import io
import json
import threading

import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp")

from facerig.control.midimap import LearnHub  # noqa: E402
from facerig.control.source import ControllerContext  # noqa: E402
from facerig.control.state import ControlState, SmoothingConfig  # noqa: E402
from facerig.runtime.view import ServerView  # noqa: E402
from facerig.sinks.base import Frame  # noqa: E402
from facerig_controllers import web as webmod  # noqa: E402
from facerig_controllers.web import WebController, tile_manifold  # noqa: E402
from waiting import HANG_GUARD_S, wait_for  # noqa: E402

BOUNDS = {"eyes": [[-4, 4], [-4, 4]], "mouth": [[-5, 5], [-5, 5]], "brow": [[-4, 4]] * 3}


class FakeModel:
    """A region model: the patch's colour is its latent, so a manifold can be checked tile by tile."""

    def __init__(self, dims: int, bounds) -> None:
        self.latent_dim = dims
        self.latent_bounds = np.asarray(bounds, np.float32)
        self.decodes = 0

    def decode_batch(self, z):
        self.decodes += len(z)
        z = np.asarray(z, np.float32)
        p = np.zeros((len(z), 6, 10, 3), np.float32)
        p[..., 0] = ((z[:, 0] + 4) / 8)[:, None, None]
        p[..., 1] = ((z[:, 1] + 4) / 8)[:, None, None]
        return p, np.zeros((len(z), 4, 3), np.float32)


class FakeShow:
    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def names(self):
        return {"presets": ["smile"], "clips": ["blink"], "cues": ["1", "2.5"]}

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)

        def call(*args):
            from facerig.control.source import ShowError

            if args and args[0] == "nope":
                raise ShowError("unknown_preset", "no preset 'nope'")
            self.calls.append((name, *args))
            return "take-1" if name == "record_start" else None
        return call


class Rig:
    """A started WebController and what it writes to."""

    def __init__(self, options=None, show=True, grids=None, endpoint="127.0.0.1:0") -> None:
        self.state = ControlState(BOUNDS, SmoothingConfig(time_constant=0.0))
        self.models = {k: FakeModel(len(v), v) for k, v in BOUNDS.items()}
        self.grids = grids or {}
        self.pending: set[str] = set()
        self.view = ServerView(self.models, lambda n: self.grids.get(n), lambda n: n in self.pending)
        self.show = FakeShow() if show else None
        self.learn = LearnHub()
        self.status = {"fps": 30.0, "latents": {"mouth": [0.0, 0.0]}, "mixer": {"holders": {"mouth": None}}}
        ctx = ControllerContext(self.state, lambda: dict(self.status), show=self.show, view=self.view,
                                learn=self.learn)
        self.web = WebController(endpoint, ctx, options or {})
        self.web.start()
        self.base = f"http://127.0.0.1:{self.web.port}"
        self.seq = 0

    def offer(self, n: int = 1) -> None:
        for _ in range(n):
            pixels = np.full((32, 48, 3), self.seq % 255, np.uint8)
            self.view.offer(Frame(self.seq, 0.0, pixels, np.zeros((1, 3), np.float32), {"mouth": (1.0, 2.0)}, 0, 0.0))
            self.seq += 1

    def bad(self) -> dict[str, int]:
        return self.web.stats()["bad_by_reason"]

    def close(self) -> None:
        self.web.stop()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, HANG_GUARD_S))


async def until(pred) -> bool:
    """wait_for for coroutines: polls without blocking the client's loop (its sockets close on that loop)."""
    for _ in range(int(HANG_GUARD_S / 0.01)):
        if pred():
            return True
        await asyncio.sleep(0.01)
    return bool(pred())


async def fetch(method: str, url: str, **kw):
    async with aiohttp.ClientSession() as s, s.request(method, url, **kw) as res:
        return res.status, await res.read(), res


def post(rig: Rig, body, **headers):
    data = body if isinstance(body, str | bytes) else json.dumps(body)
    status, text, _ = run(fetch("POST", rig.base + "/api/control", data=data,
                                headers={"Content-Type": "application/json", **headers}))
    return status, json.loads(text) if text.startswith(b"{") else text


def target(rig: Rig, region: str) -> tuple[float, ...]:
    return rig.state.snapshot().targets[region]


# -- pages, status, GET --------------------------------------------------------------------------------------
def test_page_assets_and_status(rig):
    status, body, res = run(fetch("GET", rig.base + "/"))
    assert status == 200 and b"static/app.js" in body and "frame-ancestors 'none'" in res.headers["Content-Security-Policy"]
    for name in ("app.js", "style.css"):
        assert run(fetch("GET", rig.base + "/static/" + name))[0] == 200
    assert run(fetch("GET", rig.base + "/static/../web.py"))[0] == 404
    status, body, _ = run(fetch("GET", rig.base + "/status"))
    assert status == 200 and json.loads(body) == rig.status
    info = json.loads(run(fetch("GET", rig.base + "/api/regions"))[1])
    assert info["regions"]["brow"]["dims"] == 3 and info["view"] == [-4.0, 4.0]
    assert info["show"]["cues"] == ["1", "2.5"] and info["token_required"] is False


def test_no_state_change_by_get(rig):
    before = target(rig, "mouth")
    assert run(fetch("GET", rig.base + "/api/control?type=set&region=mouth&values=3,3"))[0] == 405
    assert run(fetch("GET", rig.base + "/ws?type=set"))[0] in (400, 426)  # not a WebSocket handshake
    assert target(rig, "mouth") == before
    assert "web" not in rig.state.mixer_status()["sources"]


# -- controls: the same control state and mixer as every other source -------------------------------------------
def test_post_sets_latents_as_source_web(rig):
    assert post(rig, {"type": "set", "region": "mouth", "axes": [0, 1], "values": [1.5, -2]}) == (200, {"ok": True})
    assert target(rig, "mouth") == (1.5, -2.0)
    assert rig.state.mixer_status()["holders"]["mouth"] == "web"
    assert post(rig, {"type": "set", "region": "brow", "axes": [2, 0], "values": [3, 1]})[0] == 200
    assert target(rig, "brow") == (1.0, 0.0, 3.0)  # the axis left out (1) is held
    assert post(rig, {"type": "smoothing", "value": 0.25})[0] == 200
    assert rig.state.time_constant == 0.25


def test_bad_input_is_counted_and_changes_nothing(rig):
    before = dict(rig.state.snapshot().targets)
    cases = [
        ({"type": "set", "region": "nose", "values": [1, 1]}, "unknown_region"),
        ({"type": "set", "region": "mouth", "axes": [0, 1], "values": [1]}, "wrong_type"),
        ({"type": "set", "region": "mouth", "axes": [0, 7], "values": [1, 1]}, "bad_axis"),
        ({"type": "set", "region": "mouth", "axes": [0, True], "values": [1, 1]}, "bad_axis"),
        ({"type": "set", "region": "mouth", "axes": [0, 1], "values": ["x", 1]}, "wrong_type"),
        ('{"type": "set", "region": "mouth", "axes": [0, 1], "values": [NaN, 1]}', "not_finite"),
        ({"type": "smoothing", "value": -1}, "bad_smoothing"),
        ({"type": "teleport"}, "unknown_type"),
        ({"type": ["set"]}, "unknown_type"),  # found by the fuzz campaign: was a TypeError (a 500 here)
        ([1, 2], "not_object"),
        ("{not json", "malformed"),
        ({"type": "show", "call": "__class__"}, "unknown_call"),
        ({"type": "show", "call": "preset_recall", "args": [3]}, "wrong_type"),
        ({"type": "show", "call": "preset_recall", "args": ["nope"]}, "unknown_preset"),
    ]
    for body, reason in cases:
        status, reply = post(rig, body)
        assert status == 400 and reply["error"] == reason, (body, reply)
    assert rig.bad()["unknown_region"] == 1 and sum(rig.bad().values()) == len(cases)
    assert dict(rig.state.snapshot().targets) == before
    assert post(rig, "x" * (webmod.MAX_MESSAGE + 10))[0] == 413
    status, _ = post(rig, {"type": "set", "region": "mouth", "values": [1, 1]}, **{"Content-Type": "text/plain"})
    assert status == 415


def test_out_of_range_values_are_clamped_and_counted(rig):
    assert post(rig, {"type": "set", "region": "eyes", "axes": [0, 1], "values": [40, -1e9]})[0] == 200
    assert target(rig, "eyes") == (4.0, -4.0)
    assert rig.web.stats()["out_of_view"] == 2


def test_show_buttons_reach_the_show(rig):
    assert post(rig, {"type": "show", "call": "preset_recall", "args": ["smile"]})[0] == 200
    assert post(rig, {"type": "show", "call": "cue_go", "args": []})[0] == 200
    assert post(rig, {"type": "show", "call": "record_start", "args": []})[1] == {"ok": True, "result": "take-1"}
    assert rig.show.calls == [("preset_recall", "smile"), ("cue_go",), ("record_start",)]


def test_without_a_show_show_calls_are_counted():
    r = Rig(show=False)
    try:
        assert post(r, {"type": "show", "call": "clip_stop"})[1]["error"] == "no_show"
    finally:
        r.close()


# -- the guards: Host, Origin, token -----------------------------------------------------------------------------
def test_host_and_origin_checks(rig):
    status, _, _ = run(fetch("GET", rig.base + "/status", headers={"Host": "attacker.example:80"}))
    assert status == 421 and rig.bad()["bad_host"] == 1  # a DNS-rebinding page names its own host
    assert run(fetch("GET", rig.base + "/status", headers={"Host": f"localhost:{rig.web.port}"}))[0] == 200
    status, _ = post(rig, {"type": "set", "region": "mouth", "values": [3, 3]}, Origin="http://attacker.example")
    assert status == 403 and rig.bad()["bad_origin"] == 1 and target(rig, "mouth") == (0.0, 0.0)
    assert post(rig, {"type": "set", "region": "mouth", "values": [3, 3]}, Origin=rig.base)[0] == 200

    async def ws_from(origin):
        async with aiohttp.ClientSession() as s:
            try:
                async with s.ws_connect(rig.base + "/ws", origin=origin):
                    return "open"
            except aiohttp.WSServerHandshakeError as e:
                return e.status
    assert run(ws_from("http://attacker.example")) == 403
    assert run(ws_from(rig.base)) == "open"
    assert rig.bad()["bad_origin"] == 2


def test_a_token_when_asked_for_and_beyond_loopback():
    r = Rig(options={"require_token": True, "token": "s3cret-token"})
    try:
        assert run(fetch("GET", r.base + "/status"))[0] == 401 and r.bad()["bad_token"] == 1
        assert run(fetch("GET", r.base + "/status?token=wrong-token"))[0] == 401
        assert run(fetch("GET", r.base + "/status", headers={"X-Facerig-Token": "s3cret-token"}))[0] == 200

        async def page_then_api():
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:  # an IP host, as browsers
                async with s.get(r.base + "/?token=s3cret-token") as res:
                    assert res.status == 200
                    assert res.cookies[webmod.TOKEN_COOKIE]["samesite"] == "Strict"
                async with s.get(r.base + "/api/regions") as res:  # the cookie carries the token on
                    return res.status
        assert run(page_then_api()) == 200
        assert r.web.url.endswith("?token=s3cret-token") and r.web.stats()["token_required"]
    finally:
        r.close()
    wide = Rig(endpoint="0.0.0.0:0")
    try:
        assert wide.web.token is not None and len(wide.web.token) >= 16  # random, printed in the log
        from facerig.runtime.server import _web_line

        assert "token required" in _web_line(wide.web.stats())
    finally:
        wide.close()


def test_loopback_names():
    assert webmod._is_loopback("127.0.0.1") and webmod._is_loopback("::1") and webmod._is_loopback("localhost")
    assert not webmod._is_loopback("0.0.0.0") and not webmod._is_loopback("192.168.1.5")
    assert webmod._loopback_host("localhost:8000") and webmod._loopback_host("[::1]:8000")
    assert webmod._loopback_host("127.0.0.1") and not webmod._loopback_host("evil.example:8000")
    assert not webmod._loopback_host(None)


# -- the WebSocket: state, preview, floods, disconnects, many tabs ---------------------------------------------------
def decode_preview(data: bytes) -> tuple[dict, np.ndarray]:
    from PIL import Image

    n = int.from_bytes(data[:4], "little")
    header = json.loads(data[4:4 + n])
    return header, np.asarray(Image.open(io.BytesIO(data[4 + n:])))


async def receive(ws, want: str):
    """The next message of a kind ('state', 'reply', 'frame'), skipping others."""
    while True:
        msg = await ws.receive()
        if msg.type == aiohttp.WSMsgType.BINARY and want == "frame":
            return msg.data
        if msg.type == aiohttp.WSMsgType.TEXT and json.loads(msg.data)["type"] == want:
            return json.loads(msg.data)
        if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
            return msg


def feed_frames(rig: Rig, stop: threading.Event) -> threading.Thread:
    def loop():
        while not stop.wait(0.01):
            rig.offer()
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def test_websocket_state_controls_and_preview(rig):
    stop = threading.Event()

    async def session():
        async with aiohttp.ClientSession() as s, s.ws_connect(rig.base + "/ws") as ws:
            state = await receive(ws, "state")
            assert state["latents"] == {"mouth": [0.0, 0.0]} and "figures" in state
            await ws.send_str(json.dumps({"type": "set", "region": "mouth", "axes": [0, 1], "values": [2, 3]}))
            await ws.send_str(json.dumps({"type": "set", "region": "nose", "values": [2, 3]}))
            reply = await receive(ws, "reply")
            assert reply["error"] == "unknown_region"
            header, pixels = decode_preview(await receive(ws, "frame"))
            assert header["latents"] == {"mouth": [1.0, 2.0]} and pixels.shape == (32, 48, 3)
            return header["seq"]

    feeder = feed_frames(rig, stop)
    try:
        run(session())
    finally:
        stop.set()
        feeder.join()
    assert target(rig, "mouth") == (2.0, 3.0)
    st = rig.web.stats()
    assert st["preview_encoded"] >= 1 and st["preview_sent"] >= 1 and st["pages_opened"] == 1
    assert wait_for(lambda: rig.web.stats()["pages"] == 0)
    assert rig.web.stats().get("disconnects", 0) == 0  # it said goodbye


def test_nothing_is_encoded_unless_a_page_watches(rig):
    rig.offer(5)
    assert rig.web.stats().get("preview_encoded", 0) == 0

    async def paused():
        async with aiohttp.ClientSession() as s, s.ws_connect(rig.base + "/ws") as ws:
            await ws.send_str(json.dumps({"type": "preview", "on": False}))
            await ws.send_str(json.dumps({"type": "smoothing", "value": 0.1}))  # a marker: the first was handled
            assert await until(lambda: rig.state.time_constant == 0.1)
            await asyncio.sleep(0.3)  # the newest frame may have been encoded as the page connected
            encoded = rig.web.stats().get("preview_encoded", 0)
            rig.offer(20)
            await asyncio.sleep(0.3)  # give a wrongly running encoder the chance to show itself
            return encoded, rig.web.stats().get("preview_encoded", 0)
    before, after = run(paused())
    assert before == after


def test_a_flood_is_dropped_and_counted_the_page_stays(rig):
    async def flood():
        async with aiohttp.ClientSession() as s, s.ws_connect(rig.base + "/ws") as ws:
            for i in range(3000):
                await ws.send_str(json.dumps({"type": "set", "region": "mouth", "values": [i % 4, 1]}))
            assert await until(lambda: rig.web.stats().get("received", 0) >= 3000)
            await asyncio.sleep(2.1)  # the bucket refills: the same page is heard again
            await ws.send_str(json.dumps({"type": "set", "region": "mouth", "values": [-3, -3]}))
            assert await until(lambda: target(rig, "mouth") == (-3.0, -3.0))
            return ws.closed
    assert run(flood()) is False
    assert rig.bad()["flood"] >= 3000 - 2 * rig.web.messages_per_s - 1000  # most of a burst beyond the bucket


def test_an_oversized_message_closes_that_page_only(rig):
    async def big():
        async with aiohttp.ClientSession() as s, s.ws_connect(rig.base + "/ws") as ws:
            await ws.send_str("x" * (webmod.MAX_MESSAGE + 100))
            msg = await receive(ws, "never")
            return msg.type
    assert run(big()) in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR)
    assert wait_for(lambda: rig.web.stats()["pages"] == 0)
    assert post(rig, {"type": "set", "region": "mouth", "values": [1, 1]})[0] == 200


def test_many_tabs_are_bounded_and_a_vanished_one_is_counted():
    r = Rig(options={"max_pages": 2})
    stop = threading.Event()
    feeder = feed_frames(r, stop)

    async def tabs():
        async with aiohttp.ClientSession() as s:
            a = await s.ws_connect(r.base + "/ws")
            b = await s.ws_connect(r.base + "/ws")
            with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                await s.ws_connect(r.base + "/ws")
            assert refused.value.status == 503
            await receive(a, "frame")
            # A browser that disconnects mid-stream: its socket goes away without a closing handshake.
            a._response.connection.transport.abort()
            assert await until(lambda: r.web.stats()["pages"] == 1)
            assert r.web.stats()["disconnects"] == 1
            sent = r.web.stats()["preview_sent"]
            await receive(b, "frame")  # the other page streams on
            assert await until(lambda: r.web.stats()["preview_sent"] > sent)
            await b.close()
    try:
        run(tabs())
    finally:
        stop.set()
        feeder.join()
        r.close()
    assert r.bad()["too_many_pages"] == 1
    assert r.web.stats()["pages_opened"] == 2


# -- manifolds ---------------------------------------------------------------------------------------------------
def test_manifold_images(rig):
    status, body, res = run(fetch("GET", rig.base + "/api/manifold/mouth"))
    assert status == 200 and res.content_type == "image/jpeg"
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(body)))
    th, tw = img.shape[0] // webmod.CELLS, img.shape[1] // webmod.CELLS
    # Axis 0 grows to the right (red), axis 1 upwards (green): the top-right tile is (+4, +4).
    top_right = img[th // 2, -tw // 2].astype(int)
    bottom_left = img[-th // 2, tw // 2].astype(int)
    assert top_right[0] > 200 and top_right[1] > 200 and bottom_left[0] < 40 and bottom_left[1] < 40
    decodes = rig.models["mouth"].decodes
    assert run(fetch("GET", rig.base + "/api/manifold/mouth"))[0] == 200
    assert rig.models["mouth"].decodes == decodes  # decoded once, then cached
    assert run(fetch("GET", rig.base + "/api/manifold/brow?axes=2,0"))[0] == 200
    assert run(fetch("GET", rig.base + "/api/manifold/nose"))[0] == 404
    assert run(fetch("GET", rig.base + "/api/manifold/brow?axes=1,1"))[0] == 400
    assert run(fetch("GET", rig.base + "/api/manifold/brow?axes=a"))[0] == 400
    assert rig.bad()["unknown_region"] == 1 and rig.bad()["bad_value"] == 2
    rig.pending.add("eyes")  # its grid is being built: ask again later
    status, body, res = run(fetch("GET", rig.base + "/api/manifold/eyes"))
    assert status == 503 and res.headers["Retry-After"] == "1" and rig.models["eyes"].decodes == 0


def test_tile_manifold_orientation():
    p = np.zeros((3, 3, 4, 8, 3), np.uint8)
    p[2, 0] = 255  # axis 0 high, axis 1 low: the bottom-right tile
    img = tile_manifold(p)
    th, tw = img.shape[0] // 3, img.shape[1] // 3
    assert tw / th == pytest.approx(2.0, rel=0.1)
    assert img[-1, -1].min() == 255 and img[0, 0].max() == 0


# -- MIDI learn from the page ------------------------------------------------------------------------------------
def test_midi_learn_from_the_page(tmp_path, rig):
    from facerig_controllers.midi import LEARN_SETTLE_S, MidiController

    assert post(rig, {"type": "learn", "region": "mouth", "axis": 1})[1]["error"] == "no_midi"  # nobody serves it
    show = tmp_path / "show"
    show.mkdir()
    ctx = ControllerContext(rig.state, lambda: {}, learn=rig.learn)
    midi = MidiController("all", ctx, {"show_dir": str(show)})
    midi.load_mapping()
    rig.learn.attach("fake")
    status, reply = post(rig, {"type": "learn", "region": "mouth", "axis": 1})
    assert status == 200 and reply["learn"]["state"] == "listening"
    midi.learn_tick(now=0.0)
    for v in range(0, 128, 8):  # the user sweeps CC 30 on channel 2
        midi.feed([0xB1, 30, v])
    assert target(rig, "mouth") == (0.0, 0.0)  # while learning, the control drives nothing
    midi.learn_tick(now=midi._last_learn_move + LEARN_SETTLE_S + 0.01)
    state = rig.learn.state()
    assert state["state"] == "learnt" and "cc 30" in state["detail"], state
    assert (show / "midi.toml").is_file() and midi.mapping_file == show / "midi.toml"
    midi.feed([0xB1, 30, 127])  # now it moves the axis it was learnt for
    assert target(rig, "mouth")[1] == pytest.approx(4.0)
    rig.learn.request("mouth", 0, timeout_s=0.0)
    midi.learn_tick()
    assert rig.learn.state()["state"] == "failed"  # nothing moved in time


# -- properties (issue 15 part 5): random paths, queries, bodies and WebSocket messages never give a 5xx,
# never break the server, and never put a value outside the bounds into the control state --------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

FUZZ = settings(max_examples=80, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
_chars = st.characters(blacklist_categories=("Cs",))
_paths = st.one_of(
    st.sampled_from(["/", "/status", "/api/regions", "/api/manifold/mouth", "/api/manifold/nose", "/api/control",
                     "/static/app.js", "/static/../../etc/passwd", "/static/%2e%2e%2fetc", "/ws", "/favicon.ico"]),
    st.builds(lambda s: "/" + s, st.text(st.characters(min_codepoint=33, max_codepoint=126), max_size=30)))


@pytest.fixture(scope="module")
def fuzz_rig():
    r = Rig()
    yield r
    r.close()


async def _request(base: str, method: str, path: str, body: bytes, ctype: str) -> int:
    async with aiohttp.ClientSession() as s:
        async with s.request(method, base + path, data=body, headers={"Content-Type": ctype},
                             allow_redirects=False) as res:
            await res.read()
            return res.status


@FUZZ
@given(st.sampled_from(["GET", "POST", "PUT", "DELETE", "HEAD"]), _paths, st.binary(max_size=300),
       st.sampled_from(["application/json", "text/plain", "application/x-www-form-urlencoded", ""]))
def test_http_requests_never_give_a_server_error(fuzz_rig, method, path, body, ctype):
    rig = fuzz_rig
    try:
        status = asyncio.run(asyncio.wait_for(_request(rig.base, method, path, body, ctype), HANG_GUARD_S))
    except aiohttp.InvalidURL:
        return  # the client refused to send it
    assert status < 500, (method, path, status)


async def _ws(base: str, messages: list[str | bytes]) -> None:
    async with aiohttp.ClientSession() as s, s.ws_connect(base + "/ws") as ws:
        for m in messages:
            if isinstance(m, bytes):
                await ws.send_bytes(m)
            else:
                await ws.send_str(m)
        await ws.close()


@FUZZ
@given(st.lists(st.one_of(st.text(_chars, max_size=120), st.binary(max_size=120),
                          st.sampled_from(['{"type": "set", "region": "mouth", "axes": [0, 1], "values": [1, 2]}',
                                           '{"type": "set", "region": "mouth", "values": ["x", null]}',
                                           '{"type": "preset", "name": "nope"}', '{"type": 5}', "[]", "null"])),
                max_size=6))
def test_websocket_messages_never_break_the_page_server(fuzz_rig, messages):
    rig = fuzz_rig
    asyncio.run(asyncio.wait_for(_ws(rig.base, messages), HANG_GUARD_S))
    status = asyncio.run(asyncio.wait_for(_request(rig.base, "GET", "/status", b"", ""), HANG_GUARD_S))
    assert status == 200
    for v in rig.state.snapshot().targets["mouth"]:
        assert -4.0 <= v <= 4.0
