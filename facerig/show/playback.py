"""Clip playback and motion-graph concatenation in latent space (paper §6), with no threads or files.

A clip is a parameter track held in memory (:class:`LoadedClip`).  What the show plays are *voices*,
each holding some regions: a :class:`ClipVoice` plays a clip on its own clock (any speed, once or
looped); a :class:`TransitionVoice` moves from where the face was to a preset's latents.  The show
advances every voice once per frame and writes their values into the control state.

Concatenation, as the paper does it for captured sequences (interpolating in the latent space is what
makes the joins seamless): when clip B follows clip A on some regions, the pair of frames (i of A, j of
B) with the smallest latent distance is looked for among the frames A will reach within the next
``window_s`` clip seconds (or before its end) and B's first ``window_s``; A plays on until frame i, B
starts at frame j, and the two are crossfaded in latent space over ``blend_s`` (an S-curve), A still
moving under the fade.  A clip starting from a still face fades in from the face's values the same way.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal
from pathlib import Path

import numpy as np

from facerig.errors import FacerigError
from facerig.wire.track import read_track


class ClipError(FacerigError):
    """A clip file that cannot be played; the message names the file."""


def smoothstep(x: float) -> float:
    """0..1 -> 0..1 with zero slope at both ends: a fade with no jerk at its start or end."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True, eq=False)
class LoadedClip:
    """A parameter track in memory: ``times`` (N,) seconds from the first frame, ``latents[region]`` (N, D)."""

    name: str
    path: str
    times: np.ndarray
    latents: Mapping[str, np.ndarray]

    def __deepcopy__(self, memo: dict) -> LoadedClip:  # voices are copied; the frames they play are shared
        return self

    def __len__(self) -> int:
        return len(self.times)

    @property
    def regions(self) -> tuple[str, ...]:
        return tuple(self.latents)

    @property
    def last(self) -> float:
        """Time of the last frame."""
        return float(self.times[-1])

    @property
    def period(self) -> float:
        """Loop length: the last frame is shown for one frame spacing before the first comes round."""
        t = self.times
        step = float(t[-1] - t[-2]) if len(t) > 1 else 0.0
        return self.last + (step if step > 0 else 1.0 / 30.0)

    def frame_vector(self, k: int, regions: Sequence[str]) -> np.ndarray:
        return np.concatenate([self.latents[r][k] for r in regions])

    def sample(self, pos: float, loop: bool, regions: Sequence[str]) -> dict[str, np.ndarray]:
        """Latents at clip time ``pos``, interpolated linearly between frames (around the loop's seam)."""
        t, n = self.times, len(self.times)
        if n == 1:
            return {r: self.latents[r][0] for r in regions}
        if loop:
            p = pos % self.period
            if p > self.last:
                i0, i1, f = n - 1, 0, (p - self.last) / (self.period - self.last)
                return {r: self.latents[r][i0] * (1 - f) + self.latents[r][i1] * f for r in regions}
        else:
            p = min(max(pos, 0.0), self.last)
        i0 = min(int(np.searchsorted(t, p, side="right")) - 1, n - 2)
        i0 = max(i0, 0)
        span = float(t[i0 + 1] - t[i0])
        f = min(max((p - float(t[i0])) / span, 0.0), 1.0) if span > 0 else 1.0
        return {r: self.latents[r][i0] * (1 - f) + self.latents[r][i0 + 1] * f for r in regions}


def load_clip(name: str, path: Path, regions: Sequence[str], region_dims: Mapping[str, int],
              fps: float) -> LoadedClip:
    """Read a clip's track (SPEC §1; a take is one too) and keep the regions it plays.

    ``regions`` () means every region of the track that the head has.  ClipError (naming the file)
    for a missing, malformed or mismatched track.
    """
    track = read_track(path, fps)  # TrackError is a FacerigError naming the file and line
    wanted = list(regions) or [r for r in track.latents if r in region_dims]
    if not wanted:
        raise ClipError(f"{path}: none of the track's regions ({', '.join(track.latents)}) is a region of "
                        f"this head ({', '.join(region_dims)})")
    latents = {}
    for r in wanted:
        if r not in track.latents:
            raise ClipError(f"{path}: no {r!r} latents in this track (it has {', '.join(track.latents)})")
        values = np.asarray(track.latents[r], dtype=np.float64)
        if values.shape[1] != region_dims[r]:
            raise ClipError(f"{path}: {r!r} has {values.shape[1]} latent axes, the head's model "
                            f"{region_dims[r]}")
        values.setflags(write=False)
        latents[r] = values
    times = np.asarray(track.times, dtype=np.float64) - track.times[0]
    times.setflags(write=False)
    return LoadedClip(name, str(path), times, latents)


def best_pair(a: np.ndarray, b: np.ndarray) -> tuple[int, int]:
    """Indices (i, j) minimising the squared latent distance between ``a[i]`` (M, D) and ``b[j]`` (N, D).

    Ties (within rounding: 1e-9 relative) go to the smallest i, then the smallest j: the candidates come
    in the order they are reached, so the earliest of equally good joins is taken.
    """
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)  # (M, N)
    rows = d.min(axis=1)
    i = int(np.flatnonzero(rows <= rows.min() * (1 + 1e-9) + 1e-12)[0])
    return i, int(np.argmin(d[i]))


class Voice:
    """Something the show plays on some regions: advanced once per frame, then asked for its values."""

    regions: tuple[str, ...]
    cue: Decimal | None
    paused: bool = False
    done: bool = False

    def advance(self, dt_clip: float, dt_wall: float) -> None:
        raise NotImplementedError

    def values(self) -> dict[str, np.ndarray]:
        raise NotImplementedError


class TransitionVoice(Voice):
    """From the face's values to a preset's over ``seconds`` (an S-curve in latent space)."""

    def __init__(self, preset: str, start: Mapping[str, np.ndarray], target: Mapping[str, np.ndarray],
                 seconds: float, cue: Decimal | None = None) -> None:
        self.preset = preset
        self.regions = tuple(target)
        self.start = {r: np.asarray(start[r], dtype=np.float64) for r in target}
        self.target = {r: np.asarray(v, dtype=np.float64) for r, v in target.items()}
        self.seconds = max(0.0, float(seconds))
        self.elapsed = 0.0
        self.cue = cue

    @property
    def progress(self) -> float:
        return 1.0 if self.seconds <= 0 else min(self.elapsed / self.seconds, 1.0)

    def advance(self, dt_clip: float, dt_wall: float) -> None:
        if self.paused or self.done:
            return
        self.elapsed += dt_wall
        if self.elapsed >= self.seconds:
            self.done = True

    def values(self) -> dict[str, np.ndarray]:
        w = smoothstep(self.progress)
        return {r: self.start[r] + (self.target[r] - self.start[r]) * w for r in self.regions}


@dataclass
class LeadIn:
    """How a clip voice joins: after ``source`` (the clip it follows, a copy on the shared regions) has
    travelled to ``switch_at``, a crossfade of ``blend_s`` from the source, and from ``static`` (the face
    as it was) on the regions no source plays."""

    source: ClipVoice | None
    switch_at: float  # the source's `travelled` at the join
    static: dict[str, np.ndarray]
    blend_s: float
    waiting: bool
    elapsed: float = 0.0


class ClipVoice(Voice):
    """A clip on its own clock: ``pos`` in clip seconds, moved by ``speed`` x the frame's time step."""

    def __init__(self, clip: LoadedClip, regions: Sequence[str], speed: float = 1.0, loop: bool = False,
                 cue: Decimal | None = None, next_name: str = "") -> None:
        self.clip = clip
        self.regions = tuple(regions)
        self.speed = float(speed)
        self.loop = bool(loop)
        self.cue = cue
        self.next_name = next_name
        self.pos = clip.last if self.speed < 0 else 0.0
        self.travelled = 0.0  # clip seconds moved so far, whatever the direction
        self.lead_in: LeadIn | None = None
        self.chained = False  # its `next` clip has been set to follow it

    @property
    def name(self) -> str:
        return self.clip.name

    def restricted(self, regions: Sequence[str]) -> ClipVoice:
        """A copy playing only ``regions`` (the frames are shared, the clock and lead-in copied)."""
        other = copy.deepcopy(self)
        other.regions = tuple(r for r in self.regions if r in regions)
        return other

    def remaining(self) -> float:
        """Clip seconds of travel left before a once-only clip ends (infinite while it loops)."""
        if self.loop:
            return math.inf
        return max(self.pos, 0.0) if self.speed < 0 else max(self.clip.last - self.pos, 0.0)

    def advance(self, dt_clip: float, dt_wall: float) -> None:
        if self.paused or self.done:
            return
        li = self.lead_in
        if li is not None and li.waiting:
            if li.source is not None:
                li.source.advance(dt_clip, dt_wall)
            if li.source is None or li.source.travelled >= li.switch_at or li.source.done:
                li.waiting = False  # the join: this clip starts at its frame j from the next step on
            return
        step = dt_clip * self.speed
        self.pos += step
        self.travelled += abs(step)
        if not self.loop:
            if self.speed >= 0 and self.pos >= self.clip.last or self.speed < 0 and self.pos <= 0.0:
                self.done = True
            self.pos = min(max(self.pos, 0.0), self.clip.last)
        if li is not None:
            if li.source is not None:
                li.source.advance(dt_clip, dt_wall)
            li.elapsed += dt_wall
            if li.elapsed >= li.blend_s:
                self.lead_in = None

    def values(self) -> dict[str, np.ndarray]:
        li = self.lead_in
        if li is None:
            return self.clip.sample(self.pos, self.loop, self.regions)
        w = 0.0 if li.waiting else (1.0 if li.blend_s <= 0 else smoothstep(li.elapsed / li.blend_s))
        src = li.source.values() if li.source is not None else {}
        own = self.clip.sample(self.pos, self.loop, self.regions) if w > 0 else {}
        out = {}
        for r in self.regions:
            a = src.get(r, li.static.get(r))
            if a is None:
                if w > 0:
                    out[r] = own[r]
            elif w <= 0:
                out[r] = a
            else:
                out[r] = a * (1 - w) + own[r] * w
        return out

    # -- concatenation ----------------------------------------------------------------------------------
    def upcoming(self, window: float, regions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Candidate join frames on this clip's path: (clip seconds of travel until each (M,), latents
        over ``regions`` (M, D)).  The first is where it is now; then every frame it reaches within
        ``window`` clip seconds, in order (around the loop, or up to its end)."""
        now = self.clip.sample(self.pos, self.loop, regions)
        deltas, vectors = [0.0], [np.concatenate([now[r] for r in regions])]
        if self.speed != 0 and not self.paused and not self.done:
            t = self.clip.times
            d = (t - self.pos) if self.speed > 0 else (self.pos - t)
            if self.loop:
                d = d % self.clip.period
            for k in np.argsort(d, kind="stable"):
                if 0 < d[k] <= window:
                    deltas.append(float(d[k]))
                    vectors.append(self.clip.frame_vector(int(k), regions))
        return np.asarray(deltas), np.stack(vectors)

    def starts(self, window: float, regions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Candidate frames to start at: (clip time (N,), latents (N, D)) within the first ``window`` clip
        seconds of travel (the last ones when it plays backwards)."""
        t = self.clip.times
        near = t <= window if self.speed >= 0 else t >= self.clip.last - window
        idx = np.flatnonzero(near)
        if self.speed < 0:
            idx = idx[::-1]  # in the order they would be reached
        if idx.size == 0:
            idx = np.array([0 if self.speed >= 0 else len(t) - 1])
        return t[idx].astype(np.float64), np.stack([self.clip.frame_vector(int(k), regions) for k in idx])

    def follow(self, previous: ClipVoice | None, static: Mapping[str, np.ndarray], window: float,
               blend_s: float) -> tuple[float, float] | None:
        """Join this voice onto ``previous`` (already a copy on the regions they share) at the
        best-matching frame pair, or fade in from ``static`` where there is none.

        Returns (clip seconds ``previous`` plays on before the join, this clip's start time), or None
        without a previous clip.
        """
        if previous is None or not previous.regions:
            self.lead_in = LeadIn(None, 0.0, dict(static), blend_s, waiting=False)
            return None
        shared = previous.regions
        deltas, a = previous.upcoming(window, shared)
        positions, b = self.starts(window, shared)
        i, j = best_pair(a, b)
        self.pos = float(positions[j])
        self.lead_in = LeadIn(previous, previous.travelled + float(deltas[i]), dict(static), blend_s,
                              waiting=deltas[i] > 0)
        return float(deltas[i]), self.pos
