"""``python -m facerig.tools.take_campaign``: SIGKILL while a take records, at random moments (issue 15
part 4).

    python -m facerig.tools.take_campaign --out DIR [--kills 100] [--head DIR] [--seed 0] [--json FILE]

Each kill: ``facerig serve --show DIR/show`` starts (the demo head unless ``--head``), a sender moves
the latents every 5 ms, ``/facerig/record/start kill-N`` starts a take, and after a random 0.1-3 s (a
fresh draw each time, from ``--seed``) the server is killed with SIGKILL in the middle of whatever it
was doing.  Just before the kill the take's ``written`` count is read from ``/facerig/status``.  Then the
take file is read back with :func:`facerig.wire.track.read_track`, as ``facerig render`` and a show's
clip would read it.  Per kill: whether it read back, its frames, the ``written`` count seen before the
kill, and whether the file ends with a whole line.  The claim checked: every take reads back, and none
has fewer frames than the server had reported written (a frame reported is a frame kept); a last line
cut short would be the one frame a take may lose.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any


def one_kill(show: Path, head: Path | None, name: str, wait_s: float) -> dict[str, Any]:
    from facerig.tools.send import send
    from facerig.tools.serving import free_port, latent_sender, wait_until_up
    from facerig.tools.serving import status as server_status
    from facerig.wire.track import read_track

    osc, pull = free_port(), f"tcp://127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "facerig", "serve", "--osc", f"127.0.0.1:{osc}", "--zmq-out", "none", "--zmq-in",
           "none", "--zmq-pull", pull, "--web", "none", "--vmc", "none", "--midi", "none", "--show", str(show),
           "--size", "128x128"]
    if head is not None:
        cmd += ["--head", str(head)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = threading.Event()
    sender = threading.Thread(target=latent_sender, args=(pull, stop, 0.005, 2.0), daemon=True)
    to = f"127.0.0.1:{osc}"

    def status() -> dict[str, Any] | None:
        return server_status(osc, timeout=1.0)

    written = None
    try:
        wait_until_up(proc, osc)
        sender.start()
        send("/facerig/record/start", [name], to=to, timeout=1.0)
        end = time.monotonic() + wait_s
        while time.monotonic() < end:
            st = status() or {}
            rec = (st.get("show") or {}).get("recording") or {}
            if rec.get("take") == name:
                written = int(rec.get("written", 0))
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        stop.set()
        if sender.is_alive():
            sender.join(5)
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    path = show / "takes" / f"{name}.jsonl"
    out: dict[str, Any] = {"take": name, "wait_s": round(wait_s, 3), "written_before_kill": written,
                           "exists": path.exists()}
    if not path.exists():
        out.update(read_back=False, error="no take file")
        return out
    text = path.read_bytes()
    out["whole_last_line"] = text.endswith(b"\n")
    try:
        track = read_track(path)
        out.update(read_back=True, frames=len(track))
    except Exception as exc:  # noqa: BLE001 - the campaign reports what a reader would hit
        out.update(read_back=False, error=f"{type(exc).__name__}: {exc}")
    return out


def campaign(out: Path, kills: int, head: Path | None, seed: int) -> dict[str, Any]:
    rng = random.Random(seed)
    show = out / "show"
    show.mkdir(parents=True, exist_ok=True)
    runs = []
    for k in range(kills):
        r = one_kill(show, head, f"kill-{k:03d}", rng.uniform(0.1, 3.0))
        runs.append(r)
        print(json.dumps(r), flush=True)
    ok = [r for r in runs if r.get("read_back")]
    kept = [r for r in ok if r["written_before_kill"] is None or r["frames"] >= r["written_before_kill"]]
    return {"kills": kills, "seed": seed, "read_back": len(ok), "kept_every_reported_frame": len(kept),
            "cut_last_line": sum(1 for r in runs if r.get("exists") and not r.get("whole_last_line")),
            "frames_total": sum(r.get("frames", 0) for r in ok),
            "failures": [r for r in runs if not r.get("read_back") or r not in kept], "runs": runs}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.tools.take_campaign", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="a folder for the show and its takes")
    p.add_argument("--kills", type=int, default=100)
    p.add_argument("--head", type=Path)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    r = campaign(args.out, max(1, args.kills), args.head, args.seed)
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    print(f"{r['kills']} kills: {r['read_back']} takes read back, {r['kept_every_reported_frame']} kept every frame "
          f"reported written before the kill, {r['cut_last_line']} ended in a cut line; {r['frames_total']} frames "
          f"in all; failures: {len(r['failures'])}")
    return 0 if not r["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
