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


def plane_section(V, F, z: float = 0.0):
    """(s, 2, 2) float64: the (x, y) segments where the triangles cross the plane Z = z."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    d = V[:, 2] - z
    D = d[F]
    T = F[(D.min(1) < 0) & (D.max(1) > 0)]
    segs = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        pa, pb = T[:, a], T[:, b]
        cross = (d[pa] < 0) != (d[pb] < 0)
        t = np.where(cross, d[pa] / np.where(cross, d[pa] - d[pb], 1.0), 0.0)
        segs.append((V[pa] + t[:, None] * (V[pb] - V[pa]))[:, :2])
        segs.append(cross)
    P = np.stack(segs[0::2], 1)
    C = np.stack(segs[1::2], 1)
    out = [P[i][C[i]][:2] for i in range(len(T)) if C[i].sum() >= 2]
    return np.array(out).reshape(-1, 2, 2)


def render_section(ax, items, *, z: float = 1e-6):
    """Mid-sagittal section: ``items`` is a list of ``(V, F, colour, label)``. The plane sits
    1 micron off Z = 0 because symmetric meshes have their seam vertices exactly on it."""
    from matplotlib.collections import LineCollection

    allp = []
    for V, F, col, lab in items:
        S = plane_section(V, F, z)
        if len(S):
            ax.add_collection(LineCollection(S, colors=col, linewidths=1.2, label=lab))
            allp.append(S.reshape(-1, 2))
    P = np.concatenate(allp)
    ax.set_xlim(P[:, 0].min() - 0.005, P[:, 0].max() + 0.005)
    ax.set_ylim(P[:, 1].min() - 0.005, P[:, 1].max() + 0.005)
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=7)
    ax.grid(True, lw=0.3)


def render_bones(path, skin, cranium, jaw, *, extra=(), title="", section=None):
    """Write a PNG: front and side cut-away views, plus a mid-sagittal section panel when
    ``section`` (a list of ``(V, F, colour, label)``) is given. ``skin``/``cranium``/``jaw``
    are ``(V, F)``; ``extra`` is a list of ``(V, F, rgb)`` (eyes, teeth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = 3 if section else 2
    fig, axes = plt.subplots(1, n, figsize=(6 * n, 7), dpi=110)
    if section:
        render_section(axes[2], section)
        axes[2].set_title(f"{title} mid-sagittal section (Z = 0)")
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
