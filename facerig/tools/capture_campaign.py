"""The live capture campaign (issue 12): speed of the capture source beside the render loop, and the
agreement of the live tracks with ``facerig encode``'s offline one.

    python -m facerig.tools.capture_campaign --out DIR [--seconds 20] [--clip FILE] [--head HEAD]
        [--modes off,landmarks,encoder,encoder-full]
        [--quality-head HEAD --quality-dataset DATASET --quality-clip FILE --quality-from N --quality-warmup 20]

Speed: three ``facerig serve`` runs one after the other on the same machine (``--head``, default the demo
head at its default region sizes: texture 512, eyes 320x102, mouth 247x199): the capture off, then
``--capture CLIP --capture-loop`` in ``landmarks`` and in ``encoder`` mode.  CLIP (default: the demo head
rendered at 512x512, 30 fps, turning and opening its mouth) plays at its own rate; each of its frames is
stamped with its presentation time, as a camera stamps its frames, so the latency is the camera frame to
the rendered frame: a ZeroMQ subscriber's receive time of the first frame whose ``control_seq`` names a
capture frame minus that frame's stamp (``control_t``).  The render rate is the subscriber's received
frames per second.  The capture rate, drops and per-stage times come from ``/facerig/status``.  The load
average before and after each run goes in the report (the machine is shared), and over the measured
seconds (from /proc): the share of all CPUs busy and stolen by the hypervisor, and how many cores the
server and its capture process used (and the server alone: the render loop, its GL and receive
threads), so that a slow run can be told from a busy machine.

Quality (with ``--quality-*``): a head trained on the first part of a clip (its dataset's train split),
driven with the rest (frames from ``--quality-from``) through the live pipeline in both modes, in this
process (the same :class:`facerig.capture.live.LivePipeline` the capture process runs, frame by frame in
order, so every frame is processed; the tracker warmed up on the ``--quality-warmup`` frames before, as
in a running show) and compared per latent axis with ``facerig encode``'s offline track
of the same frames (Pearson correlation, on the axes whose offline track moves: standard deviation above
0.2).  Landmarks mode uses an ARKit mapping fitted like ``facerig map --frames train`` (on the dataset's
train split only, so that the measured frames are new to it as well; the head's own
``arkit_mapping.json`` is not read) and the calibration of the dataset's performer on those frames.

Writes DIR/capture_campaign.json and DIR/capture_campaign.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from facerig.tools.serving import child_pids

log = logging.getLogger(__name__)

WARMUP_S = 10.0  # after the server answers: grids, the capture process, FaceMesh and torch warming up


def _free_port() -> int:
    from facerig.runtime.netutil import free_port

    return free_port()


def _system_ticks() -> tuple[int, int, int] | None:
    """(all, idle + iowait, steal) clock ticks of every CPU since boot, from /proc/stat (None off Linux)."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return sum(fields[:8]), fields[3] + fields[4], fields[7] if len(fields) > 7 else 0


def _tree_cpu_s(pid: int, children: bool = True) -> float | None:
    """CPU seconds (user + system) of process ``pid`` and (``children``) its live descendants, from /proc;
    None where ``pid`` cannot be read (gone, or not Linux).  A descendant that ends while it is read is
    left out."""
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            stat = Path(f"/proc/{p}/stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()
            total += (int(fields[11]) + int(fields[12])) / hz
            if children:
                todo += child_pids(p)
        except (OSError, ValueError):
            if p == pid:
                return None
    return total


def _cpu_use(t0: tuple[int, int, int] | None, t1: tuple[int, int, int] | None, serve0: float | None,
             serve1: float | None, seconds: float, render0: float | None = None,
             render1: float | None = None) -> dict[str, Any]:
    """What the machine's CPUs did over a run: busy and stolen (by the hypervisor) shares of all of them, and
    how many cores the server with its capture process, and the server alone (the render loop), used."""
    out: dict[str, Any] = {}
    if t0 and t1 and t1[0] > t0[0]:
        span = t1[0] - t0[0]
        out["cpu_busy_pct"] = round(100.0 * (span - (t1[1] - t0[1]) - (t1[2] - t0[2])) / span, 1)
        out["cpu_steal_pct"] = round(100.0 * (t1[2] - t0[2]) / span, 1)
    for key, a, b in (("serve_cores", serve0, serve1), ("render_cores", render0, render1)):
        if a is not None and b is not None and seconds > 0:
            out[key] = round((b - a) / seconds, 2)
    return out


def speed_run(head: Path | None, clip: Path | None, mode: str | None, seconds: float) -> dict[str, Any]:
    """One ``facerig serve`` run; the capture off when ``mode`` is None."""
    import subprocess

    import zmq

    from facerig.tools.send import send
    from facerig.tools.serving import stop_server
    from facerig.wire import stream

    osc, pub = _free_port(), f"tcp://127.0.0.1:{_free_port()}"
    cmd = [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc}", "--zmq-out", pub, "--zmq-in",
           "none", "--zmq-pull", "none", "--web", "none", "--vmc", "none", "--midi", "none", "--show", "none"]
    if head is not None:
        cmd += ["--head", str(head)]
    if mode is not None:
        base, _, encoder = mode.partition("-")  # "encoder-full": encoder mode with the full encoders
        cmd += ["--capture", str(clip), "--capture-loop", "--capture-mode", base]
        if encoder:
            import tempfile

            cfg = Path(tempfile.mkdtemp(prefix="facerig-campaign-")) / "serve.toml"
            cfg.write_text(f'[capture]\nencoder = "{encoder}"\n')
            cmd += ["--config", str(cfg)]
    load_before = os.getloadavg()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, stream.FRAME)
    sub.setsockopt(zmq.RCVHWM, 4)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(pub)

    def status() -> dict[str, Any] | None:
        try:
            reply = send("/facerig/status", [], to=f"127.0.0.1:{osc}", timeout=2.0)
        except Exception:  # noqa: BLE001 - not up yet
            return None
        return json.loads(reply[1][0]) if reply else None

    try:
        deadline = time.monotonic() + 120
        while status() is None:
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError(f"facerig serve did not start: {proc.stderr.read() if proc.poll() is not None else ''}")
            time.sleep(0.5)
        time.sleep(WARMUP_S)
        while sub.poll(0):
            sub.recv_multipart()
        received, latency = [], []
        last_seq = None
        ticks0, serve0, t0 = _system_ticks(), _tree_cpu_s(proc.pid), time.monotonic()
        render0 = _tree_cpu_s(proc.pid, children=False)
        end = t0 + seconds
        while time.monotonic() < end:
            if not sub.poll(100):
                continue
            header = stream.decode(sub.recv_multipart()).header
            now = time.time()
            received.append(now)
            cs = header.get("control_seq")
            if mode is not None and cs != last_seq and header.get("control_t"):
                if last_seq is not None:
                    latency.append((now - float(header["control_t"])) * 1e3)
                last_seq = cs
        cpu = _cpu_use(ticks0, _system_ticks(), serve0, _tree_cpu_s(proc.pid), time.monotonic() - t0, render0,
                       _tree_cpu_s(proc.pid, children=False))
        st = status() or {}
    finally:
        sub.close(0)
        stop_server(proc)
    fps = (len(received) - 1) / max(received[-1] - received[0], 1e-9) if len(received) > 1 else 0.0
    out: dict[str, Any] = {"mode": mode or "off", "render_fps": round(fps, 2), "frames": len(received),
                           "late_frames": st.get("late_frames"), "load_before": [round(x, 2) for x in load_before],
                           "load_after": [round(x, 2) for x in os.getloadavg()], **cpu}
    cap = st.get("sources", {}).get("capture")
    if cap:
        out.update({
            "capture_hz": cap.get("rate_hz"), "processed_hz": cap.get("processed_hz"),
            "source_frames": cap.get("frames"), "source_dropped": cap.get("dropped"),
            "results_dropped": cap.get("results_dropped"), "no_face": cap.get("no_face", 0),
            "stages_ms_p50": cap.get("stages_ms_p50"), "encoders": cap.get("encoders"), "capture_to_event_ms_p50": cap.get("capture_to_event_ms_p50"),
            "latency_ms_p50": round(float(np.percentile(latency, 50)), 1) if latency else None,
            "latency_ms_p90": round(float(np.percentile(latency, 90)), 1) if latency else None,
            "latency_samples": len(latency),
        })
    return out


def quality(head: Path, dataset: Path, clip: Path, start: int, warmup: int = 20) -> dict[str, Any]:
    """Live tracks (both modes) of ``clip``'s frames from ``start`` against ``facerig encode``'s offline one.

    The live tracker first sees the ``warmup`` frames before ``start`` (not compared), as it would have in
    a running show: the offline track is warm from the clip's first frame, and a tracker's first frames
    from a cold start are a start-up transient, not the live path's steady error."""
    import tempfile

    from facerig.capture.live import LivePipeline
    from facerig.capture.video import frames
    from facerig.control.calibration import load_calibration
    from facerig.head import load_head
    from facerig.models.arkit_fit import fit_head_mapping
    from facerig.models.encode import encode_video
    from facerig.registry import Registry, load_region_models

    with tempfile.TemporaryDirectory() as tmp:
        off_path = Path(tmp) / "offline.jsonl"
        encode_video(head, clip, off_path)
        rows = [json.loads(line) for line in off_path.read_text().splitlines()]
        # The mapping of the landmarks mode fitted on the dataset's train split only (facerig map --frames
        # train), in memory: the head's own arkit_mapping.json may have seen the frames measured here.
        fitted = fit_head_mapping(dataset, head, write=False, frames="train")
        cal_path = Path(tmp) / "cal.json"
        cal_path.write_text(json.dumps(fitted.fit["calibration"]))
        cal = load_calibration(cal_path)  # the dataset performer's, from its train frames
    regions = [k for k in rows[0] if k not in ("t", "tracked")]
    first = max(0, start - warmup)
    images = list(frames(clip))[first:]
    skip = start - first
    dims = {n: m.latent_dim for n, m in load_region_models(load_head(head), Registry()).items()}
    mapping = fitted
    if set(mapping.regions) - set(dims):
        raise RuntimeError(f"{head}: the fitted mapping names regions the head does not have")
    out: dict[str, Any] = {"head": str(head), "clip": str(clip), "frames": f"{start}..{first + len(images) - 1}",
                           "warmup_frames": skip}
    for variant, options in quality_variants(head).items():
        mode = options.mode
        pipe = LivePipeline(head, options)
        live: dict[str, list[list[float]]] = {r: [] for r in regions}
        ok = []
        for i, rgb in enumerate(images):
            res = pipe.process(rgb, first + i)
            if i < skip:
                continue
            ok.append(res.face)
            if mode == "encoder":
                z = res.latents if res.face else None
            else:
                z = ({r: v.tolist() for r, v in mapping.to_latents(cal.coefficients(res.features)).items()}
                     if res.face else None)
            for r in regions:
                live[r].append(z[r] if z else [np.nan] * len(rows[0][r]))
        pipe.close()
        per_axis = {}
        for r in regions:
            compared = rows[start:first + len(images)]
            a = np.array([row[r] for row in compared], np.float64)
            b = np.array(live[r], np.float64)
            keep = np.isfinite(b).all(1) & np.array([row.get("tracked", True) for row in compared])
            corr = []
            for k in range(a.shape[1]):
                if a[keep, k].std() > 0.2:
                    corr.append((k, round(float(np.corrcoef(a[keep, k], b[keep, k])[0, 1]), 3),
                                 round(float(a[keep, k].std()), 2)))
            per_axis[r] = corr
        out[variant] = {"faces": int(sum(ok)), "correlation": per_axis, "encoders": pipe.encoders}
    return out


def quality_variants(head: Path) -> dict[str, Any]:
    """The live paths the quality run compares: the lean tracker with the distilled encoders (where the
    head has them) and with the full ones, the offline tracker's settings with the full encoders (what
    the lean tracker alone costs), and the landmarks mode."""
    from facerig.capture.live import LiveOptions
    from facerig.capture.live_encoder import LIVE_DIR

    out = {}
    if (Path(head) / LIVE_DIR).is_dir():
        out["encoder"] = LiveOptions(mode="encoder", encoder="auto")
    out["encoder-full"] = LiveOptions(mode="encoder", encoder="full")
    out["encoder-full-offline-tracker"] = LiveOptions(mode="encoder", encoder="full", intensity_every=1, iterations=10,
                                                      samples=4000, intensity_size=0)
    out["landmarks"] = LiveOptions(mode="landmarks")
    return out


def _markdown(report: dict[str, Any]) -> str:
    lines = ["# Live capture campaign", "", f"machine: {report['machine']}", "",
             "| run | render fps | late frames | capture Hz | latency p50 / p90 ms | stages p50 ms | source drops | "
             "load before / after | CPU busy / stolen % | cores: serve (render) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["speed"]:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in (r.get("stages_ms_p50") or {}).items())
        lines.append(f"| {r['mode']} | {r['render_fps']} | {r.get('late_frames', '-')} | {r.get('capture_hz', '-')} | "
                     f"{r.get('latency_ms_p50', '-')} / {r.get('latency_ms_p90', '-')} | {stages or '-'} | "
                     f"{r.get('source_dropped', '-')} | {r['load_before'][0]} / {r['load_after'][0]} | "
                     f"{r.get('cpu_busy_pct', '-')} / {r.get('cpu_steal_pct', '-')} | {r.get('serve_cores', '-')} "
                     f"({r.get('render_cores', '-')}) |")
    q = report.get("quality")
    if q:
        lines += ["", f"quality: {q['head']} driven by {q['clip']} frames {q['frames']} (the live tracker warmed "
                      f"up on the {q.get('warmup_frames', 0)} frames before)", ""]
        for variant, res in q.items():
            if not isinstance(res, dict) or "correlation" not in res:
                continue
            for region, axes in res["correlation"].items():
                enc = res.get("encoders", {}).get(region)
                lines.append(f"- {variant} {region}{f' ({enc} encoder)' if enc else ''}: "
                             + ", ".join(f"axis {k} r={c} (std {s})" for k, c, s in axes))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m facerig.tools.capture_campaign", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--seconds", type=float, default=20.0, help="measured seconds per run (default 20)")
    parser.add_argument("--clip", type=Path, help="capture clip (default: the demo head rendered at 512x512)")
    parser.add_argument("--head", type=Path, help="head to serve (default the demo head)")
    parser.add_argument("--modes", default="off,landmarks,encoder",
                        help="runs, comma-separated: off, landmarks, encoder (distilled encoders where the head has "
                             "them), encoder-full (the region models' own encoders)")
    parser.add_argument("--quality-head", type=Path)
    parser.add_argument("--quality-dataset", type=Path)
    parser.add_argument("--quality-clip", type=Path)
    parser.add_argument("--quality-from", type=int, default=0, help="first frame of the clip the head did not see")
    parser.add_argument("--quality-warmup", type=int, default=20,
                        help="frames before --quality-from the live tracker sees first, not compared (default 20)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="capture_campaign: %(message)s")
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args.out.mkdir(parents=True, exist_ok=True)
    clip = args.clip
    if clip is None:
        import subprocess

        clip = args.out / "demo512.mp4"
        if not clip.exists():  # the demo clip's own command (tools sit beside demo, not above it)
            subprocess.run([sys.executable, "-m", "facerig.demo.clip", str(clip), "--frames", "90", "--size", "512",
                            "--fps", "30"], check=True)
    import platform

    report: dict[str, Any] = {"machine": f"{os.cpu_count()} cores, {platform.processor() or platform.machine()}",
                              "clip": str(clip), "seconds": args.seconds, "speed": []}
    for mode in args.modes.split(","):
        if not mode:
            continue
        log.info("run: capture %s", mode)
        r = speed_run(args.head, clip, None if mode == "off" else mode, args.seconds)
        log.info("%s", r)
        report["speed"].append(r)
    if args.quality_head and args.quality_clip:
        log.info("quality: %s", args.quality_clip)
        report["quality"] = quality(args.quality_head, args.quality_dataset, args.quality_clip, args.quality_from,
                                    args.quality_warmup)
    (args.out / "capture_campaign.json").write_text(json.dumps(report, indent=1) + "\n")
    (args.out / "capture_campaign.md").write_text(_markdown(report))
    print(_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
