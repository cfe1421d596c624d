"""Preview image of a head with its landmarks (front + side), for reports and visual checks.

:func:`render_landmarks` draws the mesh flat-shaded in two orthographic views of the
canonical frame (front: looking along -X, the subject's left on the right of the image;
side: from the subject's right, +X to the right) with the landmarks labelled, and writes
a PNG. ``flows`` publishes it as ``OUT/<name>/landmarks.png``.

Usage (any mesh already in the canonical frame)::

    from anatomorph.tasks.previews.landmarks import render_landmarks
    render_landmarks(V, F, {name: xyz}, "/tmp/x.png", truth={name: xyz})
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["render_landmarks", "render_landmarks_png", "draw_shaded"]


def draw_shaded(ax, V, F, P, depth, ld) -> None:
    """The triangles F flat-shaded by the light direction ``ld`` (copper), drawn back to
    front by ``depth`` at their 2-D positions ``P`` (painter's algorithm)."""
    from matplotlib.collections import PolyCollection
    import matplotlib.pyplot as plt

    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    shade = np.clip(n @ (ld / np.linalg.norm(ld)), 0.05, 1.0)
    order = np.argsort(depth[F].mean(1), kind="stable")
    cols = plt.cm.copper(0.35 + 0.6 * shade[order])
    ax.add_collection(PolyCollection(P[F[order]], facecolors=cols, edgecolors="none"))


def _panel(ax, V, F, L, view, title, truth=None, box=None, labels=True):
    if view == "front":
        P, depth, ld = np.stack([-V[:, 2], V[:, 1]], 1), V[:, 0], np.array([1.0, 0.3, 0.2])
        proj = lambda p: (-p[2], p[1])  # noqa: E731
    else:
        P, depth, ld = np.stack([V[:, 0], V[:, 1]], 1), V[:, 2], np.array([0.2, 0.3, 1.0])
        proj = lambda p: (p[0], p[1])  # noqa: E731
    Fd = F
    if box is not None:  # crop: faces with a corner inside the (2-D) box
        (x0, x1), (y0, y1) = box
        c = P[F]
        m = ((c[..., 0] > x0) & (c[..., 0] < x1) & (c[..., 1] > y0) & (c[..., 1] < y1)).any(1)
        Fd = F[m]
    draw_shaded(ax, V, Fd, P, depth, ld)
    if truth:
        for k, p in truth.items():
            x, y = proj(np.asarray(p))
            ax.plot(x, y, "x", ms=5, color="lime", mew=1.2)
    for k, p in L.items():
        x, y = proj(np.asarray(p))
        ax.plot(x, y, "o", ms=4, color="cyan", mec="k", mew=0.5)
        if labels:
            ax.annotate(k, (x, y), fontsize=6, color="yellow", xytext=(3, 2),
                        textcoords="offset points",
                        bbox=dict(fc="black", alpha=0.5, pad=0.5, lw=0))
    if box is None:
        pad = 0.02 * np.ptp(P, axis=0).max()
        ax.set_xlim(P[:, 0].min() - pad, P[:, 0].max() + pad)
        ax.set_ylim(P[:, 1].min() - pad, P[:, 1].max() + pad)
    else:
        ax.set_xlim(*box[0])
        ax.set_ylim(*box[1])
    ax.set_aspect("equal")
    ax.set_facecolor("0.2")
    ax.set_title(title, fontsize=8)


def render_landmarks_png(V, F, landmarks, *, title="", truth=None, zoom=False, dpi=100) -> bytes:
    """The PNG bytes of :func:`render_landmarks` (for ``ctx.store.put_bytes``)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    L = {k: np.asarray(p, dtype=np.float64) for k, p in landmarks.items()}
    T = None if truth is None else {k: np.asarray(p, dtype=np.float64) for k, p in truth.items()}
    ncol = 3 if zoom else 2
    fig, axs = plt.subplots(1, ncol, figsize=(6 * ncol, 7))
    _panel(axs[0], V, F, L, "front", f"{title} front (subject's left on the right)", T)
    _panel(axs[1], V, F, L, "side", f"{title} right side (+X forward)", T)
    if zoom and "nose_tip" in L:  # the face between the eyes and the mouth, front view
        tip = L["nose_tip"]
        box = ((-0.06, 0.06), (tip[1] - 0.06, tip[1] + 0.05))
        _panel(axs[2], V, F, L, "front", f"{title} face (zoom; x = truth)", T, box=box,
               labels=False)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def render_landmarks(V, F, landmarks, path, *, title="", truth=None, zoom=False, dpi=100) -> Path:
    """Render a head with its landmarks to a PNG (front + side views).

    Parameters
    ----------
    V : (n, 3) float64
        Vertices in the **canonical frame** (+X forward, +Y up, +Z the subject's right).
        A mesh in another frame works too but the views are then not front/side.
    F : (m, 3) int64
    landmarks : dict str -> (3,) array-like
        Drawn as labelled cyan dots.
    path : path-like
        Output PNG.
    title : str
    truth : dict str -> (3,), optional
        Ground truth, drawn as green crosses.
    zoom : bool
        Add a third panel: the face (eyes to mouth) enlarged.

    Returns
    -------
    Path of the written PNG.
    """
    p = Path(path)
    p.write_bytes(render_landmarks_png(V, F, landmarks, title=title, truth=truth, zoom=zoom,
                                       dpi=dpi))
    return p
