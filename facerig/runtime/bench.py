"""``facerig bench``: the performance benchmark of SPEC §7, the full pipeline against the naive one.

Both pipelines run in this process, one after the other, through the real server (facerig.runtime.server):
ZeroMQ control in (a PUSH socket into the server's PULL endpoint), ZeroMQ PUB out, and a ZeroMQ SUB in a
thread of its own that receives the frames as any client would.  Every figure is what that subscriber
saw, timed against what the sender stamped:

- *stream* (``fps``, ``latency_ms_*``): a sender moves both regions' latents along a Lissajous path, one
  message every 2 ms carrying its own ``seq`` and ``t`` (``time.time()`` at the send), so both regions
  change on every frame; the loop is unpaced (it renders as fast as it can).  ``fps`` is the frames the
  subscriber received per second of the measured window, ``fps_rendered`` the frames the server
  rendered.  A message's latency runs from its own ``t`` to the first received frame whose
  ``control_seq`` is at least its ``seq`` (the frame that shows it, or a newer message that replaced it
  before any frame was made): every message counts, also the ones a newer one overtook.
- *steps* (``step_latency_ms_*``): no message for ``quiet_s`` (1 s), then one change; its ``t`` to the
  first received frame that shows it; repeated ``steps`` times.
- ``stages``: mean ms per frame of the prepare stage (decode, texture blend, geometry blend) and the GL
  stage (render, readback), and ``publish_ms``, the ZeroMQ sink's own send call (encode and
  ``send_multipart`` of frame and mesh), which runs in the sink's thread beside the loop.

- *full*: latent grids (decoded once, Poisson-blended once, interpolated per frame), exact DST Poisson
  blending baked into the grid, Laplacian mesh blending by back-substitution, prepare and render
  overlapped (``pipeline_depth`` 2).
- *naive*: the reference: both regions decoded in fp32 every frame, the sparse LU Poisson solve every
  frame, no cache, no overlap.

The head, unless ``--head`` names one: the demo head's mesh with its texture scaled to 1024x1024 and the
paper's region sizes (eyes 360x100, mouth 470x380), driven by VAEs of the ``paper`` preset with seeded
random weights: the benchmark measures speed, and the cost of a decode does not depend on the weights.
The ``quality`` section measures what each speed-up costs against the exact path on the same models
(mean and per-texel maximum error); with random weights those errors say nothing about a face, and the
table says so: run it on a trained head (``--head``) for numbers that do.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import logging
import math
import os
import platform
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from facerig.runtime.netutil import free_port

log = logging.getLogger(__name__)

PAPER_REGIONS = {"eyes": (360, 100), "mouth": (470, 380)}  # width, height at a 1024 texture (paper §6)
BENCH_TEXTURE = 1024
STREAM_PERIOD_S = 0.002  # the sender's message interval in the stream phase
QUIET_S = 1.0  # silence before each step
STEP_GUARD_S = 60.0  # hang guard: a step no frame shows within this long is counted as missed
DRAIN_GUARD_S = 5.0  # hang guard: how long to wait for the window's last frame to reach the subscriber
SPEC_KEYS = ("fps", "fps_rendered", "frame_ms_p50", "frame_ms_p99", "latency_ms_p50", "latency_ms_p99",
             "step_latency_ms_p50", "step_latency_ms_p99", "pipeline_depth", "stages", "machine")
RANDOM_WEIGHTS_NOTE = ("NOTE: random weights (no --head): the error figures below measure these untrained "
                       "models, not a face; run with --head on a trained head for errors that mean something")


# -- the benchmark head ---------------------------------------------------------------------------------
def build_bench_head(root: Path, seed: int = 0, preset: str = "paper") -> Path:
    """Write the paper-sized benchmark head (see the module docstring) into ``root``; returns it."""
    from PIL import Image

    from facerig.head import RegionSpec, demo_head_path, load_head, save_head, vertices_in_roi
    from facerig.registry import REGIONS, Registry

    demo = load_head(demo_head_path())
    scale = BENCH_TEXTURE / demo.texture.shape[1]
    tex = np.asarray(Image.fromarray(demo.texture).resize((BENCH_TEXTURE, BENCH_TEXTURE), Image.BICUBIC))
    vae = Registry().get(REGIONS, "vae")
    import torch

    regions = []
    root.mkdir(parents=True, exist_ok=True)
    for k, spec in enumerate(demo.regions):
        w, h = PAPER_REGIONS.get(spec.name, (int(spec.roi[2] * scale), int(spec.roi[3] * scale)))
        cx = (spec.roi[0] + spec.roi[2] / 2) * scale
        cy = (spec.roi[1] + spec.roi[3] / 2) * scale
        x = int(np.clip(round(cx - w / 2), 0, BENCH_TEXTURE - w))
        y = int(np.clip(round(cy - h / 2), 0, BENCH_TEXTURE - h))
        roi = (x, y, w, h)
        idx = vertices_in_roi(demo.uvs, roi, BENCH_TEXTURE, BENCH_TEXTURE)
        torch.manual_seed(seed + k)
        patches = np.repeat(tex[None, y : y + h, x : x + w], 2, 0)
        verts = np.stack([demo.vertices[idx], demo.vertices[idx] + 1.0])
        model = vae.create(vae.preset_config(preset), patches, verts, preset=preset)
        model.save(root / "regions" / spec.name)
        regions.append(RegionSpec(spec.name, roi, "vae", f"regions/{spec.name}"))
    spec = dataclasses.replace(demo.spec, name="facerig-bench", regions=tuple(regions))
    return save_head(root, spec, tex, demo.vertices, demo.triangles, demo.uvs, demo.basis)


# -- machine ------------------------------------------------------------------------------------------
def machine_info(gl_renderer: str, device: str) -> dict[str, Any]:
    """Cores, CPU model, torch threads and GL renderer (SPEC §7), and what else shapes the figures."""
    import torch

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cores": os.cpu_count(), "cpu": cpu, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "gl_renderer": gl_renderer, "lp_num_threads": os.environ.get("LP_NUM_THREADS", "default"),
            "python": platform.python_version(), "device": device}
    if device == "cuda" and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


# -- what was measured, and what it comes to ------------------------------------------------------------
@dataclasses.dataclass
class RunRecord:
    """The raw measurements of one pipeline's run; :func:`summarise` turns them into the SPEC §7 fields.

    ``received`` holds ``(receive time, frame seq, control_seq)`` per frame the subscriber got, in the
    order it got them; ``sent`` and ``step_sent`` hold ``(seq, t)`` per control message, ``t`` the
    sender's own stamp (Unix seconds, the clock ``received`` uses).
    """

    rendered: int  # frames the server rendered in the measured window
    wall_s: float  # the window's length
    received: list[tuple[float, int, int]]  # the subscriber's frames of the window
    sent: list[tuple[int, float]]  # stream messages sent in the window
    step_received: list[tuple[float, int, int]]  # the subscriber's frames of the step phase
    step_sent: list[tuple[int, float]]  # one message per step
    frame_ms: list[float]  # the server's per-frame time (prepare start to frame handed to the sinks)
    stages: dict[str, list[float]]  # per frame: decode_ms ... readback_ms, and the sinks' enqueue as publish_ms
    send_ms: list[float]  # the ZeroMQ sink's send calls in the window
    pipeline_depth: int


def shown_latencies_ms(sent: Sequence[tuple[int, float]], received: Sequence[tuple[float, int, int]]) -> np.ndarray:
    """Per sent ``(seq, t)``: ms from ``t`` to the first received frame with ``control_seq >= seq``.

    NaN where no received frame shows it.  A frame shows a message when it applied it or a newer one
    (newest value wins), so a message a newer one overtook is shown by the frame that shows the newer.
    """
    if not sent:
        return np.zeros(0)
    seqs = np.array([s for s, _ in sent], np.int64)
    t_sent = np.array([t for _, t in sent], np.float64)
    out = np.full(len(sent), np.nan)
    if not received:
        return out
    recv_t = np.array([r[0] for r in received], np.float64)
    shown = np.maximum.accumulate(np.array([r[2] for r in received], np.int64))  # newest shown so far
    idx = np.searchsorted(shown, seqs, side="left")
    ok = idx < len(received)
    out[ok] = (recv_t[idx[ok]] - t_sent[ok]) * 1e3
    return out


def _pct(values: Sequence[float] | np.ndarray, q: float) -> float | None:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return round(float(np.percentile(v, q)), 2) if v.size else None


def _mean(values: Sequence[float]) -> float:
    return round(float(np.mean(values)), 3) if len(values) else 0.0


def summarise(run: RunRecord) -> dict[str, Any]:
    """The SPEC §7 fields of one run (without ``machine``), plus the counts behind them."""
    lat = shown_latencies_ms(run.sent, run.received)
    steps = shown_latencies_ms(run.step_sent, run.step_received)
    stages = {k: _mean(v) for k, v in run.stages.items()}
    stages["publish_ms"] = _mean(run.send_ms)  # through the socket send, not the hand-over to the sink's queue
    wall = max(run.wall_s, 1e-9)
    return {
        "fps": round(len(run.received) / wall, 2),
        "fps_rendered": round(run.rendered / wall, 2),
        "frame_ms_p50": _pct(run.frame_ms, 50),
        "frame_ms_p99": _pct(run.frame_ms, 99),
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p99": _pct(lat, 99),
        "step_latency_ms_p50": _pct(steps, 50),
        "step_latency_ms_p99": _pct(steps, 99),
        "pipeline_depth": run.pipeline_depth,
        "stages": stages,
        "stages_p99": {k: _pct(v, 99) for k, v in {**run.stages, "publish_ms": run.send_ms}.items()},
        "publish_enqueue_ms": _mean(run.stages.get("publish_ms", [])),
        "frames": run.rendered,
        "frames_received": len(run.received),
        "control_messages": len(run.sent),
        # what the sender managed (it asks for one every 2 ms; on busy cores its thread wakes late)
        "control_interval_ms": _pct(np.diff([t for _, t in run.sent]) * 1e3, 50) if len(run.sent) > 1 else None,
        "control_messages_shown": int(np.isfinite(lat).sum()),
        "steps": len(run.step_sent),
        "steps_missed": int(np.isnan(steps).sum()),
        "wall_s": round(run.wall_s, 3),
    }


# -- one run through the real server ------------------------------------------------------------------
class _Subscriber(threading.Thread):
    """A ZeroMQ SUB on the frame topic: records ``(receive time, seq, control_seq)`` per frame."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(name="bench-subscriber", daemon=True)
        import zmq

        self.sock = zmq.Context.instance().socket(zmq.SUB)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"frame")
        self.sock.setsockopt(zmq.RCVHWM, 4)
        self.sock.connect(endpoint)
        self.stop = threading.Event()
        self.cond = threading.Condition()
        self.records: list[tuple[float, int, int]] = []
        self._shown: list[int] = []  # running maximum of control_seq, for bisect

    def run(self) -> None:
        import zmq

        from facerig.wire import stream

        try:
            while not self.stop.is_set():
                if not self.sock.poll(50):
                    continue
                while True:
                    try:
                        parts = self.sock.recv_multipart(zmq.NOBLOCK)
                    except zmq.Again:
                        break
                    received = time.time()
                    h = stream.decode(parts).header
                    with self.cond:
                        cs = int(h["control_seq"])
                        self.records.append((received, int(h["seq"]), cs))
                        self._shown.append(max(cs, self._shown[-1]) if self._shown else cs)
                        self.cond.notify_all()
        finally:
            self.sock.close(0)

    def wait_for(self, done, timeout: float) -> bool:
        """Wait until ``done()`` (called under the lock) is true; False after ``timeout`` (a hang guard)."""
        with self.cond:
            return self.cond.wait_for(done, timeout)

    def shown(self, seq: int) -> bool:
        return bool(self._shown) and self._shown[-1] >= seq

    def has_frame(self, seq: int) -> bool:
        return bool(self.records) and self.records[-1][1] >= seq

    def since(self, index: int) -> list[tuple[float, int, int]]:
        with self.cond:
            return list(self.records[index:])


class _Driver(threading.Thread):
    """The control sender: a ZeroMQ PUSH into the server's PULL, one thread owning the socket.

    First the stream (a message every ``period`` until :attr:`stream_done` is set), then, once
    :attr:`steps_go` is set, ``steps`` single changes after ``quiet_s`` of silence each, each waited for
    until the subscriber has a frame that shows it; then ``on_done()``.  Every message carries its own
    ``seq`` and ``t``; ``delay_s`` is slept between stamping and sending (a slow sender or network: the
    latency must include it).
    """

    def __init__(self, endpoint: str, regions: list[str], sub: _Subscriber, steps: int, quiet_s: float,
                 on_done, period: float = STREAM_PERIOD_S, delay_s: float = 0.0, amplitude: float = 3.0) -> None:
        super().__init__(name="bench-sender", daemon=True)
        self.endpoint, self.regions, self.sub = endpoint, regions, sub
        self.steps, self.quiet_s, self.on_done = steps, quiet_s, on_done
        self.period, self.delay_s, self.amplitude = period, delay_s, amplitude
        self.stream_done = threading.Event()
        self.steps_go = threading.Event()
        self.abort = threading.Event()
        self.sent: list[tuple[int, float]] = []
        self.step_sent: list[tuple[int, float]] = []
        self.failure: BaseException | None = None
        self._seq = 0

    def _send(self, sock: Any, values: dict[str, tuple[float, float]]) -> tuple[int, float]:
        from facerig.wire.control import encode_control

        self._seq += 1
        t = time.time()
        if self.delay_s > 0:
            time.sleep(self.delay_s)
        sock.send(encode_control({**{k: list(v) for k, v in values.items()}, "seq": self._seq, "t": t}))
        return self._seq, t

    def run(self) -> None:
        import zmq

        sock = zmq.Context.instance().socket(zmq.PUSH)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(self.endpoint)
        try:
            t0 = time.monotonic()
            while not self.stream_done.wait(self.period):
                t = time.monotonic() - t0
                a = self.amplitude
                values = {name: (a * math.sin(2.1 * t + k), a * math.sin(1.3 * t + 0.7 * k))
                          for k, name in enumerate(self.regions)}
                self.sent.append(self._send(sock, values))
            while not self.steps_go.wait(0.1):
                if self.abort.is_set():
                    return
            for i in range(self.steps):
                if self.abort.wait(self.quiet_s):
                    return
                a = 2.0 if i % 2 == 0 else -2.0  # alternate, so every step is a change
                seq, t = self._send(sock, {name: (a, -a) for name in self.regions})
                self.step_sent.append((seq, t))
                guard = time.monotonic() + STEP_GUARD_S  # a hang guard: a step never shown counts as missed
                while not self.sub.wait_for(lambda s=seq: self.sub.shown(s), 0.1):
                    if self.abort.is_set() or time.monotonic() > guard:
                        break
        except BaseException as exc:  # surfaced by the caller
            self.failure = exc
        finally:
            sock.close(0)
            self.on_done()


def run_pipeline(head_dir: Path, kind: str, frames: int, warmup: int, device: str, options: dict[str, Any],
                 steps: int = 25, quiet_s: float = QUIET_S) -> tuple[RunRecord, dict[str, Any], str]:
    """Serve ``head_dir`` with the ``full`` or ``naive`` settings: ``frames`` frames of the stream, then
    ``steps`` steps -> (the raw record, extra facts of the run, the GL renderer's name)."""
    from facerig.compose.compositor import BlendOptions
    from facerig.compose.pipeline import STAGES, DecodeOptions
    from facerig.control.state import SmoothingConfig
    from facerig.head import load_head
    from facerig.registry import Registry
    from facerig.runtime.config import EndpointsConfig, RenderOptions, ServeConfig
    from facerig.runtime.server import Server

    pull, pub = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    full = kind == "full"
    cfg = ServeConfig(
        fps=1000.0, endpoints=EndpointsConfig(osc="none", zmq_in="none", zmq_pull=pull, zmq_out=pub, web="none",
                                                vmc="none"),
        smoothing=SmoothingConfig(time_constant=0.0), status_interval_s=3600.0,
        render=RenderOptions(gl_threads=options.get("gl_threads", 0)),
        blend=BlendOptions(poisson_solver="dst" if full else "exact"),
        decode=DecodeOptions(cache="grid" if full else "none", grid_cells=options.get("grid_cells", 17),
                             torch_threads=options.get("torch_threads", 1), device=device,
                             cache_dir=options.get("cache_dir", "")),
        pipeline_depth=2 if full else 1,
        show="none",  # a show folder in the working directory must not change what is measured
    )
    head = load_head(head_dir)
    server = Server(cfg, head, Registry())
    server.preparer.always = not full  # the naive pipeline decodes every region every frame
    t0 = time.perf_counter()
    server.start(wait_for_grids=True)
    setup_s = time.perf_counter() - t0
    sink = next(s for s in server.sinks if s.name == "zmq")
    sub = _Subscriber(pub)
    sub.start()
    driver = _Driver(pull, [r.name for r in head.regions], sub, steps, quiet_s, on_done=server.stop_event.set,
                     delay_s=options.get("send_delay_s", 0.0))
    driver.start()
    try:
        server.run(frames=warmup)  # the subscriber connects meanwhile (PUB drops frames until then)
        guard = time.monotonic() + DRAIN_GUARD_S
        while not sub.wait_for(lambda: bool(sub.records), 0.2):
            if time.monotonic() > guard:
                raise RuntimeError(f"the bench's subscriber received no frame from {pub}")
            server.run(frames=1)
        # The window: unbounded per-frame lists from here on, so every frame of it counts.
        server.stats.stages = {k: collections.deque() for k in STAGES}
        server.stats.frame_ms = collections.deque()
        sink.send_ms = collections.deque()
        decodes0, seq0, rec0 = server.preparer.decodes, server.seq, len(sub.since(0))
        w0, t1 = time.time(), time.perf_counter()
        rendered = server.run(frames=frames)
        wall = time.perf_counter() - t1
        w1, seq1 = time.time(), server.seq
        decodes = server.preparer.decodes - decodes0
        driver.stream_done.set()
        sub.wait_for(lambda: sub.has_frame(seq1 - 1), DRAIN_GUARD_S)  # the window's last frames arrive
        received = [r for r in sub.since(rec0) if seq0 <= r[1] < seq1]
        sent = [(s, t) for s, t in driver.sent if w0 <= t < w1]
        stage_lists = {k: list(v) for k, v in server.stats.stages.items()}
        frame_ms, send_ms = list(server.stats.frame_ms), list(sink.send_ms)
        step0 = len(sub.since(0))
        if steps > 0:
            driver.steps_go.set()
            server.run()  # until the driver's last step is shown (it sets stop_event)
        step_received = sub.since(step0)
    finally:
        driver.abort.set()
        driver.steps_go.set()
        driver.stream_done.set()
        driver.join(5)
        sub.stop.set()
        sub.join(2)
        gl = server.renderer.gl_renderer if server.renderer is not None else "unknown"
        sinks = {s.name: s.stats() for s in server.sinks}
        info = dict(server.grid_info)
        server.close()
    if driver.failure is not None:
        raise driver.failure
    record = RunRecord(rendered=rendered, wall_s=wall, received=received, sent=sent,
                       step_received=step_received, step_sent=list(driver.step_sent), frame_ms=frame_ms,
                       stages=stage_lists, send_ms=send_ms, pipeline_depth=cfg.pipeline_depth)
    n_regions = len(head.regions)
    extra = {
        "region_updates_per_frame": round(decodes / max(rendered, 1) / max(n_regions, 1), 3),
        "setup_s": round(setup_s, 2),
        "grids": info,
        "settings": {"decode": dataclasses.asdict(cfg.decode), "blend": dataclasses.asdict(cfg.blend),
                     "control": f"ZeroMQ PUSH every {STREAM_PERIOD_S * 1e3:g} ms", "quiet_s": quiet_s,
                     "send_delay_s": options.get("send_delay_s", 0.0)},
        "sinks": sinks,
    }
    return record, extra, gl


# -- what each speed-up costs -------------------------------------------------------------------------
def _errors(approx: Sequence[np.ndarray], exact: Sequence[np.ndarray]) -> tuple[float, float]:
    """Mean absolute error over every texel of every sample, and the largest per-texel error."""
    d = [np.abs(np.asarray(a, np.float64) - np.asarray(e, np.float64)) for a, e in zip(approx, exact, strict=True)]
    return float(np.mean([x.mean() for x in d])), float(max(x.max() for x in d))


def quality(head_dir: Path, grid_cells: int, device: str, samples: int = 16, cache_dir: str = "") -> dict[str, Any]:
    """Per region: the grid's and bf16's texture error against exact fp32 decodes, and Jacobi-25 against
    the exact Poisson solve, each as the mean and the per-texel maximum.

    Also the time of each decode variant (batch 1, median of a few), so every idea has its speed and its
    error side by side.
    """
    from facerig.compose.compositor import BlendOptions, Compositor
    from facerig.compose.pipeline import DecodeOptions, grid_for
    from facerig.compose.texblend import TextureBlender
    from facerig.head import load_head
    from facerig.registry import Registry, load_region_models

    head = load_head(head_dir)
    models = load_region_models(head, Registry())
    comp = Compositor.for_head(head, BlendOptions())
    out: dict[str, Any] = {}
    rng = np.random.default_rng(1)
    for name, model in models.items():
        model.to(device)
        r: dict[str, Any] = {"patch": list(model.patch_shape)}
        z = rng.uniform(-3, 3, size=(samples, model.latent_dim)).astype(np.float32)
        exact = [model.decode_batch(z[i : i + 1]) for i in range(samples)]
        one = z[:1]
        r["decode_fp32_ms"] = _median_ms(functools.partial(model.decode_batch, one))
        if device == "cpu" and (low := model.reduced_precision(device)) is not None:
            with low:
                bf = [model.decode_batch(z[i : i + 1]) for i in range(samples)]
                r["decode_bf16_ms"] = _median_ms(functools.partial(model.decode_batch, one))
            r["bf16_texture_mae"], r["bf16_texture_max"] = _errors([b[0][0] for b in bf], [e[0][0] for e in exact])
        if model.latent_dim == 2:
            opts = DecodeOptions(grid_cells=grid_cells, device=device, cache_dir=cache_dir)
            grid, secs, cached = grid_for(model, head.region_path(name), comp, name, opts)
            # Between the grid's points (where it is exact up to uint8 storage): the error a user sees.
            zg = rng.uniform(grid.lows, grid.highs, size=(samples, 2)).astype(np.float32)
            looked = [grid.lookup(zk) for zk in zg]
            ep, ev = model.decode_batch(zg)
            mae, worst = _errors([p for p, _ in looked], np.clip(comp.blend_patches(name, ep), 0.0, 1.0))
            r["grid"] = {"cells": grid_cells, "build_s": round(secs, 2), "from_cache": cached,
                         "bytes": int(grid.patches.nbytes + grid.vertices.nbytes), "samples": samples,
                         "texture_mae": mae, "texture_max": worst,
                         "geometry_mad": float(np.mean([np.abs(v - e).mean() for (_, v), e in zip(looked, ev, strict=True)]))}
            r["grid_lookup_ms"] = _median_ms(functools.partial(grid.lookup, np.float32([0.37, -1.21])))
        patches = np.stack([e[0][0] for e in exact[:4]])
        roi = head.region(name).roi
        blenders = {m: TextureBlender(head.texture, roi, method=m) for m in ("exact", "dst", "jacobi")}
        ref = blenders["exact"].blend_batch(patches)
        for method, tb in blenders.items():
            if method != "exact":
                mae, worst = _errors(list(tb.blend_batch(patches)), list(ref))
                r[f"poisson_{method}_mae_vs_exact"], r[f"poisson_{method}_max_vs_exact"] = mae, worst
            r[f"poisson_{method}_ms"] = _median_ms(functools.partial(tb.blend, patches[0]))
        out[name] = r
    return out


def _median_ms(fn, repeats: int = 5) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return round(float(np.median(times)), 3)


# -- the command --------------------------------------------------------------------------------------
def bench(head: Path | None = None, frames: int = 300, naive_frames: int = 20, device: str = "cpu",
          grid_cells: int = 17, with_quality: bool = True, options: dict[str, Any] | None = None,
          steps: int = 25, naive_steps: int = 10, quiet_s: float = QUIET_S) -> dict[str, Any]:
    """Run both pipelines (and the quality section) -> the SPEC §7 result dictionary."""
    import torch

    options = dict(options or {}, grid_cells=grid_cells)
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: torch sees no CUDA device here")
    machine_load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    with tempfile.TemporaryDirectory(prefix="facerig-bench-") as tmp:
        random_weights = head is None
        if head is None:
            head = build_bench_head(Path(tmp) / "head")
            source = "paper-sized demo head, VAE preset paper, seeded random weights"
        else:
            source = str(head)
        from facerig.head import load_head

        spec = load_head(head)
        parts, gl = {}, {}
        for kind, n, warm, k in (("full", frames, 20, steps), ("naive", naive_frames, 2, naive_steps)):
            record, extra, gl[kind] = run_pipeline(head, kind, n, warmup=warm, device=device, options=options,
                                                   steps=k, quiet_s=quiet_s)
            parts[kind] = {**summarise(record), **extra}
        q = quality(head, grid_cells, device, cache_dir=options.get("cache_dir", "")) if with_quality else None
    machine = machine_info(gl["full"], device)
    if machine_load is not None:
        machine["loadavg_1m"] = round(machine_load, 2)  # at the start, before the bench's own load
    full, naive = ({**parts[k], "machine": machine} for k in ("full", "naive"))
    result = {**{k: full[k] for k in SPEC_KEYS}, "full": full, "naive": naive,
              "speedup_vs_naive": round(full["fps"] / naive["fps"], 1) if naive["fps"] else None,
              "head": {"source": source, "random_weights": random_weights,
                       "texture": list(spec.texture.shape[:2][::-1]),
                       "regions": {r.name: list(r.roi[2:]) for r in spec.regions}, "output": [512, 512]}}
    if q is not None:
        result["quality"] = q
    return result


def table(result: dict[str, Any]) -> str:
    """The result as a small text table (what the command prints)."""
    full, naive = result["full"], result["naive"]
    rows = [("", "full", "naive")]
    for key in ("fps", "fps_rendered", "frame_ms_p50", "frame_ms_p99", "latency_ms_p50", "latency_ms_p99",
                "step_latency_ms_p50", "step_latency_ms_p99", "steps", "control_interval_ms", "pipeline_depth",
                "region_updates_per_frame"):
        rows.append((key, full[key], naive[key]))
    for key in full["stages"]:
        rows.append((key, full["stages"][key], naive["stages"][key]))
    width = max(len(str(r[0])) for r in rows)
    lines = [f"{str(a):<{width}}  {str(b):>10}  {str(c):>10}" for a, b, c in rows]
    m = result["machine"]
    lines.append(f"full is {result['speedup_vs_naive']}x the naive pipeline's fps (frames a subscriber received) | "
                 f"{m['cores']} cores, {m['cpu']}, torch threads {m['torch_threads']}, GL {m['gl_renderer']}, "
                 f"load {m.get('loadavg_1m', '?')} at start")
    if result.get("quality"):
        lines.append("what each speed-up costs (texture error, RGB in [0, 1]: mean / largest per texel):")
        if result["head"].get("random_weights"):
            lines.append(RANDOM_WEIGHTS_NOTE)
    for name, q in result.get("quality", {}).items():
        g = q.get("grid", {})
        lines.append(f"{name} {q['patch'][1]}x{q['patch'][0]}: decode fp32 {q['decode_fp32_ms']} ms"
                     + (f", bf16 {q['decode_bf16_ms']} ms (error {q['bf16_texture_mae']:.5f} / "
                        f"{q['bf16_texture_max']:.5f})" if "decode_bf16_ms" in q else "")
                     + (f", grid {g['cells']}x{g['cells']} lookup {q['grid_lookup_ms']} ms (error "
                        f"{g['texture_mae']:.5f} / {g['texture_max']:.5f})" if g else "")
                     + f"; Poisson exact {q['poisson_exact_ms']} ms, dst {q['poisson_dst_ms']} ms, jacobi-25 "
                       f"{q['poisson_jacobi_ms']} ms (error vs exact {q['poisson_jacobi_mae_vs_exact']:.4f} / "
                       f"{q['poisson_jacobi_max_vs_exact']:.4f})")
    return "\n".join(lines)


def write_json(result: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
