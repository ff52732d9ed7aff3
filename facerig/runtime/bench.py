"""``facerig bench``: the performance benchmark of SPEC §7, the full pipeline against the naive one.

Both pipelines run in this process, one after the other, through the real server (facerig.runtime.server):
OSC over UDP in, ZeroMQ PUB out, a subscriber thread that receives every frame.  A sender thread moves
both regions' latents along a Lissajous path every 2 ms, so both regions change on every frame; the
loop is unpaced (it renders as fast as it can), which is what ``fps`` measures.  Latency is the
subscriber's receive time minus the frame's ``control_t`` (the time the server received the newest
control message; on loopback that is within ~0.1 ms of the send).

- *full*: latent grids (decoded once, Poisson-blended once, interpolated per frame), exact DST Poisson
  blending baked into the grid, Laplacian mesh blending by back-substitution, prepare and render
  overlapped (``pipeline_depth`` 2).
- *naive*: the reference: both regions decoded in fp32 every frame, the sparse LU Poisson solve every
  frame, no cache, no overlap.

The head, unless ``--head`` names one: the demo head's mesh with its texture scaled to 1024x1024 and the
paper's region sizes (eyes 360x100, mouth 470x380), driven by VAEs of the ``paper`` preset with seeded
random weights: the benchmark measures speed, and the cost of a decode does not depend on the weights.
The ``quality`` section measures what each speed-up costs against the exact path on the same models;
run it on a trained head (``--head``) for numbers that mean something for a face.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import platform
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from facerig.runtime.netutil import free_port

log = logging.getLogger(__name__)

PAPER_REGIONS = {"eyes": (360, 100), "mouth": (470, 380)}  # width, height at a 1024 texture (paper §6)
BENCH_TEXTURE = 1024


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


# -- one run through the real server ------------------------------------------------------------------
class _Sender(threading.Thread):
    """Moves every region's latent along a Lissajous path, one OSC message per region every ``period``."""

    def __init__(self, port: int, regions: list[str], period: float = 0.002, amplitude: float = 3.0) -> None:
        super().__init__(name="bench-sender", daemon=True)
        self.port, self.regions, self.period, self.amplitude = port, regions, period, amplitude
        self.stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        from facerig.wire.osc import encode_message

        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.monotonic()
        try:
            while not self.stop.wait(self.period):
                t = time.monotonic() - t0
                for k, name in enumerate(self.regions):
                    a = self.amplitude
                    z = (a * math.sin(2.1 * t + k), a * math.sin(1.3 * t + 0.7 * k))
                    sock.sendto(encode_message(f"/facerig/{name}/xy", [float(z[0]), float(z[1])]),
                                ("127.0.0.1", self.port))
                    self.sent += 1
        finally:
            sock.close()


class _Subscriber(threading.Thread):
    """Receives frames from the PUB socket and records receive time minus ``control_t``."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(name="bench-subscriber", daemon=True)
        import zmq

        self.ctx = zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"frame")
        self.sock.setsockopt(zmq.RCVHWM, 4)
        self.sock.connect(endpoint)
        self.stop = threading.Event()
        self.latencies_ms: list[float] = []
        self.seqs: list[int] = []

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
                    msg = stream.decode(parts)
                    self.latencies_ms.append(max(0.0, received - msg.header["control_t"]) * 1e3)
                    self.seqs.append(int(msg.header["seq"]))
        finally:
            self.sock.close(0)


def _pct(values: list[float] | np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def run_pipeline(head_dir: Path, kind: str, frames: int, warmup: int, device: str,
                 options: dict[str, Any]) -> tuple[dict[str, Any], str]:
    """Serve ``head_dir`` with the ``full`` or ``naive`` settings for ``frames`` frames.

    -> (the SPEC §7 fields of this pipeline, the GL renderer's name).
    """
    from facerig.compose.compositor import BlendOptions
    from facerig.compose.pipeline import DecodeOptions
    from facerig.control.state import SmoothingConfig
    from facerig.head import load_head
    from facerig.registry import Registry
    from facerig.runtime.config import EndpointsConfig, RenderOptions, ServeConfig
    from facerig.runtime.server import Server

    osc_port, pub_port = free_port(), free_port()
    pub = f"tcp://127.0.0.1:{pub_port}"
    full = kind == "full"
    cfg = ServeConfig(
        fps=1000.0, endpoints=EndpointsConfig(osc=f"127.0.0.1:{osc_port}", zmq_in="none", zmq_pull="none", zmq_out=pub),
        smoothing=SmoothingConfig(time_constant=0.0), status_interval_s=3600.0,
        render=RenderOptions(gl_threads=options.get("gl_threads", 0)),
        blend=BlendOptions(poisson_solver="dst" if full else "exact"),
        decode=DecodeOptions(cache="grid" if full else "none", grid_cells=options.get("grid_cells", 17),
                             torch_threads=options.get("torch_threads", 1), device=device,
                             cache_dir=options.get("cache_dir", "")),
        pipeline_depth=2 if full else 1,
    )
    head = load_head(head_dir)
    server = Server(cfg, head, Registry())
    server.preparer.always = not full  # the naive pipeline decodes every region every frame
    t0 = time.perf_counter()
    server.start(wait_for_grids=True)
    setup_s = time.perf_counter() - t0
    sub = _Subscriber(pub)
    sub.start()
    sender = _Sender(osc_port, [r.name for r in head.regions])
    sender.start()
    try:
        time.sleep(0.3)  # the subscriber connects (PUB drops frames until then) and controls flow
        server.run(frames=warmup)
        for d in server.stats.stages.values():
            d.clear()
        server.stats.frame_ms.clear()
        decodes0, seq0 = server.preparer.decodes, server.seq
        sub_start = len(sub.latencies_ms)
        t1 = time.perf_counter()
        rendered = server.run(frames=frames)
        wall = time.perf_counter() - t1
        decodes = server.preparer.decodes - decodes0
        time.sleep(0.3)  # the last frames reach the subscriber
    finally:
        sender.stop.set()
        sub.stop.set()
        sender.join(2)
        sub.join(2)
        gl = server.renderer.gl_renderer if server.renderer is not None else "unknown"
        sinks = {s.name: s.stats() for s in server.sinks}
        info = dict(server.grid_info)
        server.close()
    lat = sub.latencies_ms[sub_start:]
    stats = server.stats
    n_regions = len(head.regions)
    out = {
        "fps": round(rendered / wall, 2),
        "frames": rendered,
        "frame_ms_p50": _pct(list(stats.frame_ms), 50),
        "frame_ms_p99": _pct(list(stats.frame_ms), 99),
        "latency_ms_p50": _pct(lat, 50),
        "latency_ms_p99": _pct(lat, 99),
        "frames_received": len([s for s in sub.seqs if s >= seq0]),
        "pipeline_depth": cfg.pipeline_depth,
        "stages": {k: round(float(np.mean(v)), 3) if v else 0.0 for k, v in stats.stages.items()},
        "stages_p99": {k: round(float(np.percentile(v, 99)), 3) if v else 0.0 for k, v in stats.stages.items()},
        "region_updates_per_frame": round(decodes / max(rendered, 1) / max(n_regions, 1), 3),
        "setup_s": round(setup_s, 2),
        "grids": info,
        "settings": {"decode": dataclasses.asdict(cfg.decode), "blend": dataclasses.asdict(cfg.blend)},
        "sinks": sinks,
    }
    return out, gl


# -- what each speed-up costs -------------------------------------------------------------------------
def quality(head_dir: Path, grid_cells: int, device: str, samples: int = 16, cache_dir: str = "") -> dict[str, Any]:
    """Per region: the grid's and bf16's texture MAE against exact fp32 decodes, and Jacobi-25 against exact.

    Also the time of each decode variant (batch 1, median of a few), so every idea has its speed and its
    error side by side.
    """
    from facerig.compose.compositor import BlendOptions, Compositor
    from facerig.compose.decodecache import grid_error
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
            r["bf16_texture_mae"] = float(np.mean([np.abs(b[0] - e[0]).mean() for b, e in zip(bf, exact, strict=True)]))
        if model.latent_dim == 2:
            opts = DecodeOptions(grid_cells=grid_cells, device=device, cache_dir=cache_dir)
            grid, secs, cached = grid_for(model, head.region_path(name), comp, name, opts)
            err = grid_error(grid, model.decode_batch, functools.partial(comp.blend_patches, name), samples=samples)
            r["grid"] = {"cells": grid_cells, "build_s": round(secs, 2), "from_cache": cached,
                         "bytes": int(grid.patches.nbytes + grid.vertices.nbytes), **err}
            r["grid_lookup_ms"] = _median_ms(functools.partial(grid.lookup, np.float32([0.37, -1.21])))
        patches = np.stack([e[0][0] for e in exact[:4]])
        roi = head.region(name).roi
        blenders = {m: TextureBlender(head.texture, roi, method=m) for m in ("exact", "dst", "jacobi")}
        ref = blenders["exact"].blend_batch(patches)
        for method, tb in blenders.items():
            if method != "exact":
                r[f"poisson_{method}_mae_vs_exact"] = float(np.abs(tb.blend_batch(patches) - ref).mean())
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
          grid_cells: int = 17, with_quality: bool = True, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run both pipelines (and the quality section) -> the SPEC §7 result dictionary."""
    import torch

    options = dict(options or {}, grid_cells=grid_cells)
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("--device cuda: torch sees no CUDA device here")
    with tempfile.TemporaryDirectory(prefix="facerig-bench-") as tmp:
        if head is None:
            head = build_bench_head(Path(tmp) / "head")
            source = "paper-sized demo head, VAE preset paper, seeded random weights"
        else:
            source = str(head)
        from facerig.head import load_head

        spec = load_head(head)
        full, gl = run_pipeline(head, "full", frames, warmup=20, device=device, options=options)
        naive, _ = run_pipeline(head, "naive", naive_frames, warmup=2, device=device, options=options)
        q = quality(head, grid_cells, device, cache_dir=options.get("cache_dir", "")) if with_quality else None
    result = {**{k: full[k] for k in ("fps", "frame_ms_p50", "frame_ms_p99", "latency_ms_p50", "latency_ms_p99",
                                      "pipeline_depth", "stages")},
              "full": full, "naive": naive,
              "speedup_vs_naive": round(full["fps"] / naive["fps"], 1) if naive["fps"] else None,
              "head": {"source": source, "texture": list(spec.texture.shape[:2][::-1]),
                       "regions": {r.name: list(r.roi[2:]) for r in spec.regions}, "output": [512, 512]},
              "machine": machine_info(gl, device)}
    if q is not None:
        result["quality"] = q
    return result


def table(result: dict[str, Any]) -> str:
    """The result as a small text table (what the command prints)."""
    full, naive = result["full"], result["naive"]
    rows = [("", "full", "naive")]
    for key in ("fps", "frame_ms_p50", "frame_ms_p99", "latency_ms_p50", "latency_ms_p99", "pipeline_depth",
                "region_updates_per_frame"):
        rows.append((key, full[key], naive[key]))
    for key in full["stages"]:
        rows.append((key, full["stages"][key], naive["stages"][key]))
    width = max(len(str(r[0])) for r in rows)
    lines = [f"{str(a):<{width}}  {str(b):>10}  {str(c):>10}" for a, b, c in rows]
    m = result["machine"]
    lines.append(f"full is {result['speedup_vs_naive']}x the naive pipeline's fps | {m['cores']} cores, {m['cpu']}, "
                 f"torch threads {m['torch_threads']}, GL {m['gl_renderer']}")
    for name, q in result.get("quality", {}).items():
        g = q.get("grid", {})
        lines.append(f"{name} {q['patch'][1]}x{q['patch'][0]}: decode fp32 {q['decode_fp32_ms']} ms"
                     + (f", bf16 {q['decode_bf16_ms']} ms (MAE {q['bf16_texture_mae']:.5f})" if "decode_bf16_ms" in q
                        else "")
                     + (f", grid {g['cells']}x{g['cells']} lookup {q['grid_lookup_ms']} ms (MAE {g['texture_mae']:.5f},"
                        f" max {g['texture_mae_max']:.5f})" if g else "")
                     + f"; Poisson exact {q['poisson_exact_ms']} ms, dst {q['poisson_dst_ms']} ms, jacobi-25 "
                       f"{q['poisson_jacobi_ms']} ms (MAE vs exact {q['poisson_jacobi_mae_vs_exact']:.4f})")
    return "\n".join(lines)


def write_json(result: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
