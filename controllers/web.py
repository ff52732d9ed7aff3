"""The control page (SPEC §4: http://127.0.0.1:8000): the paper's interface in a browser.

One panel per region shows its learned manifold as decoded patches on a grid over -4..+4 (a click or a
drag sets the latent; the current point is marked live whichever source moves it, and the panel names
the source that holds the region), a live preview of the rendered face (JPEG over a WebSocket), the
status figures, smoothing, the show's presets, clips, cues and record buttons, and MIDI learn (click an
axis, move a control).  ``GET /status`` is the JSON of ``/facerig/status``.

The page's controls are this controller's events: they reach the same control state as OSC and MIDI,
as source ``web``, so the mixer's rules apply to them.

Threads: aiohttp runs on an asyncio loop of its own thread (``facerig-web-0``); the preview is encoded
on another (``facerig-web-1``) at most ``preview_fps`` times a second, only while a page watches, from the
newest frame the render loop offered (:class:`facerig.control.source.ViewSource`; the loop itself only
stores a reference).  Each page has a one-frame slot: a page that reads slowly gets fewer frames (the
older one is dropped, counted), never a queue, and never slows the loop or the other pages.

Safe by default: no GET changes state (controls arrive over the WebSocket, or as ``POST /api/control``
with a JSON body); the WebSocket and POSTs check their ``Origin`` against the page's own; on loopback
the ``Host`` must be a loopback name (a DNS-rebinding page cannot reach it); bound beyond loopback every
request needs the token (``?token=``, then a SameSite=Strict cookie), and the status line says so.
Bad input (unknown regions, wrong types, NaN, unknown message types, a flood beyond ``messages_per_s``,
oversized messages, a bad Origin, Host or token, more pages than ``max_pages``) is dropped and counted.
"""

from __future__ import annotations

import asyncio
import collections
import io
import ipaddress
import json
import logging
import math
import secrets
import socket
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar

from facerig import ControlEvent, Controller, ControllerContext, FacerigError
from facerig.control.source import ShowError, parse_host_port
from facerig.wire import control as wire_control

log = logging.getLogger(__name__)

STATIC = Path(__file__).with_name("webpage")
PAGE_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
VIEW = (-4.0, 4.0)  # the paper's preview range of every latent axis
CELLS = 9  # manifold tiles per axis (a tile every unit over -4..+4)
TILE_AREA = 48 * 48  # pixels per manifold tile; its aspect is the patch's
STATE_EVERY_S = 0.1  # state pushes (latents, holders, figures) to each page
MAX_MESSAGE = 16 * 1024  # bytes of one WebSocket message or POST body from a page
TOKEN_COOKIE = "facerig_token"
#: Show calls a page may make, with the argument types each takes (in order; trailing ones optional).
SHOW_CALLS: Mapping[str, tuple[type, ...]] = {
    "preset_recall": (str, float), "preset_save": (str,), "clip_play": (str, bool), "clip_stop": (),
    "record_start": (str,), "record_stop": (), "cue_go": (str,), "cue_stop": (str,), "all_off": (),
}


class _Page:
    """One open WebSocket: its latest-only slots for a preview frame and a state message."""

    def __init__(self, ws: Any, rate: float) -> None:
        self.ws = ws
        self.preview = True
        self.frame: bytes | None = None
        self.state: str | None = None
        self.wake = asyncio.Event()
        self.tokens = 2.0 * rate  # token bucket against floods: ``rate`` a second, bursts of twice that
        self.rate = rate
        self.filled = time.monotonic()

    def allow(self) -> bool:
        now = time.monotonic()
        self.tokens = min(2.0 * self.rate, self.tokens + (now - self.filled) * self.rate)
        self.filled = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class WebController(Controller):
    """The web page, its WebSocket and ``GET /status``.  Options: ``[web]`` of the serve config."""

    name: ClassVar[str] = "web"
    flag: ClassVar[str] = "--web"
    default_endpoint: ClassVar[str] = "127.0.0.1:8000"
    source: ClassVar[str] = "web"

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None) -> None:
        super().__init__(endpoint or self.default_endpoint, context, options)
        o = self.options
        self.preview_fps = float(o.get("preview_fps", 30.0))
        self.preview_quality = int(o.get("preview_quality", 80))
        self.preview_width = int(o.get("preview_width", 512))
        self.max_pages = int(o.get("max_pages", 16))
        self.messages_per_s = float(o.get("messages_per_s", 240.0))
        self.extra_origins = frozenset(str(x).rstrip("/") for x in o.get("origins", ()))
        self._token_option = str(o.get("token", ""))
        self._require_token = bool(o.get("require_token", False))
        self.token: str | None = None
        self.host = ""
        self.port = 0
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopped: asyncio.Event | None = None
        self._pages: set[_Page] = set()
        self._watching = threading.Event()  # a page wants the preview: only then is anything encoded
        self._encode_ms: collections.deque[float] = collections.deque(maxlen=300)
        self._manifolds: dict[tuple[str, int, int], bytes] = {}
        self._manifold_lock = threading.Lock()
        self._page_cache: dict[str, bytes] = {}

    # -- lifecycle -----------------------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            import aiohttp  # noqa: F401 - fail here, at start, with a clear line
        except ImportError:
            raise FacerigError("web: the web page needs aiohttp (pip install aiohttp), or use --web none") from None
        try:
            host, port = parse_host_port(self.endpoint, self.flag)
        except ValueError as e:
            raise FacerigError(str(e)) from None
        for f in ("index.html", *PAGE_FILES):
            try:
                self._page_cache[f] = (STATIC / f).read_bytes()
            except OSError as e:
                raise FacerigError(f"web: the page's file {STATIC / f} is missing ({e.strerror}); reinstall facerig "
                                   f"or use {self.flag} none") from None
        try:
            info = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
        except socket.gaierror as e:
            raise FacerigError(f"web: cannot resolve {host}: {e.strerror}; use {self.flag} HOST:PORT") from None
        sock = socket.socket(info[0], socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(info[4])
            sock.listen(128)
        except OSError as e:
            sock.close()
            raise FacerigError(f"web: cannot bind {host}:{port}: {e.strerror}; choose another address with "
                               f"{self.flag} HOST:PORT (or {self.flag} none)") from None
        sock.setblocking(False)
        self._sock = sock
        self.host, self.port = host, sock.getsockname()[1]
        self.loopback = _is_loopback(host)
        if not self.loopback or self._require_token:
            self.token = self._token_option or secrets.token_urlsafe(16)
        log.info("web: the control page is at %s%s", self.url,
                 " (a token is required: bound beyond loopback)" if not self.loopback else "")

    @property
    def address(self) -> str:
        return self.url

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else ("[::1]" if self.host == "::" else self.host)
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def _extra_threads(self) -> list[Callable[[], None]]:
        return [self._encode_loop]

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        finally:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    async def _serve(self) -> None:
        from aiohttp import web

        self._stopped = asyncio.Event()
        if self.stopping.is_set():
            return
        app = web.Application(client_max_size=MAX_MESSAGE, middlewares=[self._make_guard()])
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/favicon.ico", self._no_content)
        app.router.add_get("/status", self._status)
        app.router.add_get("/api/regions", self._regions)
        app.router.add_get("/api/manifold/{region}", self._manifold)
        app.router.add_post("/api/control", self._post_control)
        app.router.add_get("/ws", self._websocket)
        runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await runner.setup()
        site = web.SockSite(runner, self._sock)
        await site.start()
        states = asyncio.ensure_future(self._state_loop())
        try:
            await self._stopped.wait()
        finally:
            states.cancel()
            for page in list(self._pages):
                await _quietly(page.ws.close(code=1001, message=b"facerig is shutting down"))
            await runner.cleanup()

    def _wake(self) -> None:
        loop, stopped = self._loop, self._stopped
        if loop is not None and stopped is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stopped.set)
            except RuntimeError:  # the loop closed meanwhile
                pass
        self._watching.set()  # the encoder notices ``stopping``

    def _close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def stats(self) -> dict[str, Any]:
        s = super().stats()
        ms = sorted(self._encode_ms)
        s.update({"url": self.url.split("?")[0] if self.port else None, "token_required": self.token is not None,
                  "pages": len(self._pages),
                  "preview_encode_ms_p50": round(ms[len(ms) // 2], 2) if ms else None})
        return s

    # -- the guard in front of every request ---------------------------------------------------------------
    def _refuse(self, reason: str, status: int, text: str) -> Any:
        from aiohttp import web

        self.count_bad(reason, text)
        return web.Response(status=status, text=text + "\n")

    def _check(self, request: Any) -> Any | None:
        """A refusal for a request that fails the Host, token or (for state changes) Origin checks, else None."""
        if self.loopback and not _loopback_host(request.host):
            return self._refuse("bad_host", 421, f"Host {request.host!r}: this page answers to loopback names only")
        if self.token is not None:
            given = request.query.get("token") or request.headers.get("X-Facerig-Token") \
                or request.cookies.get(TOKEN_COOKIE) or ""
            if not secrets.compare_digest(given.encode(), self.token.encode()):
                return self._refuse("bad_token", 401, "this facerig needs its token: open the URL from its log "
                                                      "(http://HOST:PORT/?token=...)")
        if request.method != "GET" or request.path == "/ws":
            origin = request.headers.get("Origin")
            if origin is not None and origin.rstrip("/") not in {f"{request.scheme}://{request.host}",
                                                                  *self.extra_origins}:
                return self._refuse("bad_origin", 403, f"Origin {origin!r} is not this page's")
        return None

    def _make_guard(self) -> Any:
        """The middleware every request passes (an aiohttp ``@web.middleware``, made here so that this module
        imports without aiohttp)."""
        from aiohttp import web

        @web.middleware
        async def guard(request: Any, handler: Any) -> Any:
            refused = self._check(request)
            if refused is not None:
                return refused
            response = await handler(request)
            if self.token is not None and request.query.get("token"):
                response.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict", path="/")
            return response

        return guard

    # -- pages and assets --------------------------------------------------------------------------------------
    async def _index(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(body=self._page_cache["index.html"], content_type="text/html",
                            headers={"Cache-Control": "no-cache", "X-Frame-Options": "DENY",
                                     "Content-Security-Policy": "default-src 'self'; img-src 'self' blob:; "
                                                                "connect-src 'self'; frame-ancestors 'none'"})

    async def _no_content(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(status=204)

    async def _static(self, request: Any) -> Any:
        from aiohttp import web

        name = request.match_info["name"]
        if name not in PAGE_FILES:
            raise web.HTTPNotFound()
        return web.Response(body=self._page_cache[name], content_type=PAGE_FILES[name],
                            headers={"Cache-Control": "no-cache"})

    async def _status(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(text=json.dumps(self.context.status(), default=_json_default),
                            content_type="application/json")

    def regions_info(self) -> dict[str, Any]:
        """What the page builds its panels from: regions, the view range, the show's names, MIDI learn."""
        view = self.context.view
        dims = self.context.target.region_dims
        regions = view.regions() if view is not None else {r: {"dims": d} for r, d in dims.items()}
        show = self.context.show
        names: dict[str, list[str]] = {}
        if show is not None:
            try:
                names = show.names()
            except Exception:  # noqa: BLE001 - a page without show buttons is still a page
                log.exception("web: the show's names")
        learn = self.context.learn
        return {"regions": regions, "view": list(VIEW), "cells": CELLS, "show": names if show is not None else None,
                "learn": learn.state() if learn is not None else {"available": False},
                "preview": self.context.view is not None, "token_required": self.token is not None}

    async def _regions(self, request: Any) -> Any:
        from aiohttp import web

        return web.json_response(self.regions_info())

    async def _manifold(self, request: Any) -> Any:
        from aiohttp import web

        region = request.match_info["region"]
        dims = self.context.target.region_dims
        if region not in dims or self.context.view is None:
            self.count_bad("unknown_region", f"manifold of {region!r}")
            raise web.HTTPNotFound(text=f"no region {region!r}\n")
        try:
            a0, a1 = (int(x) for x in request.query.get("axes", "0,1").split(","))
        except ValueError:
            self.count_bad("bad_value", f"manifold axes {request.query.get('axes')!r}")
            raise web.HTTPBadRequest(text="axes: two integers, e.g. axes=0,1\n") from None
        if not (0 <= a0 < dims[region] and 0 <= a1 < dims[region] and a0 != a1):
            self.count_bad("bad_value", f"manifold axes {a0},{a1} of {region}")
            raise web.HTTPBadRequest(text=f"axes: two different axes of 0..{dims[region] - 1}\n")
        loop = asyncio.get_running_loop()
        # Decoding (where there is no grid) and tiling run off the loop, so other pages are not held up.
        image = await loop.run_in_executor(None, self.manifold_jpeg, region, a0, a1)
        if image is None:
            return web.json_response({"pending": True, "detail": "the region's latent grid is being built"},
                                     status=503, headers={"Retry-After": "1"})
        return web.Response(body=image, content_type="image/jpeg", headers={"Cache-Control": "no-cache"})

    def manifold_jpeg(self, region: str, a0: int, a1: int) -> bytes | None:
        """The manifold as one image: tile (row r, column c) is axis a0 = view[c], a1 = view[-1 - r] (+ up)."""
        key = (region, a0, a1)
        with self._manifold_lock:
            if key in self._manifolds:
                return self._manifolds[key]
        assert self.context.view is not None
        patches = self.context.view.manifold(region, (a0, a1), CELLS, VIEW)
        if patches is None:
            return None
        image = tile_manifold(patches)
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(image).save(buf, "JPEG", quality=90)
        data = buf.getvalue()
        with self._manifold_lock:
            self._manifolds[key] = data
        return data

    # -- control messages (WebSocket and POST) ------------------------------------------------------------------
    async def _post_control(self, request: Any) -> Any:
        from aiohttp import web

        if request.content_type != "application/json":
            return self._refuse("wrong_type", 415, "POST /api/control takes application/json")
        try:
            body = await request.read()
        except web.HTTPRequestEntityTooLarge:
            return self._refuse("oversize", 413, f"a control message is at most {MAX_MESSAGE} bytes")
        self.count("received")
        result = self.handle_text(body.decode("utf-8", "replace"), None)
        return web.json_response(result, status=200 if result.get("ok") else 400)

    def handle_text(self, text: str, page: _Page | None) -> dict[str, Any]:
        """One control message from a page (JSON) -> applied, or dropped and counted; the answer for POST."""
        try:
            msg = json.loads(text)
        except (ValueError, RecursionError):
            return self._refused("malformed", "not JSON")
        if not isinstance(msg, dict):
            return self._refused("not_object", f"expected an object, got {type(msg).__name__}")
        kind = msg.get("type")
        handler = {"set": self._set, "smoothing": self._smoothing, "show": self._show_call, "learn": self._learn,
                   "learn_cancel": self._learn_cancel, "preview": self._preview}.get(kind) \
            if isinstance(kind, str) else None  # a list as the type is unhashable (found by the fuzz campaign)
        if handler is None:
            return self._refused("unknown_type", f"message type {kind!r}")
        try:
            return handler(msg, page)
        except _Bad as e:
            return self._refused(e.reason, e.detail)

    def _refused(self, reason: str, detail: str) -> dict[str, Any]:
        self.count_bad(reason, detail)
        return {"ok": False, "error": reason, "detail": detail}

    def _set(self, msg: dict[str, Any], page: _Page | None) -> dict[str, Any]:
        region, axes, values = msg.get("region"), msg.get("axes", [0, 1]), msg.get("values")
        dims = self.context.target.region_dims
        if not isinstance(region, str) or region not in dims:
            raise _Bad("unknown_region", f"no region {region!r}")
        if not (isinstance(axes, list) and isinstance(values, list) and len(axes) == len(values) and axes):
            raise _Bad("wrong_type", "set: axes and values must be lists of the same length")
        if len(axes) > dims[region] or len(set(map(repr, axes))) != len(axes):
            raise _Bad("too_many_axes", f"set: {len(axes)} axes for {region}")
        triples = []
        for a, v in zip(axes, values, strict=True):
            if not isinstance(a, int) or isinstance(a, bool) or not 0 <= a < dims[region]:
                raise _Bad("bad_axis", f"{region} has axes 0..{dims[region] - 1}, got {a!r}")
            try:
                x = wire_control.check_number(v, f"{region}[{a}]")
            except wire_control.ControlDecodeError as e:
                raise _Bad(e.reason, e.detail) from None
            if not VIEW[0] - 1e-9 <= x <= VIEW[1] + 1e-9:
                self.count("out_of_view")  # still applied: the control state clamps to the model's bounds
            triples.append((region, a, x))
        self.emit(ControlEvent(self.source, tuple(triples)))
        return {"ok": True}

    def _smoothing(self, msg: dict[str, Any], page: _Page | None) -> dict[str, Any]:
        try:
            tau = wire_control.check_smoothing(msg.get("value"))
        except wire_control.ControlDecodeError as e:
            raise _Bad(e.reason, e.detail) from None
        if tau > 10:
            raise _Bad("bad_smoothing", f"smoothing {tau} s: at most 10")
        self.context.target.set_smoothing(tau)
        self.count("smoothing")
        return {"ok": True}

    def _show_call(self, msg: dict[str, Any], page: _Page | None) -> dict[str, Any]:
        call, args = msg.get("call"), msg.get("args", [])
        types = SHOW_CALLS.get(call) if isinstance(call, str) else None
        if types is None:
            raise _Bad("unknown_call", f"show call {call!r}")
        if not isinstance(args, list) or len(args) > len(types):
            raise _Bad("wrong_arg_count", f"{call} takes up to {len(types)} arguments")
        clean: list[Any] = []
        for a, t in zip(args, types, strict=False):
            if t is float and isinstance(a, int | float) and not isinstance(a, bool) and math.isfinite(a) and a >= 0:
                clean.append(float(a))
            elif t is bool and isinstance(a, bool) or t is str and isinstance(a, str) and 0 < len(a) <= 200:
                clean.append(a)
            else:
                raise _Bad("wrong_type", f"{call}: {a!r} is not a {t.__name__}")
        show = self.context.show
        if show is None:
            raise _Bad("no_show", f"{call}: facerig serve runs without a show folder")
        try:
            result = getattr(show, call)(*clean)
        except ShowError as e:
            raise _Bad(e.reason, e.detail) from None
        self.count("show_commands")
        return {"ok": True, **({"result": result} if isinstance(result, str) else {})}

    def _learn(self, msg: dict[str, Any], page: _Page | None) -> dict[str, Any]:
        region, axis = msg.get("region"), msg.get("axis")
        dims = self.context.target.region_dims
        if not isinstance(region, str) or region not in dims:
            raise _Bad("unknown_region", f"no region {region!r}")
        if not isinstance(axis, int) or isinstance(axis, bool) or not 0 <= axis < dims[region]:
            raise _Bad("bad_axis", f"{region} has axes 0..{dims[region] - 1}, got {axis!r}")
        hub = self.context.learn
        if hub is None:
            raise _Bad("no_midi", "MIDI learn is not available in this runtime")
        try:
            return {"ok": True, "learn": hub.request(region, axis)}
        except ValueError as e:
            raise _Bad("no_midi", str(e)) from None

    def _learn_cancel(self, msg: dict[str, Any], page: _Page | None) -> dict[str, Any]:
        if self.context.learn is not None:
            self.context.learn.cancel()
        return {"ok": True}

    def _preview(self, msg: dict[str, Any], page: _Page | None) -> dict[str, Any]:
        on = msg.get("on")
        if not isinstance(on, bool):
            raise _Bad("wrong_type", "preview: on must be true or false")
        if page is not None:
            page.preview = on
            self._update_watching()
        return {"ok": True}

    # -- the WebSocket ---------------------------------------------------------------------------------------
    async def _websocket(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        if len(self._pages) >= self.max_pages:
            return self._refuse("too_many_pages", 503, f"{self.max_pages} pages are open already ([web] max_pages)")
        ws = web.WebSocketResponse(max_msg_size=MAX_MESSAGE, heartbeat=10.0, compress=False)
        await ws.prepare(request)
        page = _Page(ws, self.messages_per_s)
        self._pages.add(page)
        self.count("pages_opened")
        self._update_watching()
        sender = asyncio.ensure_future(self._send_loop(page))
        self._queue_state(page, self._state_text())
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self.count("received")
                    if not page.allow():
                        self.count_bad("flood", f"more than {self.messages_per_s:g} messages a second from a page")
                        continue
                    result = self.handle_text(msg.data, page)
                    if not result.get("ok") or "learn" in result or "result" in result:
                        self._queue_state(page, json.dumps({"type": "reply", **result}, default=_json_default))
                elif msg.type == WSMsgType.BINARY:
                    self.count("received")
                    self.count_bad("wrong_type", "binary WebSocket message")
                elif msg.type == WSMsgType.ERROR:
                    exc = ws.exception()
                    if exc is not None and "size" in str(exc).lower():
                        self.count_bad("oversize", f"a WebSocket message over {MAX_MESSAGE} bytes")
                    break
            if ws.close_code not in (1000, 1001, 1009):  # not a closing handshake: the page vanished mid-stream
                self.count("disconnects")
        except (ConnectionError, asyncio.CancelledError):
            self.count("disconnects")
        finally:
            self._pages.discard(page)
            self._update_watching()
            sender.cancel()
            await _quietly(ws.close())
        return ws

    def _queue_state(self, page: _Page, text: str) -> None:
        page.state = text
        page.wake.set()

    async def _send_loop(self, page: _Page) -> None:
        """Send what the page's slots hold, newest only; a page that vanishes ends this quietly."""
        ws = page.ws
        try:
            while not ws.closed:
                await page.wake.wait()
                page.wake.clear()
                state, page.state = page.state, None
                frame, page.frame = page.frame, None
                if state is not None:
                    await ws.send_str(state)
                if frame is not None:
                    await ws.send_bytes(frame)
                    self.count("preview_sent")
        except (ConnectionError, RuntimeError):  # closed mid-send (aiohttp raises either): counted by the reader
            pass
        except asyncio.CancelledError:
            pass

    def _update_watching(self) -> None:
        if any(p.preview for p in self._pages):
            self._watching.set()
        else:
            self._watching.clear()

    def _state_text(self) -> str:
        st = self.context.status()
        learn = self.context.learn
        mixer = st.get("mixer") or {}
        sinks = st.get("sinks") or {}
        sources = st.get("sources") or {}
        return json.dumps({
            "type": "state", "t": time.time(), "latents": st.get("latents", {}), "holders": mixer.get("holders", {}),
            "mixer_mode": mixer.get("mode"),
            "figures": {"fps": st.get("fps"), "frame_ms_p50": st.get("frame_ms_p50"),
                        "latency_ms_p50": st.get("latency_ms_p50"), "late_frames": st.get("late_frames"),
                        "dropped": {k: v.get("dropped", 0) for k, v in sinks.items() if isinstance(v, dict)},
                        "bad": {k: v.get("bad", 0) for k, v in sources.items() if isinstance(v, dict)},
                        "sources": {k: v for k, v in (mixer.get("sources") or {}).items()}},
            "smoothing": st.get("smoothing"), "show": _show_summary(st.get("show")),
            "learn": learn.state() if learn is not None else {"available": False},
        }, default=_json_default)

    async def _state_loop(self) -> None:
        while True:
            await asyncio.sleep(STATE_EVERY_S)
            if not self._pages:
                continue
            text = self._state_text()
            for page in list(self._pages):
                self._queue_state(page, text)

    # -- the preview (its own thread) ---------------------------------------------------------------------------
    def _encode_loop(self) -> None:
        view = self.context.view
        if view is None:
            return
        period = 1.0 / self.preview_fps
        last_seq, next_t = -1, 0.0
        while not self.stopping.is_set():
            if not self._watching.wait(0.5):
                continue
            frame = view.wait_frame(last_seq, 0.25)
            if frame is None or self.stopping.is_set() or not self._watching.is_set():
                continue
            now = time.monotonic()
            if now < next_t:  # at most preview_fps: wait out the slot, then take the newest frame
                if self.stopping.wait(next_t - now):
                    return
                frame = view.latest_frame() or frame
                now = time.monotonic()
            next_t = max(next_t + period, now)
            last_seq = frame.seq
            t0 = time.perf_counter()
            data = self.encode_preview(frame)
            self._encode_ms.append((time.perf_counter() - t0) * 1e3)
            self.count("preview_encoded")
            loop = self._loop
            if loop is None or loop.is_closed():
                continue
            try:
                loop.call_soon_threadsafe(self._broadcast, data)
            except RuntimeError:  # the loop is closing
                return

    def encode_preview(self, frame: Any) -> bytes:
        """One WebSocket preview message: a 4-byte little-endian header length, the JSON header, the JPEG."""
        from PIL import Image

        img = Image.fromarray(frame.pixels)
        if img.width > self.preview_width:
            img = img.resize((self.preview_width, round(img.height * self.preview_width / img.width)),
                             Image.Resampling.BILINEAR)
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=self.preview_quality)
        header = json.dumps({"seq": frame.seq, "t": frame.t,
                             "latents": {k: [round(float(x), 4) for x in v] for k, v in frame.latents.items()}},
                            separators=(",", ":")).encode()
        return len(header).to_bytes(4, "little") + header + buf.getvalue()

    def _broadcast(self, data: bytes) -> None:
        for page in self._pages:
            if not page.preview:
                continue
            if page.frame is not None:
                self.count("preview_dropped")  # the page had not taken the previous one: drop it
            page.frame = data
            page.wake.set()


class _Bad(ValueError):
    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


def tile_manifold(patches: Any) -> Any:
    """(n, n, h, w, 3) uint8 patches ([i, j]: axis 0 = i-th value, axis 1 = j-th) -> one (n*th, n*tw, 3) image
    with axis 0 growing to the right and axis 1 upwards; tiles keep the patch's aspect at ~TILE_AREA pixels."""
    import numpy as np
    from PIL import Image

    n, _, h, w = patches.shape[:4]
    tw = max(8, round(math.sqrt(TILE_AREA * w / h)))
    th = max(8, round(TILE_AREA / tw))
    out = np.empty((n * th, n * tw, 3), np.uint8)
    for i in range(n):
        for j in range(n):
            tile = np.asarray(Image.fromarray(patches[i, j]).resize((tw, th), Image.Resampling.BOX))
            r = n - 1 - j
            out[r * th:(r + 1) * th, i * tw:(i + 1) * tw] = tile
    return out


def _is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _loopback_host(host_header: str | None) -> bool:
    """Whether a Host header names this machine's loopback (with any port)."""
    if not host_header:
        return False
    h = host_header.strip()
    if h.startswith("["):
        name = h[1:h.find("]")] if "]" in h else h
    else:
        name = h.rsplit(":", 1)[0] if h.count(":") == 1 else h
    return name.lower() == "localhost" or _is_loopback(name)


def _show_summary(show: Mapping[str, Any] | None) -> dict[str, Any] | None:
    if not show:
        return None
    rec = show.get("recording")
    return {"preset": show.get("preset"), "clip": show.get("clip"), "cue": show.get("cue"),
            "standby": show.get("standby"), "recording": rec.get("take") if isinstance(rec, dict) else None,
            "errors": show.get("errors")}


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    return str(value)


async def _quietly(coro: Any) -> None:
    try:
        await coro
    except Exception:  # noqa: BLE001 - closing a socket that is already gone
        pass
