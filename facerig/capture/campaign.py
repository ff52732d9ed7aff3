"""The capture campaign: ``facerig prepare`` on every clip of a folder, one dataset per clip, and a table.

    python -m facerig.capture.campaign ../shared/data/video --out /tmp/campaign [--texture-size 256]

Each clip is one performer, so each gets its own dataset.  Prints per clip the share of frames tracked,
the landmark RMSE and the crop drift, writes ``OUT/campaign.json``, and exits 1 when a clip tracks fewer
than ``--min-tracked`` of its frames.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from facerig.capture.prepare import PrepareOptions, PrepareRun


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m facerig.capture.campaign", description=__doc__.splitlines()[0])
    p.add_argument("folder", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--texture-size", type=int, default=256)
    p.add_argument("--min-tracked", type=float, default=0.95)
    args = p.parse_args(argv)
    clips = sorted(args.folder.glob("*.mp4"))
    if not clips:
        print(f"no .mp4 clips in {args.folder}", file=sys.stderr)
        return 1
    rows = []
    for clip in clips:
        options = PrepareOptions(texture_size=args.texture_size)
        report = PrepareRun([clip], args.out / clip.stem, options=options, progress=False).run()
        share = report["frames_tracked"] / max(report["frames_total"], 1)
        rows.append({"clip": clip.name, "frames": report["frames_total"], "tracked": report["frames_tracked"],
                     "tracked_share": round(share, 4), "landmark_rmse_px": report["landmark_rmse_px"],
                     "drift_p95_texels": report["crop_drift_texels"]["p95"], "seconds": report["seconds"]})
        r = rows[-1]
        print(f"{r['clip']:<24} {r['tracked']:>5}/{r['frames']:<5} {share:7.1%}  rmse {r['landmark_rmse_px']:6.2f} px  "
              f"drift p95 {r['drift_p95_texels']:5.2f} texels  {r['seconds']:6.1f} s", flush=True)
    (args.out / "campaign.json").write_text(json.dumps(rows, indent=1) + "\n")
    return 0 if all(r["tracked_share"] >= args.min_tracked for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
