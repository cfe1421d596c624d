"""Render generated heads (front + side, landmarks labelled) to PNGs for visual checks.

Usage: python -m tasks.previews.heads [OUTDIR] [--seeds 1 2 3]
Needs the anny tree (acquired into $ANATOMORPH_CACHE/sources or ./cache/sources).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from anatomorph.tasks.heads import core  # noqa: E402
from anatomorph.tasks.sources.core import acquire  # noqa: E402
from anatomorph.tasks.previews.landmarks import draw_shaded  # noqa: E402


def _panel(ax, V, F, L, view, title):
    # view "front": look along -X, screen (-Z, Y); "side": from the right (+Z), screen (X, Y)
    if view == "front":
        P, depth, ld = np.stack([-V[:, 2], V[:, 1]], 1), V[:, 0], np.array([1.0, 0.3, 0.2])
        lp = {k: (-p[2], p[1]) for k, p in L.items()}
    else:
        P, depth, ld = np.stack([V[:, 0], V[:, 1]], 1), V[:, 2], np.array([0.2, 0.3, 1.0])
        lp = {k: (p[0], p[1]) for k, p in L.items()}
    draw_shaded(ax, V, F, P, depth, ld)
    for k, (x, y) in lp.items():
        ax.plot(x, y, "o", ms=4, color="cyan", mec="k", mew=0.5)
        ax.annotate(k, (x, y), fontsize=6, color="yellow", xytext=(3, 2), textcoords="offset points",
                    bbox=dict(fc="black", alpha=0.5, pad=0.5, lw=0))
    ax.set_xlim(P[:, 0].min() - 0.01, P[:, 0].max() + 0.01)
    ax.set_ylim(P[:, 1].min() - 0.01, P[:, 1].max() + 0.01)
    ax.set_aspect("equal")
    ax.set_facecolor("0.2")
    ax.set_title(title, fontsize=8)


def render(head: core.Head, path: Path, title: str) -> None:
    T = head.T_canonical_to_target
    A, t = T[:3, :3], T[:3, 3]
    V = head.canonical()
    L = {k: np.linalg.solve(A, p - t) for k, p in head.landmarks.items()}
    fig, axs = plt.subplots(1, 2, figsize=(14, 8))
    _panel(axs[0], V, head.F, L, "front", f"{title} - front (subject's left on the right)")
    _panel(axs[1], V, head.F, L, "side", f"{title} - right side (forward = +X)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?", default="/tmp/heads_png")
    ap.add_argument("--seeds", nargs="*", type=int, default=[1, 2, 3])
    a = ap.parse_args(argv)
    root = Path(os.environ.get("ANATOMORPH_CACHE", "cache")) / "sources"
    data = core.load_head_data(acquire("anny", root))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = [("neutral", core.NEUTRAL_SPEC), ("demo", core.DEMO_SPEC)]
    specs += [(f"random{s}", core.random_spec(s, modifiers=data.modifiers)) for s in a.seeds]
    for name, spec in specs:
        render(core.make_head(data, spec), out / f"{name}.png", name)
        print(out / f"{name}.png")


if __name__ == "__main__":
    main()
