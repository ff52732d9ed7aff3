"""Figure and timings for Poisson texture integration (facerig.compose.texblend, paper §5.2).

``python -m facerig.tools.texblend_figure --out docs/figures/poisson_seam.png`` draws, for a synthetic seam
case and (when the built-in demo head is there) the demo head's mouth, the composite around the ROI and
the gradient error map for no blending / Jacobi 25 / exact, and prints a timing table for the paper's
region sizes (eyes 360x100, mouth 470x380) in a 1024x1024 texture plus Jacobi-25's error against exact.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facerig.compose.texblend import TextureBlender, seam_gradient_error

ROWS = (("none", "no blending"), ("jacobi", "Jacobi, 25 iterations"), ("exact", "exact Poisson"))
PAPER_SIZES = (("eyes", 360, 100), ("mouth", 470, 380))  # name, w, h (paper §6)


@dataclass
class SeamCase:
    name: str
    texture: np.ndarray  # (H, W, 3) uint8
    roi: tuple[int, int, int, int]
    patch: np.ndarray  # (h, w, 3) float32: the ROI under other lighting


def synthetic_seam_case(size: int = 256, roi: tuple[int, int, int, int] = (64, 80, 128, 96)) -> SeamCase:
    """A smooth colour gradient with fine detail; the patch is its ROI under other lighting (gain, offset)."""
    yy, xx = np.mgrid[0:size, 0:size] / size
    rng = np.random.default_rng(7)
    detail = 0.04 * np.sin(2 * np.pi * 9 * xx) * np.cos(2 * np.pi * 7 * yy)
    detail = detail + 0.02 * rng.standard_normal((size, size))
    tex = np.stack([0.25 + 0.3 * xx + 0.1 * yy, 0.3 + 0.2 * yy, 0.35 + 0.1 * xx], -1) + detail[..., None]
    tex = np.round(np.clip(tex, 0, 1) * 255).astype(np.uint8)
    x, y, w, h = roi
    patch = tex[y : y + h, x : x + w] / 255.0 * np.array([1.2, 1.1, 1.05]) + np.array([0.12, 0.08, 0.03])
    return SeamCase("synthetic", tex, roi, np.clip(patch, 0, 1).astype(np.float32))


def demo_mouth_case() -> SeamCase | None:
    """The demo head's mouth ROI with a patch from a brightened, warm-tinted copy; None without the head."""
    try:
        from facerig.head import demo_head_path, load_head

        head = load_head(demo_head_path())
        roi = tuple(int(v) for v in head.region("mouth").roi)
    except Exception as exc:  # the demo head is optional here
        print(f"demo head not available ({exc}); drawing the synthetic case only")
        return None
    x, y, w, h = roi
    crop = head.texture[y : y + h, x : x + w] / 255.0
    patch = np.clip(crop * np.array([1.25, 1.1, 0.95]) + np.array([0.06, 0.03, 0.0]), 0, 1)
    return SeamCase("demo head, mouth", np.asarray(head.texture), roi, patch.astype(np.float32))


def composite(texture: np.ndarray, roi: tuple[int, int, int, int], patch: np.ndarray) -> np.ndarray:
    """The texture as floats in [0, 1] with ``patch`` pasted into ``roi``."""
    out = texture.astype(np.float64) / 255.0
    x, y, w, h = roi
    out[y : y + h, x : x + w] = patch
    return out


def gradient_error_map(comp: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per pixel |forward-difference gradient of (comp - ref)|, mean over channels -> (H, W)."""
    d = comp - ref
    gx = np.zeros_like(d)
    gy = np.zeros_like(d)
    gx[:, :-1] = np.diff(d, axis=1)
    gy[:-1] = np.diff(d, axis=0)
    return np.sqrt(gx**2 + gy**2).mean(-1)


def draw(cases: Sequence[SeamCase], out: Path, margin: int = 16) -> dict[str, dict[str, float]]:
    """Draw the figure; returns {case: {method: seam_gradient_error}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errors: dict[str, dict[str, float]] = {}
    fig, axes = plt.subplots(len(ROWS), 2 * len(cases), figsize=(4.2 * 2 * len(cases), 3.6 * len(ROWS)))
    axes = np.atleast_2d(axes)
    for c, case in enumerate(cases):
        ref = case.texture / 255.0
        x, y, w, h = case.roi
        H, W = ref.shape[:2]
        y0, y1, x0, x1 = max(0, y - margin), min(H, y + h + margin), max(0, x - margin), min(W, x + w + margin)
        maps, errors[case.name] = {}, {}
        for method, _ in ROWS:
            blended = TextureBlender(case.texture, case.roi, method).blend(case.patch)
            comp = composite(case.texture, case.roi, blended)
            errors[case.name][method] = seam_gradient_error(comp, ref, case.roi)
            maps[method] = (comp[y0:y1, x0:x1], gradient_error_map(comp, ref)[y0:y1, x0:x1])
        vmax = float(np.percentile(maps["none"][1], 99.5)) or 1.0
        for r, (method, label) in enumerate(ROWS):
            crop, emap = maps[method]
            err = errors[case.name][method]
            rect = dict(xy=(x - x0 - 0.5, y - y0 - 0.5), width=w, height=h, fill=False, lw=0.8, ls="--")
            ax = axes[r, 2 * c]
            ax.imshow(np.clip(crop, 0, 1), interpolation="nearest")
            ax.add_patch(plt.Rectangle(ec="white", **rect))
            ax.set_title(f"{case.name}: {label}\nseam gradient error {err:.4f}", fontsize=9)
            ax = axes[r, 2 * c + 1]
            im = ax.imshow(emap, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
            gain = "" if method == "none" else f" ({errors[case.name]['none'] / err:.1f}x less)"
            ax.set_title(f"|grad(composite - original)|\nseam {err:.4f}{gain}", fontsize=9)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Poisson integration of a patch under other lighting (ROI dashed); seam error = mean |gradient "
                 "difference| over pixel pairs touching the ROI's ring", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return errors


def _ms(fn, arg, repeats: int) -> float:
    fn(arg)  # warm-up
    t = time.perf_counter()
    for _ in range(repeats):
        fn(arg)
    return (time.perf_counter() - t) / repeats * 1e3


def timing_table(repeats: int = 5, batch: int = 8) -> None:
    """Print ms per blend (and per patch in a batch) and constructor times at the paper's region sizes."""
    import torch  # imported up front so that the Jacobi constructor time does not include it

    print(f"\nTiming, 1024x1024 texture, mean of {repeats} runs after a warm-up "
          f"(torch {torch.__version__}, {torch.get_num_threads()} intra-op threads)")
    print(f"| region (w x h) | method | constructor ms | ms per blend | ms per patch in blend_batch({batch}) |")
    print("|---|---|---|---|---|")
    mae_lines = []
    for name, w, h in PAPER_SIZES:
        roi = ((1024 - w) // 2, (1024 - h) // 2, w, h)
        case = synthetic_seam_case(1024, roi)
        patches = np.stack([case.patch * (1 - 0.02 * i) for i in range(batch)])
        results = {}
        for method in ("none", "jacobi", "exact", "dst"):
            t = time.perf_counter()
            b = TextureBlender(case.texture, roi, method)
            ctor = (time.perf_counter() - t) * 1e3
            per = _ms(b.blend, case.patch, repeats)
            per_batch = _ms(b.blend_batch, patches, max(1, repeats // 2)) / batch
            results[method] = b.blend(case.patch)
            print(f"| {name} {w}x{h} | {method} | {ctor:.1f} | {per:.1f} | {per_batch:.1f} |")
        diff = np.abs(results["jacobi"].astype(np.float64) - results["exact"])
        ref = case.texture / 255.0
        seams = {m: seam_gradient_error(composite(case.texture, roi, p), ref, roi) for m, p in results.items()}
        dst_err = np.abs(results["dst"] - results["exact"]).max()
        seam_cols = " | ".join(f"{seams[m]:.4f}" for m in ("none", "jacobi", "exact"))
        mae_lines.append(f"| {name} {w}x{h} | {diff.mean():.4f} | {diff.max():.4f} | {dst_err:.1e} | {seam_cols} |")
    print("\nJacobi-25 against exact (synthetic lighting case, values in [0, 1]), and seam gradient errors")
    print("| region | MAE jacobi-25 vs exact | max abs | max abs dst vs exact "
          "| seam none | seam jacobi-25 | seam exact |")
    print("|---|---|---|---|---|---|---|")
    for line in mae_lines:
        print(line)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m facerig.tools.texblend_figure", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/poisson_seam.png"))
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per method (after one warm-up)")
    ap.add_argument("--no-timing", action="store_true", help="draw the figure only")
    ap.add_argument("--torch-threads", type=int, default=0,
                    help="torch.set_num_threads for this run (0: leave torch's default)")
    args = ap.parse_args(argv)
    if args.torch_threads > 0:
        import torch

        torch.set_num_threads(args.torch_threads)
    cases = [synthetic_seam_case()]
    demo = demo_mouth_case()
    if demo is not None:
        cases.append(demo)
    errors = draw(cases, args.out)
    print(f"wrote {args.out}")
    for name, errs in errors.items():
        print(f"seam gradient error, {name}: " + ", ".join(f"{m} {e:.4f}" for m, e in errs.items()))
    if not args.no_timing:
        timing_table(args.repeats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
