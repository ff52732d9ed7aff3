"""MIDI ports through mido and python-rtmidi: choosing the rtmidi API, listing ports, keeping inputs open.

Shared by the MIDI controller and ``facerig midi list|learn``.  mido and rtmidi are imported inside the
functions, so importing this module costs nothing.

Two things the libraries do not do for us:

- rtmidi's ALSA API raises ``SystemError`` (an ``rtmidi.RtMidiError``, itself an ``OSError``) on
  machines without an ALSA sequencer, and its JACK API does the same without a JACK server.  ``auto``
  tries the compiled APIs in order and takes the first that works, saying once which it skipped.
- mido neither raises nor reconnects when a device vanishes.  :class:`InputPorts` polls the port list
  and (re)opens ports that appear or come back, and closes those that went away.
- Inputs are read from rtmidi's own queue (:class:`RtInput`), never through a callback.  A Python
  callback (mido's ports always install one) runs on the MIDI system's thread, which on JACK is the
  process thread: while another thread holds the GIL (a render loop does) the cycle overruns, and
  messages were measured lost and duplicated (20 note/SysEx/note triples sent to a process whose other
  thread held the GIL in long stretches: 46 of the first note, 9 SysEx, 5 of the second note arrived;
  read from rtmidi's queue, all 60).  Outputs send on the caller's thread (:class:`RtOutput`); mido
  parses and builds the messages.
"""

from __future__ import annotations

import glob
import logging
import os
import re
import threading
from collections.abc import Callable
from typing import Any

from facerig.errors import FacerigError

log = logging.getLogger(__name__)

#: Config spelling -> rtmidi's API constant (``rtmidi.API_<name>``).
APIS = {"alsa": "LINUX_ALSA", "jack": "UNIX_JACK", "coremidi": "MACOSX_CORE", "winmm": "WINDOWS_MM",
        "dummy": "RTMIDI_DUMMY"}
API_CHOICES = ("auto", *APIS)
VIRTUAL_NAME = "facerig"  # the virtual input (and feedback output) other programs see
_told: set[str] = set()  # fallback notes already logged in this process
_told_lock = threading.Lock()


class MidiUnavailable(FacerigError):
    """No MIDI system could be opened with the API asked for."""


def _say_once(key: str, msg: str, *args: Any) -> None:
    with _told_lock:
        if key in _told:
            return
        _told.add(key)
    log.info(msg, *args)


def _jack_server_seen() -> bool | None:
    """Whether a JACK server's socket is there (None: cannot tell).  Trying JACK without a server makes
    libjack print several lines to stderr, so ``auto`` looks first."""
    if not os.path.isdir("/dev/shm"):
        return None
    server = os.environ.get("JACK_DEFAULT_SERVER", "default")
    return bool(glob.glob(f"/dev/shm/jack_{server}_{os.getuid()}_*"))


def _probe_skip(name: str) -> str | None:
    """A reason to skip an API under ``auto`` without trying it (trying it would only print noise)."""
    if name == "alsa" and os.path.isdir("/dev") and not os.path.exists("/dev/snd/seq"):
        return "no ALSA sequencer (/dev/snd/seq)"
    if name == "jack" and _jack_server_seen() is False:
        return "no JACK server running"
    return None


class RtInput:
    """One input port read from rtmidi's queue: :meth:`poll` returns the raw messages that came in.

    SysEx and MIDI Time Code are let through (rtmidi ignores them by default); active sensing is not.
    """

    QUEUE = 4096  # messages rtmidi keeps between two polls

    def __init__(self, rtapi: int, name: str, virtual: bool = False) -> None:
        import rtmidi

        self.name = name
        self._rt = rtmidi.MidiIn(rtapi=rtapi, queue_size_limit=self.QUEUE)
        try:
            if virtual:
                self._rt.open_virtual_port(name)
            else:
                ports = self._rt.get_ports()
                if name not in ports:
                    raise OSError(f"no input port {name!r}")
                self._rt.open_port(ports.index(name))
            self._rt.ignore_types(sysex=False, timing=False, active_sense=True)
        except BaseException:
            self._rt.delete()
            raise
        self._lock = threading.Lock()
        self.closed = False

    def poll(self, limit: int = 1024) -> list[list[int]]:
        out: list[list[int]] = []
        with self._lock:
            if self.closed:
                return out
            while len(out) < limit:
                item = self._rt.get_message()
                if item is None:
                    break
                out.append(item[0])
        return out

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._rt.close_port()
            finally:
                self._rt.delete()


OUTPUT_CLIENT = "facerig-feedback"  # the client of a feedback output to a named port


def own_output_port(name: str, virtual_name: str = VIRTUAL_NAME) -> bool:
    """Whether an input port is facerig's own feedback output (a sending port shows up among the inputs
    of every program, facerig's too): never read it back in, or every pad light would press the pad."""
    return name.startswith(OUTPUT_CLIENT) or (name.startswith("RtMidiOut Client") and virtual_name in name)


class RtOutput:
    """One output port: mido messages out through rtmidi (sent on the caller's thread).  A named port
    is reached from a client called ``facerig-feedback``, a virtual one is ``RtMidiOut Client:NAME``."""

    def __init__(self, rtapi: int, name: str, virtual: bool = False) -> None:
        import rtmidi

        self.name = name
        self._rt = rtmidi.MidiOut(rtapi=rtapi, name="RtMidiOut Client" if virtual else OUTPUT_CLIENT)
        try:
            if virtual:
                self._rt.open_virtual_port(name)
            else:
                ports = self._rt.get_ports()
                if name not in ports:
                    raise OSError(f"no output port {name!r}")
                self._rt.open_port(ports.index(name), name="out")
        except BaseException:
            self._rt.delete()
            raise
        self._lock = threading.Lock()
        self.closed = False

    def send(self, msg: Any) -> None:
        with self._lock:
            if not self.closed:
                self._rt.send_message(msg.bytes())

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            try:
                self._rt.close_port()
            finally:
                self._rt.delete()


class MidiSystem:
    """One rtmidi API, opened: lists its ports and opens them (:class:`RtInput`, :class:`RtOutput`)."""

    def __init__(self, api: str) -> None:
        import rtmidi

        self.api = api
        rtapi = self._rtapi = getattr(rtmidi, "API_" + APIS[api])
        # One client for listing, kept open: mido's get_input_names() opens a new one every call, which
        # on JACK registers a client (announced to every other client) per poll, and was seen to hang.
        self._in = rtmidi.MidiIn(rtapi=rtapi, name="facerig-ports")
        self._out: Any = None  # made when first asked: on JACK each client is woken every cycle
        self._lock = threading.Lock()

    def inputs(self) -> list[str]:
        with self._lock:
            return list(self._in.get_ports())

    def outputs(self) -> list[str]:
        import rtmidi

        with self._lock:
            if self._out is None:
                self._out = rtmidi.MidiOut(rtapi=self._rtapi, name="facerig-ports")
            return list(self._out.get_ports())

    def open_input(self, name: str, virtual: bool = False) -> RtInput:
        return RtInput(self._rtapi, name, virtual)

    def open_output(self, name: str, virtual: bool = False) -> RtOutput:
        return RtOutput(self._rtapi, name, virtual)

    def close(self) -> None:
        with self._lock:
            for rt in (self._in, self._out):
                if rt is None:
                    continue
                try:
                    rt.delete()
                except Exception:  # noqa: BLE001 - closing a dead client must not stop a shutdown
                    pass


def _compiled() -> list[str]:
    import rtmidi

    names = {getattr(rtmidi, "API_" + v, None): k for k, v in APIS.items()}
    return [names[a] for a in rtmidi.get_compiled_api() if a in names and names[a] != "dummy"]


def open_system(api: str = "auto") -> MidiSystem:
    """The MIDI system for ``api`` (see :data:`API_CHOICES`); :class:`MidiUnavailable` naming each failure."""
    if api not in API_CHOICES:
        raise MidiUnavailable(f"midi api {api!r}: expected one of {', '.join(API_CHOICES)}")
    try:
        import rtmidi  # noqa: F401
    except ImportError as e:
        raise MidiUnavailable(f"python-rtmidi is not installed ({e}); pip install python-rtmidi") from None
    compiled = _compiled()
    if api != "auto":
        if api not in compiled:
            raise MidiUnavailable(f"midi api {api!r} is not compiled into python-rtmidi here (it has "
                                  f"{', '.join(compiled) or 'none'})")
        try:
            return MidiSystem(api)
        except (SystemError, OSError, RuntimeError) as e:  # rtmidi.SystemError is an RtMidiError/OSError
            raise MidiUnavailable(f"midi api {api}: {_why(e)}") from None
    failures = []
    for name in compiled:
        skip = _probe_skip(name)
        if skip is None:
            try:
                system = MidiSystem(name)
            except (SystemError, OSError, RuntimeError) as e:
                skip = _why(e)
            else:
                if failures:
                    _say_once(f"fallback:{name}", "midi: using rtmidi's %s API (%s)", name, "; ".join(failures))
                return system
        failures.append(f"{name}: {skip}")
    raise MidiUnavailable("no MIDI system: " + ("; ".join(failures) or "python-rtmidi has no API compiled in"))


def _why(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0]


_ALSA_SUFFIX = re.compile(r"\s+\d+:\d+$")


def match_port(name: str, ports: list[str]) -> str | None:
    """The port a user means by ``name``: exact, else the same without ALSA's ``client:port`` numbers
    (they change when a device is plugged in again)."""
    if name in ports:
        return name
    want = _ALSA_SUFFIX.sub("", name)
    for p in ports:
        if _ALSA_SUFFIX.sub("", p) == want:
            return p
    return None


class InputPorts:
    """Keeps the input ports a ``--midi`` value asks for open: ``all``, one NAME, or ``virtual``.

    :meth:`poll` lists the ports and opens the ones that appeared (or came back), and closes the ones
    that vanished; call it every second or so from a thread of its own (never the render thread).
    :meth:`drain` takes what came in on every open port.  ``list_ports`` and ``open_port`` default to
    ``system``'s and exist so tests can play a device that comes and goes.
    """

    def __init__(self, mode: str, system: MidiSystem | None = None,
                 exclude: Callable[[str], bool] = lambda name: False,
                 list_ports: Callable[[], list[str]] | None = None,
                 open_port: Callable[[str], Any] | None = None) -> None:
        self.mode = mode
        self.system = system
        self.exclude = exclude
        self._list = list_ports or (system.inputs if system else list)
        self._open_port = open_port or (lambda name: system.open_input(name))  # type: ignore[union-attr]
        self.ports: dict[str, Any] = {}
        self.opened = 0  # ports opened so far (reopenings included)
        self.closed = 0  # ports closed because they vanished
        self._lock = threading.Lock()
        self._failed: set[str] = set()

    def open_virtual(self, name: str = VIRTUAL_NAME) -> None:
        assert self.system is not None
        try:
            port = self.system.open_input(name, virtual=True)
        except (SystemError, OSError, RuntimeError) as e:
            raise MidiUnavailable(f"midi: cannot open a virtual input {name!r}: {_why(e)}") from None
        with self._lock:
            self.ports[name] = port
            self.opened += 1
        log.info("midi: virtual input %r open (other programs send to it)", name)

    def wanted(self, available: list[str]) -> list[str]:
        if self.mode == "all":
            return [p for p in available if not self.exclude(p)]
        found = match_port(self.mode, available)
        return [found] if found else []

    def poll(self) -> None:
        if self.mode == "virtual":
            return
        try:
            available = self._list()
        except (SystemError, OSError, RuntimeError) as e:
            log.debug("midi: listing ports failed: %s", e)
            return
        wanted = self.wanted(available)
        with self._lock:
            gone = [n for n in self.ports if n not in available]
        for name in gone:
            self._close_one(name)
            self.closed += 1
            log.info("midi: input %r went away; it is reopened when it comes back", name)
        for name in wanted:
            with self._lock:
                if name in self.ports:
                    continue
            try:
                port = self._open_port(name)
            except (SystemError, OSError, RuntimeError) as e:
                if name not in self._failed:
                    self._failed.add(name)
                    log.warning("midi: cannot open input %r: %s", name, _why(e))
                continue
            self._failed.discard(name)
            with self._lock:
                self.ports[name] = port
                self.opened += 1
            log.info("midi: input %r open", name)

    def _close_one(self, name: str) -> None:
        with self._lock:
            port = self.ports.pop(name, None)
        if port is not None:
            try:
                port.close()
            except Exception as e:  # noqa: BLE001 - a port whose device is gone may fail to close
                log.debug("midi: closing %r: %s", name, e)

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self.ports)

    def drain(self) -> list[tuple[str, list[int]]]:
        """(port name, raw message bytes) of everything that came in since the last call."""
        with self._lock:
            ports = list(self.ports.items())
        out: list[tuple[str, list[int]]] = []
        for name, port in ports:
            try:
                out += [(name, raw) for raw in port.poll()]
            except (SystemError, OSError, RuntimeError) as e:
                log.debug("midi: reading %r: %s", name, e)
        return out

    def close(self) -> None:
        for name in self.names():
            self._close_one(name)
