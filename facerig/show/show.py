"""The show folder, live: presets, clips, cues and takes behind ``facerig serve --show DIR``.

:class:`Show` is the :class:`facerig.control.source.ShowTarget` the controllers call (OSC, MIDI), and
the server's per-frame hook.  Its threads and who does what:

- Controllers' threads call the ShowTarget methods.  Each takes a short lock and returns: no file or
  clock waits there (a preset save is queued for the show's thread; a take's file is the writer's).
- The render loop calls :meth:`Show.advance` just before each control snapshot (the voices move on by
  the frame's time step and their values go into the control state as the source ``show``, the mixer
  decides from there), :meth:`Show.observe` with that snapshot, and :meth:`Show.frame_rendered` with the
  finished frame (a take's row, queued).  All cheap, no I/O.
- The show's thread (``facerig-show``) polls show.toml and the clip files for changes (a bad edit is
  reported and the last good version kept), writes saved presets into show.toml and the state file
  (the last preset and the standby cue, restored at the next start).

Cue semantics (as a stage manager expects them of QLab or an MSC lighting desk):

- GO n: run cue n's actions; the cue after n stands by.  GO with no number: run the standby cue (the
  first cue after a start or RESET); past the last cue it is refused (``end_of_cues``).
- STOP n: pause what cue n started (its clips and preset transitions hold where they are); STOP with no
  number pauses everything the show is playing.  RESUME [n] continues what STOP paused.
- LOAD n: cue n stands by (the next GO with no number runs it); nothing moves.
- ALL_OFF: everything stops and the face goes to neutral (every latent 0); the standby cue is kept.
- RESET: everything stops where it is and the first cue stands by again.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np

from facerig.control.source import ShowError
from facerig.control.state import ControlEvent, ControlSnapshot
from facerig.errors import FacerigError
from facerig.show.playback import ClipVoice, LoadedClip, TransitionVoice, Voice, load_clip
from facerig.show.showfile import (
    SHOW_FILE,
    STATE_FILE,
    TAKES_DIR,
    ClipSpec,
    Cue,
    ShowFile,
    ShowFileError,
    atomic_write,
    check_name,
    check_speed,
    read_show_file,
    text_with_preset,
)
from facerig.show.takes import QUEUE_ROWS, ControlTap, TakeWriter, describe_event, open_exclusive
from facerig.wire.midi import MidiFormatError, cue_key

log = logging.getLogger(__name__)

SOURCE = "show"  # the mixer's name for everything the show folder plays
POLL_S = 0.5  # how often the show's thread looks for edits of show.toml and the clip files
MAX_TRANSITION_S = 3600.0
MAX_CONTROLS_PER_FRAME = 1000  # a take keeps at most this many control entries per frame (the rest counted)


def _signature(path: Path) -> tuple[int, int, int] | None:
    """What changes when a file is edited (an editor's rename included); None when there is none."""
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size, st.st_ino


def _scaled(seconds: float, velocity: float | None) -> float:
    """A pad's velocity (0..1) shortens a transition: seconds x (1 - velocity); a hard hit snaps."""
    if velocity is None or not math.isfinite(velocity):
        return seconds
    return seconds * (1.0 - min(max(velocity, 0.0), 1.0))


@dataclass(frozen=True)
class _LoadedClips:
    clips: dict[str, LoadedClip]
    errors: dict[str, str]
    keys: dict[str, tuple[Any, ...]]  # what each was loaded from (spec file and regions, file signature)


class Show:
    """A show folder behind the controllers' show commands and the server's per-frame hook.

    ``target`` is the control state (``apply`` and ``region_dims``); ``meta`` goes into every take's
    header (head, fps).  Raises :class:`ShowFileError` when show.toml has an error (one line naming
    file and key): at start that is fatal, later edits are only reported.
    """

    def __init__(self, folder: str | Path, target: Any, meta: Mapping[str, Any] | None = None,
                 poll_s: float = POLL_S, clock: Callable[[], float] = time.time,
                 take_opener: Callable[[Path], int] = open_exclusive, take_queue_rows: int = QUEUE_ROWS) -> None:
        self.folder = Path(folder)
        self.path = self.folder / SHOW_FILE
        self._target = target
        self._dims: dict[str, int] = dict(target.region_dims)
        self._regions = list(self._dims)
        self._meta = dict(meta or {})
        self.poll_s = poll_s
        self._clock = clock
        self._take_opener = take_opener
        self._take_queue_rows = take_queue_rows
        self._lock = threading.RLock()
        self._counts: Counter[str] = Counter()
        self._file_sig = _signature(self.path)
        self._file: ShowFile = read_show_file(self.path, self._dims)
        loaded = self._read_clips(self._file, None)
        self._clips, self._clip_errors, self._clip_keys = loaded.clips, loaded.errors, loaded.keys
        self._reload_error: str | None = None
        self._reloads = 0
        self._save_error: str | None = None
        self._unsaved: dict[str, dict[str, tuple[float, ...]]] = {}  # presets whose save failed: kept in memory
        self._face = {r: np.zeros(d) for r, d in self._dims.items()}  # the newest snapshot's targets
        self._voices: list[Voice] = []
        self._last_now: float | None = None
        self._tc: float | None = None
        self._tc_delta = 0.0
        self._last_preset: str | None = None
        self._standby: Decimal | None = self._file.cues[0].key if self._file.cues else None
        self._last_cue: Cue | None = None
        self._state_dirty = False
        self._saves: deque[tuple[str, dict[str, tuple[float, ...]]]] = deque()
        self._take: TakeWriter | None = None
        self._writers: list[TakeWriter] = []
        self._take_names = self._list_takes()
        self._pending_controls: list[dict[str, Any]] = []
        self._frame_controls: deque[list[dict[str, Any]]] = deque(maxlen=8)
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._restore_state()
        log.info("show %s: %d presets, %d clips, %d cues%s", self.folder, len(self._file.presets),
                 len(self._file.clips), len(self._file.cues), "" if self.path.exists() else " (no show.toml yet)")

    # -- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the show's thread (reloads, saves, the state file)."""
        self._thread = threading.Thread(target=self._work, name="facerig-show", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 10.0) -> None:
        """Close the take being recorded (its queued frames are written first), finish saves and state."""
        with self._lock:
            take, self._take = self._take, None
        if take is not None:
            take.stop()
        self._stopping.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        else:
            self._housekeeping(final=True)
        for w in self._writers:
            if not w.join(timeout):
                log.warning("take %s: the writer did not finish within %.0f s", w.name, timeout)

    def tap(self, target: Any) -> ControlTap:
        """``target`` as the controllers should see it: what they apply is noted for the take."""
        return ControlTap(target, self._note_control)

    # -- the per-frame hook (render loop) -------------------------------------------------------------------
    def advance(self, now: float | None = None) -> None:
        """Move every voice on to ``now`` and write their values into the control state (source ``show``)."""
        with self._lock:
            now = self._clock() if now is None else now
            dt = 0.0 if self._last_now is None else max(0.0, now - self._last_now)
            self._last_now = now
            self._frame_controls.append(self._pending_controls)
            self._pending_controls = []
            if not self._voices:
                return
            if self._file.settings.chase_timecode:
                dt_clip, self._tc_delta = self._tc_delta, 0.0
            else:
                dt_clip = dt
            out: dict[str, np.ndarray] = {}
            for v in self._voices:
                v.advance(dt_clip, dt)
                out.update(v.values())
            self._chain()
            self._voices = [v for v in self._voices if not v.done]
        if out:
            axes = tuple((r, a, float(x)) for r, vals in out.items() for a, x in enumerate(vals))
            self._target.apply(ControlEvent(SOURCE, axes, received=now, playback=True))

    def observe(self, snapshot: ControlSnapshot) -> None:
        """The snapshot a frame is rendered from: where the face is (transitions start there, saves store it)."""
        face = {r: np.asarray(v, dtype=np.float64) for r, v in snapshot.targets.items() if r in self._dims}
        with self._lock:
            self._face.update(face)

    def frame_rendered(self, frame: Any) -> None:
        """A finished frame (``t``, ``latents``): one row of the take being recorded, queued."""
        with self._lock:
            controls = self._frame_controls.popleft() if self._frame_controls else []
            take = self._take
            if take is None:
                return
            row: dict[str, Any] = {"t": round(frame.t - take.header["start"], 6)}
            for r, v in frame.latents.items():
                row[r] = [float(x) for x in v]
            row["controls"] = controls
            if self._tc is not None:
                row["tc"] = self._tc
        take.put(row)

    def _chain(self) -> None:
        """Clips with a ``next``: once within the join window of their end, the next clip follows them."""
        window = self._file.settings.window_s
        for v in list(self._voices):
            if not isinstance(v, ClipVoice) or not v.next_name or v.loop or v.chained or v.paused:
                continue
            if v.remaining() > window and not v.done:
                continue
            v.chained = True
            spec, clip = self._file.clips.get(v.next_name), self._clips.get(v.next_name)
            if spec is None or clip is None:
                self._counts["bad_clip"] += 1
                log.warning("clip %s: its next clip %r cannot play (%s)", v.name, v.next_name,
                            self._clip_errors.get(v.next_name, "not in show.toml"))
                continue
            self._play(spec, clip, spec.loop, spec.speed, v.cue, self._file.settings.blend_s, follow=v)

    # -- ShowTarget: presets --------------------------------------------------------------------------------
    def preset_recall(self, name: str, seconds: float | None = None, velocity: float | None = None) -> None:
        with self._lock:
            preset = self._file.presets.get(name)
            if preset is None:
                raise ShowError("unknown_preset", f"no preset {name!r} in {self.path}")
            secs = self._file.settings.preset_seconds if seconds is None else seconds
            if not isinstance(secs, int | float) or not 0 <= secs <= MAX_TRANSITION_S:
                raise ShowError("bad_value", f"transition {seconds!r} s: must be 0..{MAX_TRANSITION_S:g}")
            self._recall(name, preset, _scaled(float(secs), velocity), None)
            self._note_command("preset_recall", name, secs)

    def preset_save(self, name: str) -> None:
        with self._lock:
            try:
                check_name(name, "preset", self._regions)
            except ValueError as e:
                raise ShowError("bad_name", str(e)) from None
            values = {r: tuple(round(float(x), 6) for x in self._face[r]) for r in self._regions}
            self._file = self._file.with_preset(name, values)  # recallable at once; the file follows
            self._saves.append((name, values))
            self._note_command("preset_save", name)
        self._wake.set()

    def _recall(self, name: str, preset: Mapping[str, tuple[float, ...]], seconds: float,
                cue: Decimal | None) -> None:
        target = {r: np.asarray(v, dtype=np.float64) for r, v in preset.items() if r in self._dims}
        start = {r: self._current(r) for r in target}
        self._claim(target)
        self._voices.append(TransitionVoice(name, start, target, seconds, cue))
        self._last_preset = name
        self._state_dirty = True

    # -- ShowTarget: clips ----------------------------------------------------------------------------------
    def clip_play(self, name: str, loop: bool | None = None, velocity: float | None = None) -> None:
        with self._lock:
            spec, clip = self._clip(name)
            self._play(spec, clip, spec.loop if loop is None else bool(loop), spec.speed, None,
                       _scaled(self._file.settings.blend_s, velocity))
            self._note_command("clip_play", name, loop)

    def clip_stop(self) -> None:
        with self._lock:
            self._voices = [v for v in self._voices if not isinstance(v, ClipVoice)]
            self._note_command("clip_stop")

    def clip_speed(self, speed: float) -> None:
        with self._lock:
            try:
                speed = check_speed(float(speed))
            except (TypeError, ValueError) as e:
                raise ShowError("bad_value", str(e)) from None
            playing = [v for v in self._voices if isinstance(v, ClipVoice)]
            if not playing:
                raise ShowError("no_clip", "no clip is playing")
            for v in playing:
                v.speed = speed
            self._note_command("clip_speed", speed)

    def _clip(self, name: str) -> tuple[ClipSpec, LoadedClip]:
        spec = self._file.clips.get(name)
        if spec is None:
            raise ShowError("unknown_clip", f"no clip {name!r} in {self.path}")
        clip = self._clips.get(name)
        if clip is None:
            raise ShowError("bad_clip", self._clip_errors.get(name, f"clip {name!r} is not loaded yet"))
        return spec, clip

    def _play(self, spec: ClipSpec, clip: LoadedClip, loop: bool, speed: float, cue: Decimal | None,
              blend_s: float, follow: ClipVoice | None = None) -> None:
        """Start ``clip``; where a playing clip shares regions with it, join it at the best frame pair."""
        regions = [r for r in clip.regions if r in self._dims]
        voice = ClipVoice(clip, regions, speed, loop, cue, next_name=spec.next)
        candidates = [v for v in self._voices if isinstance(v, ClipVoice) and set(v.regions) & set(regions)]
        prev = follow if follow is not None else max(
            candidates, key=lambda v: len(set(v.regions) & set(regions)), default=None)
        shared = [r for r in regions if prev is not None and r in prev.regions]
        source = prev.restricted(shared) if prev is not None and shared else None
        static = {r: self._current(r) for r in regions if r not in shared}
        self._claim(regions)
        voice.follow(source, static, self._file.settings.window_s, blend_s)
        self._voices.append(voice)

    def _claim(self, regions: Any) -> None:
        """A new voice takes ``regions`` from every voice that held them (a voice left with none ends)."""
        taken = set(regions)
        for v in self._voices:
            v.regions = tuple(r for r in v.regions if r not in taken)
        self._voices = [v for v in self._voices if v.regions]

    def _current(self, region: str) -> np.ndarray:
        """Where ``region`` is now: the value of the voice holding it, else the newest snapshot's."""
        for v in reversed(self._voices):
            if region in v.regions:
                value = v.values().get(region)
                if value is not None:
                    return np.array(value, dtype=np.float64)
        return self._face[region].copy()

    # -- ShowTarget: takes ----------------------------------------------------------------------------------
    def record_start(self, name: str | None = None) -> str:
        with self._lock:
            if self._take is not None:
                raise ShowError("already_recording", f"take {self._take.name} is recording; "
                                                     f"/facerig/record/stop first")
            now = self._clock()
            if name is None:
                name = time.strftime("take-%Y%m%d-%H%M%S", time.localtime(now))
            try:
                check_name(name, "take", reserved=False)
            except ValueError as e:
                raise ShowError("bad_name", str(e)) from None
            final, n = name, 1
            while final in self._take_names:
                n += 1
                final = f"{name}-{n}"
            header = {"start": now, "regions": dict(self._dims), **self._meta}
            writer = TakeWriter(self.folder / TAKES_DIR, final, header, self._take_queue_rows, self._take_opener)
            writer.start()
            self._take = writer
            self._writers.append(writer)
            self._take_names.add(final)
            self._pending_controls = []
            return final

    def record_stop(self) -> None:
        with self._lock:
            take, self._take = self._take, None
        if take is None:
            raise ShowError("not_recording", "no take is recording")
        take.stop()

    def _note_control(self, what: ControlEvent | dict[str, Any], at: float | None) -> None:
        """A controller's event, for the take's ``controls`` (nothing to do while no take records)."""
        if self._take is None:
            return
        entry = describe_event(what, at) if isinstance(what, ControlEvent) else what
        with self._lock:
            if len(self._pending_controls) < MAX_CONTROLS_PER_FRAME:
                self._pending_controls.append(entry)
            else:
                self._counts["take_controls_dropped"] += 1

    def _note_command(self, command: str, *args: Any) -> None:
        if self._take is not None and len(self._pending_controls) < MAX_CONTROLS_PER_FRAME:
            self._pending_controls.append({"source": SOURCE, "command": command, "args": list(args)})

    # -- ShowTarget: cues -----------------------------------------------------------------------------------
    def _cue_for(self, number: str) -> Cue:
        try:
            key = cue_key(str(number))
        except MidiFormatError as e:
            raise ShowError("bad_cue", str(e)) from None
        cue = self._file.cue(key)
        if cue is None:
            raise ShowError("unknown_cue", f"no cue {number} in {self.path}")
        return cue

    def cue_go(self, number: str | None = None) -> None:
        with self._lock:
            if number is None:
                cue = self._file.cue(self._standby) if self._standby is not None else None
                if cue is None:
                    raise ShowError("end_of_cues", "no cue is standing by (the list has ended: GO a number, "
                                                   "LOAD or RESET)")
            else:
                cue = self._cue_for(number)
            later = [c.key for c in self._file.cues if c.key > cue.key]
            self._standby = later[0] if later else None
            self._last_cue = cue
            self._state_dirty = True
            self._note_command("cue_go", cue.number)
            failed = []
            for a in cue.actions:
                if a.kind == "preset":
                    secs = self._file.settings.preset_seconds if a.seconds is None else a.seconds
                    self._recall(a.preset, self._file.presets[a.preset], secs, cue.key)
                elif a.kind == "clip":
                    try:
                        spec, clip = self._clip(a.clip)
                    except ShowError as e:  # the cue's other actions still run
                        failed.append(e)
                        continue
                    self._play(spec, clip, spec.loop if a.loop is None else a.loop,
                               spec.speed if a.speed is None else a.speed, cue.key, self._file.settings.blend_s)
                else:
                    self._voices = [v for v in self._voices if not isinstance(v, ClipVoice)]
            if failed:
                raise ShowError(failed[0].reason, f"cue {cue.number}: {failed[0].detail}")

    def cue_stop(self, number: str | None = None) -> None:
        self._pause(number, True)

    def cue_resume(self, number: str | None = None) -> None:
        self._pause(number, False)

    def _pause(self, number: str | None, paused: bool) -> None:
        with self._lock:
            key = None if number is None else self._cue_for(number).key
            for v in self._voices:
                if key is None or v.cue == key:
                    v.paused = paused
            self._note_command("cue_stop" if paused else "cue_resume", number)

    def cue_load(self, number: str) -> None:
        with self._lock:
            self._standby = self._cue_for(number).key
            self._state_dirty = True
            self._note_command("cue_load", number)

    def all_off(self) -> None:
        with self._lock:
            self._voices.clear()
            zeros = {r: np.zeros(d) for r, d in self._dims.items()}
            self._voices.append(TransitionVoice("(all off)", zeros, zeros, 0.0))
            self._last_preset = None
            self._state_dirty = True
            self._note_command("all_off")

    def reset(self) -> None:
        with self._lock:
            self._voices.clear()
            self._standby = self._file.cues[0].key if self._file.cues else None
            self._last_cue = None
            self._state_dirty = True
            self._note_command("reset")

    def timecode(self, seconds: float) -> None:
        with self._lock:
            if not isinstance(seconds, int | float) or not math.isfinite(seconds):
                raise ShowError("bad_value", f"timecode {seconds!r}: not a finite number of seconds")
            if self._tc is not None:
                self._tc_delta += float(seconds) - self._tc
            self._tc = float(seconds)

    def names(self) -> dict[str, list[str]]:
        with self._lock:
            f = self._file
            return {"presets": sorted(f.presets), "clips": sorted(f.clips), "cues": [c.number for c in f.cues]}

    # -- status ---------------------------------------------------------------------------------------------
    def _number(self, key: Decimal | None) -> str | None:
        if key is None:
            return None
        cue = self._file.cue(key)
        return cue.number if cue is not None else str(key)

    def status(self) -> dict[str, Any]:
        """What the operator needs: the playing clip, the last preset, the take, the cue pointer, errors."""
        with self._lock:
            clips = [v for v in self._voices if isinstance(v, ClipVoice)]
            fades = [v for v in self._voices if isinstance(v, TransitionVoice)]
            running = sorted({v.cue for v in self._voices if v.cue is not None})
            return {
                "folder": str(self.folder),
                "defined": {"presets": len(self._file.presets), "clips": len(self._file.clips),
                            "cues": len(self._file.cues)},
                "preset": self._last_preset,
                "clip": clips[-1].name if clips else None,
                "playing": [{"clip": v.name, "regions": list(v.regions), "pos": round(v.pos, 3),
                             "speed": v.speed, "loop": v.loop, "paused": v.paused, "joining": v.lead_in is not None,
                             "cue": self._number(v.cue)} for v in clips],
                "transitions": [{"preset": v.preset, "regions": list(v.regions), "progress": round(v.progress, 3),
                                 "paused": v.paused, "cue": self._number(v.cue)} for v in fades],
                "cue": self._last_cue.number if self._last_cue is not None else None,  # the last one GO'd
                "standby": self._number(self._standby),  # the cue pointer: what GO with no number runs
                "cues_running": [self._number(k) for k in running],
                "recording": self._take.stats() if self._take is not None else None,
                "last_take": self._writers[-1].stats() if self._writers and self._take is None else None,
                "reload_error": self._reload_error,
                "reloads": self._reloads,
                "save_error": self._save_error,
                "unsaved_presets": sorted(self._unsaved),  # recallable, but only until the server stops
                "clip_errors": dict(self._clip_errors),
                "timecode": self._tc,
                "errors": dict(self._counts),
            }

    # -- the show's thread ----------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            final = self._stopping.is_set()
            self._housekeeping(final)
            if final:
                return
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _housekeeping(self, final: bool) -> None:
        for step in (self._do_saves, *(() if final else (self._poll,)), self._write_state):
            try:
                step()
            except Exception:  # noqa: BLE001 - a bug here must not end reloads and saves for the whole show
                log.exception("show %s: %s failed", self.folder, step.__name__)

    def _poll(self) -> None:
        sig = _signature(self.path)
        if sig != self._file_sig:
            self._file_sig = sig
            self._reload()
            return
        with self._lock:
            current = self._file
        if any(self._clip_key(name, spec) != self._clip_keys.get(name) for name, spec in current.clips.items()):
            loaded = self._read_clips(current, self._loaded())
            with self._lock:
                if self._file is current:
                    self._clips, self._clip_errors, self._clip_keys = loaded.clips, loaded.errors, loaded.keys
        takes = self._list_takes()
        with self._lock:
            self._take_names |= takes

    def _reload(self) -> None:
        """Read show.toml again; on an error keep the last good version and say why (once per error)."""
        try:
            if not self.path.exists():
                raise ShowFileError(f"{self.path}: no such file")
            new = read_show_file(self.path, self._dims)
        except ShowFileError as e:
            with self._lock:
                new_error = str(e) != self._reload_error
                self._reload_error = str(e)
                self._counts["reload_errors"] += 1
            if new_error:
                log.error("show: %s; keeping the last good version", e)
            return
        loaded = self._read_clips(new, self._loaded())
        with self._lock:
            # presets saved but not yet written, or that could not be written, stay recallable
            for name, values in [*self._unsaved.items(), *self._saves]:
                new = new.with_preset(name, values)
            self._file = new
            self._clips, self._clip_errors, self._clip_keys = loaded.clips, loaded.errors, loaded.keys
            if self._standby is not None and new.cue(self._standby) is None:
                later = [c.key for c in new.cues if c.key > self._standby]
                self._standby = later[0] if later else None
            self._reload_error = None
            self._reloads += 1
        log.info("show: %s reloaded: %d presets, %d clips, %d cues", self.path, len(new.presets), len(new.clips),
                 len(new.cues))

    def _loaded(self) -> _LoadedClips:
        with self._lock:
            return _LoadedClips(self._clips, self._clip_errors, self._clip_keys)

    def _clip_key(self, name: str, spec: ClipSpec) -> tuple[Any, ...]:
        return spec.file, spec.regions, _signature(self.folder / spec.file)

    def _read_clips(self, show: ShowFile, previous: _LoadedClips | None) -> _LoadedClips:
        """Load every clip of ``show`` whose file or spec changed (file I/O: never on a caller's thread)."""
        clips, errors, keys = {}, {}, {}
        for name, spec in show.clips.items():
            key = self._clip_key(name, spec)
            keys[name] = key
            if previous is not None and previous.keys.get(name) == key:
                if name in previous.clips:
                    clips[name] = previous.clips[name]
                if name in previous.errors:
                    errors[name] = previous.errors[name]
                continue
            try:
                clips[name] = load_clip(name, self.folder / spec.file, spec.regions, self._dims, show.settings.fps)
            except FacerigError as e:
                errors[name] = str(e)
                log.warning("show: clip %s cannot play: %s", name, e)
        return _LoadedClips(clips, errors, keys)

    def _do_saves(self) -> None:
        with self._lock:
            saves = list(self._saves)
            self._saves.clear()
        if not saves:
            return
        for name, values in saves:
            try:
                text = self.path.read_text(encoding="utf-8") if self.path.exists() else None
                new_text = text_with_preset(text, name, values)
                self.folder.mkdir(parents=True, exist_ok=True)
                atomic_write(self.path, new_text)
            except (OSError, ValueError) as e:
                msg = f"preset {name}: cannot save to {self.path} ({getattr(e, 'strerror', None) or e})"
                log.error("show: %s; it stays recallable until the server stops", msg)
                with self._lock:
                    self._save_error = msg
                    self._counts["save_errors"] += 1
                    self._unsaved[name] = values
                continue
            log.info("show: preset %s saved to %s", name, self.path)
            with self._lock:
                self._save_error = None
                self._counts["presets_saved"] += 1
                self._unsaved.pop(name, None)
        self._file_sig = _signature(self.path)
        self._reload()

    def _write_state(self) -> None:
        with self._lock:
            if not self._state_dirty:
                return
            self._state_dirty = False
            state = {"preset": self._last_preset, "standby": self._number(self._standby),
                     "last_cue": self._last_cue.number if self._last_cue is not None else None}
        if not self.folder.is_dir():
            return  # a show with no folder yet has nothing to restore
        try:
            atomic_write(self.folder / STATE_FILE, json.dumps(state) + "\n")
        except OSError as e:
            with self._lock:
                self._counts["state_errors"] += 1
            log.warning("show: cannot write %s (%s)", self.folder / STATE_FILE, e.strerror or e)

    def _restore_state(self) -> None:
        """The last recalled preset (at once) and the standby cue, as the state file left them."""
        path = self.folder / STATE_FILE
        try:
            state = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return
        except (OSError, ValueError) as e:
            log.warning("show: %s ignored (%s)", path, e)
            return
        if not isinstance(state, dict):
            log.warning("show: %s ignored (not a JSON object)", path)
            return
        preset = state.get("preset")
        if isinstance(preset, str) and preset in self._file.presets:
            self._recall(preset, self._file.presets[preset], 0.0, None)
            log.info("show: preset %s restored (the last one recalled)", preset)
        standby = state.get("standby")
        if isinstance(standby, str):
            try:
                key = cue_key(standby)
            except MidiFormatError:
                key = None
            if key is not None and self._file.cue(key) is not None:
                self._standby = key
        self._state_dirty = False

    def _list_takes(self) -> set[str]:
        try:
            return {p[: -len(".jsonl")] for p in os.listdir(self.folder / TAKES_DIR) if p.endswith(".jsonl")}
        except OSError:
            return set()
