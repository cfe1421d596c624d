"""Preview PNGs (matplotlib Agg): skull and jaw inside a cut-away skin, front and side.

Orthographic painter's-algorithm renders with Lambert shading; no file I/O besides the
PNG written by :func:`render_bones`.
"""

from __future__ import annotations

import numpy as np

_VIEWS = {
    # name: (right axis, up axis, depth axis towards the viewer)
    "front": (np.array([0.0, 0.0, -1.0]), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])),
    "side": (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])),
}


def _draw(ax, parts, view):
    from matplotlib.collections import PolyCollection

    r, u, d = _VIEWS[view]
    light = 0.6 * d + 0.5 * u + 0.3 * r
    light /= np.linalg.norm(light)
    polys, cols, depth = [], [], []
    for V, F, rgb, alpha in parts:
        if len(F) == 0:
            continue
        T = V[F]
        n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        facing = n @ d > 0
        T, n = T[facing], n[facing]
        shade = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
        c = np.concatenate([np.asarray(rgb)[None] * shade[:, None],
                            np.full((len(T), 1), alpha)], 1)
        polys.append(np.stack([T @ r, T @ u], -1))
        cols.append(np.clip(c, 0, 1))
        depth.append((T @ d).mean(1))
    P, C, Dp = np.concatenate(polys), np.concatenate(cols), np.concatenate(depth)
    o = np.argsort(Dp, kind="stable")
    ax.add_collection(PolyCollection(P[o], facecolors=C[o], edgecolors="none"))
    allp = P.reshape(-1, 2)
    ax.set_xlim(allp[:, 0].min() - 0.005, allp[:, 0].max() + 0.005)
    ax.set_ylim(allp[:, 1].min() - 0.005, allp[:, 1].max() + 0.005)
    ax.set_aspect("equal")
    ax.axis("off")


def cut_skin(V, F, view):
    """Skin faces kept for the cut-away: the half farther from the viewer."""
    _, _, d = _VIEWS[view]
    c = V[F].mean(1)
    if view == "side":
        return F[c @ d < 0]  # right half removed (we look from +Z)
    return F[c[:, 0] < c[:, 0].min() + 0.45 * (c[:, 0].max() - c[:, 0].min())]


def render_bones(path, skin, cranium, jaw, *, extra=(), title=""):
    """Write a 2-panel PNG (front, side). ``skin``/``cranium``/``jaw`` are ``(V, F)``;
    ``extra`` is a list of ``(V, F, rgb)`` (eyes, teeth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 7), dpi=110)
    for ax, view in zip(axes, ("front", "side")):
        sV, sF = skin
        parts = [(sV, cut_skin(sV, sF, view), (0.95, 0.78, 0.68), 0.35),
                 (cranium[0], cranium[1], (0.93, 0.91, 0.82), 1.0),
                 (jaw[0], jaw[1], (0.80, 0.85, 0.95), 1.0)]
        parts += [(V, F, rgb, 1.0) for V, F, rgb in extra]
        _draw(ax, parts, view)
        ax.set_title(f"{title} {view}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
