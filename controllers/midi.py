"""MIDI in (SPEC §4, §5): faders and knobs to latent axes, pads to show actions, MSC cues, MIDI Time Code.

``--midi all`` (the default) keeps every input port open, polling the port list once a second on a
thread of its own so that devices plugged in later, or unplugged and plugged back, are (re)opened
without a restart; ``--midi NAME`` takes one port (an unknown name at start is an error that lists the
ports); ``--midi virtual`` opens a virtual input called ``facerig`` that other programs send to.

What each control does comes from a mapping file (:mod:`facerig.control.midimap`; configs/midi.toml,
or the show folder's own midi.toml).  One reader thread takes what came in on every port from rtmidi's
own queue (never a callback on the MIDI system's thread: see :mod:`facerig.control.midiport`), every
4 ms while controls move and every 20 ms after a quiet second, and turns each batch into one
:class:`ControlEvent` (newest value per axis) and the show calls.
:meth:`MidiController.feed` hands raw bytes to the same dispatch (:meth:`handle_raw`), which is how
the tests drive it without a device.

Bad input is counted, never fatal: unmapped controls, notes or channels (``unmapped``), malformed,
truncated or overlong SysEx (``bad_sysex``), MSC for another device id (``msc_other_device``), show
commands the show refuses (the :class:`ShowError`'s reason, e.g. an unknown cue), show commands with no
show folder (``no_show``).  The first of each reason is logged, then one line per reason every 10 s.

Feedback (an output port, ``[midi] output``): mappings with ``feedback = true`` send note-on to light
the pad of the active preset, clip or cue, and CC (or pitch bend) to motor faders when another source
moves their axis, at most one message per fader per ``interval_s`` and never while the fader itself is
being moved.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

from facerig import ControlEvent, Controller, ControllerContext, FacerigError, ShowError
from facerig.control import midimap
from facerig.control.midimap import BendMap, CCMap, MidiMapping, NoteMap
from facerig.control.midiport import (
    VIRTUAL_NAME,
    InputPorts,
    MidiSystem,
    MidiUnavailable,
    match_port,
    open_system,
    own_output_port,
)
from facerig.wire import midi as wire

log = logging.getLogger(__name__)

#: The reader's sleep between polls while controls move (the most a message waits, well inside a frame),
#: and after IDLE_AFTER_S without messages.  A wake-up costs 0.1-0.2 ms of CPU on these VMs, so 2 ms
#: polling would take 5-10% of a core; idle at 20 ms it is under 1%.
READ_S = 0.004
IDLE_READ_S = 0.02
IDLE_AFTER_S = 1.0
LOG_EVERY_S = 10.0  # a dropped-input reason is logged again at most this often
LEARN_SETTLE_S = 1.0  # MIDI learn from the page: the control is taken once nothing moved for this long
RESYNC_S = 0.5  # a relative encoder idle this long continues from the axis's current value
#: Messages that carry no control (clock, transport, sensing): ignored without counting them as bad.
IGNORED = frozenset({"clock", "start", "stop", "continue", "active_sensing", "reset", "songpos", "song_select",
                     "tune_request", "note_off"})


class MidiController(Controller):
    """MIDI input ports -> control events and show calls.  Options (``[midi]`` of the serve config):

    ``api`` ("auto" | "alsa" | "jack" | ...), ``mapping`` (a file; "" = the show folder's midi.toml when
    it has one, else configs/midi.toml), ``show_dir`` (the show folder), ``output`` (feedback port: NAME,
    "virtual" or "none"), ``poll_s`` (port-list poll, 1 s), ``virtual_name`` ("facerig").
    """

    name: ClassVar[str] = "midi"
    flag: ClassVar[str] = "--midi"
    default_endpoint: ClassVar[str] = "all"
    source: ClassVar[str] = "midi"

    def __init__(self, endpoint: str | None, context: ControllerContext,
                 options: Mapping[str, Any] | None = None, system: MidiSystem | None = None) -> None:
        super().__init__(endpoint or self.default_endpoint, context, options)
        opts = self.options
        self.api = str(opts.get("api", "auto"))
        self.output_name = str(opts.get("output", "none"))
        self.poll_s = float(opts.get("poll_s", 1.0))
        self.virtual_name = str(opts.get("virtual_name", VIRTUAL_NAME))
        self.mapping_file = midimap.mapping_path(str(opts.get("mapping", "")), opts.get("show_dir") or None)
        self.mapping = MidiMapping()
        self.system = system
        self.ports: InputPorts | None = None
        self.out: Any = None
        self._own_inputs: set[str] = set()
        self._logged: dict[str, float] = {}
        self._since_log: dict[str, int] = {}
        self._pairs = wire.Pair14()
        self._clocks: dict[str, wire.QuarterFrameClock] = {}
        self._relative: dict[int, tuple[float, float]] = {}  # id(mapping) -> (value, when it last moved)
        self._touched: dict[int, float] = {}  # id(mapping) -> when its control last moved (monotonic)
        self._device_pos: dict[int, int] = {}  # id(mapping) -> the position the device last sent / was sent
        self._sent_at: dict[int, float] = {}
        self._lit: dict[int, bool] = {}
        self._out_lock = threading.Lock()
        self._explicit_mapping = str(opts.get("mapping", ""))
        self._show_dir = str(opts.get("show_dir") or "")
        self._learning: tuple[midimap.LearnRequest, midimap.Learner] | None = None
        self._last_learn_move = 0.0
        self._set_mapping(MidiMapping())

    # -- mapping ------------------------------------------------------------------------------------------
    def load_mapping(self) -> None:
        """Read and check the mapping file (errors name the file and the key)."""
        mapping = midimap.load_mapping(self.mapping_file)
        strict = self.mapping_file.resolve() != midimap.shipped_mapping().resolve()
        mapping, notes = midimap.check_regions(mapping, self.context.target.region_dims, str(self.mapping_file),
                                               strict=strict)
        for note in notes:
            log.info("midi: %s", note)
        self._set_mapping(mapping)
        log.info("midi: mapping %s (%d controls, %d pitch bends, %d pads)", self.mapping_file, len(mapping.cc),
                 len(mapping.pitchbend), len(mapping.note))

    def _set_mapping(self, mapping: MidiMapping) -> None:
        self.mapping = mapping
        self._by_cc: dict[int, list[CCMap]] = {}
        for m in mapping.cc:
            self._by_cc.setdefault(m.control, []).append(m)
            if m.bits == 14:
                self._by_cc.setdefault(m.control + 32, []).append(m)
        self._fourteen = {c for m in mapping.cc if m.bits == 14 for c in (m.control, m.control + 32)}
        self._by_note: dict[int, list[NoteMap]] = {}
        for n in mapping.note:
            self._by_note.setdefault(n.note, []).append(n)
        self._faders: list[CCMap | BendMap] = [m for m in (*mapping.cc, *mapping.pitchbend) if m.feedback]
        self._pads = [n for n in mapping.note if n.feedback]

    # -- messages (no ports) --------------------------------------------------------------------------------
    def feed(self, data: bytes | Iterable[int], port: str = "test") -> None:
        """A MIDI byte stream, split into messages as a MIDI system splits it, then :meth:`handle_raw`."""
        import mido

        parser = mido.Parser()
        parser.feed(bytes(data))
        self.handle_raw([(port, m.bytes()) for m in parser])

    def handle_raw(self, batch: Iterable[tuple[str, list[int] | bytes]]) -> None:
        """(port, one message's bytes) as the ports deliver them; malformed ones are counted."""
        import mido

        messages = []
        for port, raw in batch:
            try:
                messages.append((port, mido.Message.from_bytes(list(raw))))
            except (ValueError, TypeError, IndexError) as e:  # mido indexes a short message's data: IndexError
                self.count("received")
                self._drop("bad_message", f"{bytes(raw[:8]).hex(' ')}: {e}")
        self.handle_messages(messages)

    def handle_messages(self, batch: Iterable[tuple[str, Any]]) -> None:
        """A batch of (port, mido message): the axes become one event, show calls happen in order.

        While MIDI learn from the page listens, the messages go to its learner instead (the control being
        learnt moves nothing else meanwhile)."""
        if self._learning is not None:
            self._learn_feed(batch)
            return
        axes: dict[tuple[str, int], float] = {}
        for port, msg in batch:
            self.count("received")
            try:
                self._handle(port, msg, axes)
            except Exception:  # noqa: BLE001 - one odd message must not stop the dispatcher
                log.exception("midi: handling %s failed", msg)
                self._drop("internal_error", str(msg))
        self._flush(axes)

    def _flush(self, axes: dict[tuple[str, int], float]) -> None:
        if axes:
            self.emit(ControlEvent(self.source, tuple((r, a, v) for (r, a), v in axes.items())))
            axes.clear()

    def _handle(self, port: str, msg: Any, axes: dict[tuple[str, int], float]) -> None:
        kind = msg.type
        if kind == "control_change":
            self._control(msg.channel, msg.control, msg.value, axes)
        elif kind == "pitchwheel":
            self._bend(msg.channel, msg.pitch, axes)
        elif kind == "note_on":
            if msg.velocity > 0:  # velocity 0 is a note-off
                self._flush(axes)
                self._note(msg.channel, msg.note, msg.velocity)
        elif kind == "sysex":
            self._flush(axes)
            self._sysex(bytes(msg.data))
        elif kind == "quarter_frame":
            self._quarter_frame(port, msg.frame_type << 4 | msg.frame_value)
        elif kind not in IGNORED:
            self._drop("unmapped", f"{kind} on channel {getattr(msg, 'channel', 0) + 1}")

    def _control(self, channel: int, control: int, value: int, axes: dict[tuple[str, int], float]) -> None:
        maps = [m for m in self._by_cc.get(control, ()) if midimap.matches(m.channel, channel)]
        if not maps:
            self._drop("unmapped", f"cc {control} on channel {channel + 1}")
            return
        pair = self._pairs.feed(channel, control, value) if control in self._fourteen else None
        now = time.monotonic()
        for m in maps:
            key = id(m)
            if m.bits == 14:
                if pair is None:
                    continue  # an LSB before its MSB: nothing to go on yet
                u = pair[1]
                self._device_pos[key] = round(u * 16383)
            elif m.mode == "relative":
                axes[(m.region, m.axis)] = self._step(m, wire.relative_step(value, m.relative), now)
                self._touched[key] = now
                continue
            else:
                u = value / 127.0
                self._device_pos[key] = value
            self._touched[key] = now
            axes[(m.region, m.axis)] = midimap.to_latent(m, u)

    def _step(self, m: CCMap, ticks: int, now: float) -> float:
        """A relative encoder's new value: from its own running value, or from the axis's current value
        when the encoder has been idle (another source may have moved the axis meanwhile)."""
        value, when = self._relative.get(id(m), (None, 0.0))
        if value is None or now - when > RESYNC_S:
            current = _latent(self.context.status(), m.region, m.axis)
            value = current if current is not None else (value if value is not None else midimap.to_latent(m, 0.5))
        lo, hi = sorted((m.min, m.max))
        value = min(max(value + ticks * m.step * (1 if m.max > m.min else -1), lo), hi)
        self._relative[id(m)] = (value, now)
        return value

    def _bend(self, channel: int, pitch: int, axes: dict[tuple[str, int], float]) -> None:
        maps = [m for m in self.mapping.pitchbend if midimap.matches(m.channel, channel)]
        if not maps:
            self._drop("unmapped", f"pitch bend on channel {channel + 1}")
            return
        u = (wire.pitch_bend_unit(pitch) + 1.0) / 2.0
        now = time.monotonic()
        for m in maps:
            self._touched[id(m)] = now
            self._device_pos[id(m)] = pitch
            axes[(m.region, m.axis)] = midimap.to_latent(m, u)

    def _note(self, channel: int, note: int, velocity: int) -> None:
        maps = [m for m in self._by_note.get(note, ()) if midimap.matches(m.channel, channel)]
        if not maps:
            self._drop("unmapped", f"note {note} on channel {channel + 1}")
            return
        for m in maps:
            self._show(m.action, lambda show, m=m: _note_action(show, m, velocity))

    def _show(self, what: str, call: Callable[[Any], None]) -> None:
        show = self.context.show
        if show is None:
            self._drop("no_show", f"{what}: facerig serve runs without a show folder")
            return
        try:
            call(show)
        except ShowError as e:
            self._drop(e.reason, e.detail)
        except Exception as e:  # noqa: BLE001 - the show's bug must not stop MIDI input
            log.exception("midi: the show failed on %s", what)
            self._drop("show_failed", f"{what}: {type(e).__name__}: {e}")
        else:
            self.count("show_commands")

    def _sysex(self, data: bytes) -> None:
        if len(data) >= 3 and data[0] == wire.UNIVERSAL_REALTIME and data[2] == wire.MSC_SUB_ID:
            self._msc(data)
        elif wire.is_mtc_full_frame(data):
            if not self.mapping.mtc.enabled:
                self.count("mtc_ignored")
                return
            try:
                tc = wire.parse_mtc_full_frame(data)
            except wire.MidiFormatError as e:
                self._drop("bad_sysex", str(e))
                return
            self._clocks.clear()  # a jump: quarter frames start again
            self._show("timecode", lambda show: show.timecode(tc.total_seconds))
        else:
            self._drop("unmapped", f"SysEx {data[:4].hex(' ')}... ({len(data)} bytes)")

    def _msc(self, data: bytes) -> None:
        opts = self.mapping.msc
        if not opts.enabled:
            self.count("msc_ignored")
            return
        try:
            sc = wire.parse_msc(data)
        except wire.MidiFormatError as e:
            self._drop("bad_sysex", str(e))
            return
        if opts.device_id != wire.ALL_CALL and not wire.msc_addressed_to(sc.device_id, opts.device_id,
                                                                          frozenset(opts.groups)):
            self._drop("msc_other_device", f"MSC {sc.command} for device {sc.device_id}, this is {opts.device_id}")
            return
        calls: dict[str, Callable[[Any], None]] = {
            "GO": lambda show: show.cue_go(sc.cue),
            "STOP": lambda show: show.cue_stop(sc.cue),
            "RESUME": lambda show: show.cue_resume(sc.cue),
            "ALL_OFF": lambda show: show.all_off(),
            "RESET": lambda show: show.reset(),
        }
        if sc.command == "LOAD":
            if sc.cue is None:
                self._drop("bad_sysex", "MSC LOAD without a cue number")
                return
            calls["LOAD"] = lambda show: show.cue_load(sc.cue)
        call = calls.get(sc.command)
        if call is None:
            self._drop("msc_unsupported", f"MSC {sc.command}")
            return
        self.count("msc")
        self._show(f"MSC {sc.command}{' ' + sc.cue if sc.cue else ''}", call)

    def _quarter_frame(self, port: str, data_byte: int) -> None:
        if not self.mapping.mtc.enabled:
            self.count("mtc_ignored")
            return
        clock = self._clocks.setdefault(port, wire.QuarterFrameClock())
        try:
            tc = clock.feed(data_byte)
        except wire.MidiFormatError as e:
            self._drop("bad_mtc", str(e))
            return
        if tc is not None:
            self._show("timecode", lambda show: show.timecode(tc.total_seconds))

    # -- MIDI learn asked for by the page (context.learn) ----------------------------------------------------
    def _learn_feed(self, batch: Iterable[tuple[str, Any]]) -> None:
        _, learner = self._learning  # type: ignore[misc]
        for _, msg in batch:
            self.count("received")
            if msg.type == "control_change":
                learner.feed_cc(msg.channel, msg.control, msg.value)
            elif msg.type == "pitchwheel":
                learner.feed_bend(msg.channel, msg.pitch)
            else:
                continue
            self._last_learn_move = time.monotonic()
            self.count("learn_messages")

    def learn_tick(self, now: float | None = None) -> None:
        """Take up a new request from the hub, and finish the current one once the control has settled (or
        the request timed out).  Called from the reader loop, so the page never waits on MIDI."""
        hub = self.context.learn
        if hub is None:
            return
        now = time.monotonic() if now is None else now
        request = hub.pending()
        if request is None:
            self._learning = None
            return
        if self._learning is None or self._learning[0].id != request.id:
            self._learning = (request, midimap.Learner())
            self._last_learn_move = 0.0
            log.info("midi: learning the control for %s.%d (asked from the page)", request.region, request.axis)
        learner = self._learning[1]
        if self._last_learn_move and now - self._last_learn_move >= LEARN_SETTLE_S:
            found = learner.control()
            if found is not None:
                self._learning = None
                hub.finish(request, *self._learn_write(request, found))
                return
        if now >= request.deadline:
            self._learning = None
            hub.finish(request, False, "nothing moved on the MIDI inputs in time")

    def _learn_write(self, request: midimap.LearnRequest, found: midimap.Detected) -> tuple[bool, str]:
        """Write the learnt control into the mapping file and load it; (ok, what happened)."""
        if self._explicit_mapping:
            out = Path(self._explicit_mapping)
        elif self._show_dir:
            out = Path(self._show_dir) / midimap.MAPPING_NAME
        else:
            return False, f"learnt {found.summary}, but facerig serve runs without a show folder to write midi.toml to"
        entry = {**found.keys, "region": request.region, "axis": request.axis}
        try:
            template = self.mapping_file if not out.exists() else None
            midimap.add_entry(out, found.table, entry, template=template)
            self.mapping_file = out
            self.load_mapping()
        except (OSError, ValueError, FacerigError) as e:
            log.warning("midi: learning %s.%d failed: %s", request.region, request.axis, e)
            return False, f"learnt {found.summary}, but writing {out} failed: {e}"
        self.count("learnt")
        log.info("midi: learnt %s for %s.%d; wrote %s", found.summary, request.region, request.axis, out)
        return True, f"{found.summary} now drives {request.region}.{request.axis} (written to {out})"

    def _drop(self, reason: str, detail: str = "") -> None:
        """Count bad input; log the first of a reason, then at most one line per reason per LOG_EVERY_S."""
        self.count_bad(reason, detail)  # logs the first one
        now = time.monotonic()
        with self._lock:
            first = reason not in self._logged
            if first:
                self._logged[reason] = now
                return
            self._since_log[reason] = self._since_log.get(reason, 0) + 1
            if now - self._logged[reason] < LOG_EVERY_S:
                return
            n, self._since_log[reason], self._logged[reason] = self._since_log[reason], 0, now
        log.warning("midi: %d more dropped (%s), the latest: %s", n, reason, detail)

    # -- feedback -------------------------------------------------------------------------------------------
    def feedback(self, status: Mapping[str, Any], now: float | None = None) -> list[Any]:
        """The feedback messages this status calls for (and sends them when an output is open)."""
        import mido

        now = time.monotonic() if now is None else now
        opts = self.mapping.feedback
        out: list[Any] = []
        for m in self._faders:
            key = id(m)
            if now - self._touched.get(key, -1e9) < opts.hold_s or now - self._sent_at.get(key, -1e9) < opts.interval_s:
                continue
            value = _latent(status, m.region, m.axis)
            if value is None:
                continue
            pos = midimap.from_latent(m, value)
            ch = _out_channel(m.channel)
            if isinstance(m, BendMap):
                target = round(pos * 16383) - 8192
                msgs = [mido.Message("pitchwheel", channel=ch, pitch=target)]
            elif m.bits == 14:
                target = round(pos * 16383)
                msgs = [mido.Message("control_change", channel=ch, control=m.control, value=target >> 7),
                        mido.Message("control_change", channel=ch, control=m.control + 32, value=target & 0x7F)]
            else:
                target = round(pos * 127)
                msgs = [mido.Message("control_change", channel=ch, control=m.control, value=target)]
            if self._device_pos.get(key) == target:
                continue
            self._device_pos[key] = target
            self._sent_at[key] = now
            out += msgs
        active = show_state(status)
        for n in self._pads:
            lit = _is_active(n, active)
            if self._lit.get(id(n)) == lit:
                continue
            self._lit[id(n)] = lit
            out.append(mido.Message("note_on", channel=_out_channel(n.channel), note=n.note,
                                    velocity=opts.on_velocity if lit else opts.off_velocity))
        self._send(out)
        return out

    def _send(self, msgs: list[Any]) -> None:
        with self._out_lock:
            port = self.out
            if port is None or not msgs:
                return
            for msg in msgs:
                try:
                    port.send(msg)
                except (SystemError, OSError, RuntimeError, ValueError) as e:
                    self.count("feedback_failed")
                    log.debug("midi: feedback %s failed: %s", msg, e)
                    return
            self.count("feedback_sent", len(msgs))

    def _feedback_loop(self) -> None:
        poll = self.mapping.feedback.poll_s
        while not self.stopping.wait(poll):
            try:
                status = self.context.status()
            except Exception as e:  # noqa: BLE001 - a status that cannot be read is skipped this round
                log.debug("midi: status for feedback failed: %s", e)
                continue
            self.feedback(status)

    # -- ports ------------------------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            self._open_ports()
            self._attach_learn()
        except BaseException:
            self._close()  # the server closes only controllers that started
            raise

    def _open_ports(self) -> None:
        self.load_mapping()
        mode = self.endpoint
        if self.system is None:
            try:
                self.system = open_system(self.api)
            except MidiUnavailable as e:
                if mode != "all":
                    raise FacerigError(f"{e}; choose the API with [midi] api in the serve config, or {self.flag} "
                                       "none") from None
                log.info("midi: %s; MIDI input is off (start a MIDI system, then restart facerig)", e)
                return
        system = self.system
        self._open_output(system)
        self.ports = InputPorts(mode, system, exclude=lambda n: n in self._own_inputs
                                or own_output_port(n, self.virtual_name))
        if mode == "virtual":
            self.ports.open_virtual(self.virtual_name)
            return
        if mode != "all" and match_port(mode, system.inputs()) is None:
            raise FacerigError(f"midi: no input port {mode!r}; input ports: {_listing(system.inputs())} ("
                               f"facerig midi list shows them; {self.flag} all takes every port, {self.flag} none "
                               "turns MIDI off)")
        self.ports.poll()
        if not self.ports.names():
            log.info("midi: no input ports yet (%s API); ports that appear are opened as they come", system.api)

    def _attach_learn(self) -> None:
        if self.context.learn is not None and self.ports is not None:
            self.context.learn.attach(f"{self.endpoint} ({self.system.api if self.system else '?'})")

    def _open_output(self, system: MidiSystem) -> None:
        name = self.output_name
        if name == "none":
            return
        before = set(system.inputs())
        try:
            if name == "virtual":
                self.out = system.open_output(self.virtual_name, virtual=True)
            else:
                found = match_port(name, system.outputs())
                if found is None:
                    raise FacerigError(f"midi: no output port {name!r} for feedback; output ports: "
                                       f"{_listing(system.outputs())} ([midi] output in the serve config)")
                self.out = system.open_output(found)
        except (SystemError, OSError, RuntimeError) as e:
            raise FacerigError(f"midi: cannot open the feedback output {name!r}: {e}") from None
        # The output shows up among the inputs (named or virtual): never read our own feedback back in.
        self._own_inputs = set(system.inputs()) - before
        log.info("midi: feedback out on %r", getattr(self.out, "name", name))

    def _run(self) -> None:
        if self.ports is None:  # no MIDI system: nothing will ever come in
            self.stopping.wait()
            return
        last = 0.0
        while not self.stopping.is_set():
            batch = self.ports.drain()
            now = time.monotonic()
            if batch:
                last = now
                self.handle_raw(batch)
            if self.context.learn is not None:
                self.learn_tick(now)
            else:
                time.sleep(READ_S if now - last < IDLE_AFTER_S else IDLE_READ_S)  # cheaper than Event.wait

    def _watch(self) -> None:
        while not self.stopping.wait(self.poll_s):
            if self.ports is not None and self.ports.mode != "virtual":
                self.ports.poll()
            self._watch_output()

    def _named_output(self) -> bool:
        return self.output_name not in ("none", "virtual")

    def _watch_output(self) -> None:
        """A named feedback port that went away is reopened when it comes back, as inputs are; the
        lights and fader positions are sent again then (the device has forgotten them)."""
        system = self.system
        if system is None or not self._named_output():
            return
        try:
            available = system.outputs()
        except (SystemError, OSError, RuntimeError) as e:
            log.debug("midi: listing outputs failed: %s", e)
            return
        with self._out_lock:
            out = self.out
            if out is not None and out.name not in available:
                self.out = None
        if out is not None and out.name not in available:
            try:
                out.close()
            except Exception as e:  # noqa: BLE001 - its device is gone
                log.debug("midi: closing the output: %s", e)
            log.info("midi: feedback output %r went away; it is reopened when it comes back", out.name)
            return
        found = match_port(self.output_name, available)
        if out is not None or found is None:
            return
        before = set(system.inputs())
        try:
            new = system.open_output(found)
        except (SystemError, OSError, RuntimeError) as e:
            log.debug("midi: reopening the output %r: %s", found, e)
            return
        self._own_inputs |= set(system.inputs()) - before
        self._lit.clear()
        self._device_pos.clear()
        with self._out_lock:
            self.out = new
        log.info("midi: feedback output %r open again", found)

    def _extra_threads(self) -> list[Callable[[], None]]:
        loops: list[Callable[[], None]] = []
        if self.ports is not None and (self.ports.mode != "virtual" or self._named_output()):
            loops.append(self._watch)
        if self.out is not None and (self._faders or self._pads):
            loops.append(self._feedback_loop)
        return loops

    def _close(self) -> None:
        if self.context.learn is not None and self.ports is not None:
            self.context.learn.detach()
        if self.ports is not None:
            self.ports.close()
        with self._out_lock:
            if self.out is not None:
                try:
                    self.out.close()
                except Exception as e:  # noqa: BLE001
                    log.debug("midi: closing the output: %s", e)
                self.out = None
        if self.system is not None:
            self.system.close()

    @property
    def address(self) -> str:
        api = self.system.api if self.system is not None else "no MIDI system"
        ports = self.ports.names() if self.ports is not None else []
        return f"{self.endpoint} ({api}; {len(ports)} input port{'s' if len(ports) != 1 else ''} open)"

    def stats(self) -> dict[str, Any]:
        s = super().stats()
        s["ports"] = self.ports.names() if self.ports is not None else []
        s["api"] = self.system.api if self.system is not None else None
        s["mapping"] = str(self.mapping_file)
        return s


# -- helpers -----------------------------------------------------------------------------------------
def _note_action(show: Any, m: NoteMap, velocity: int) -> None:
    name = m.name or None
    vel = velocity / 127 if m.velocity else None  # the show scales the transition by it (ShowTarget)
    if m.action == "preset":
        show.preset_recall(m.name, m.seconds, vel)
    elif m.action == "clip":
        show.clip_play(m.name, m.loop, vel)
    elif m.action == "clip_stop":
        show.clip_stop()
    elif m.action == "cue_go":
        show.cue_go(name)
    elif m.action == "cue_stop":
        show.cue_stop(name)
    elif m.action == "cue_resume":
        show.cue_resume(name)
    elif m.action == "cue_load":
        show.cue_load(m.name)
    elif m.action == "all_off":
        show.all_off()
    elif m.action == "reset":
        show.reset()


def _latent(status: Mapping[str, Any], region: str, axis: int) -> float | None:
    values = (status.get("latents") or {}).get(region)
    if not values or axis >= len(values):
        return None
    return float(values[axis])


def show_state(status: Mapping[str, Any]) -> dict[str, Any]:
    """What is active in the show, from the server's status: ``{"preset", "clip", "cue"}`` (None when not)."""
    show = status.get("show") or {}
    return {k: show.get(k) for k in ("preset", "clip", "cue")}


def _is_active(n: NoteMap, active: Mapping[str, Any]) -> bool:
    if n.action == "preset":
        return active.get("preset") == n.name
    if n.action == "clip":
        return active.get("clip") == n.name
    if n.action in ("cue_go", "cue_load") and n.name and active.get("cue") is not None:
        try:
            return wire.cue_key(str(active["cue"])) == wire.cue_key(n.name)
        except wire.MidiFormatError:
            return False
    return False


def _out_channel(channel: int | str) -> int:
    return channel - 1 if isinstance(channel, int) else 0


def _listing(names: list[str]) -> str:
    return ", ".join(repr(n) for n in names) if names else "none"
