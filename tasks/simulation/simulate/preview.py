"""Preview PNGs of simulated skins (matplotlib Agg, painter's algorithm): front and side
of one result, and the sheet of all presets (like the paper's Fig. 1). Colour: the skin
displacement magnitude (mm) over grey shading."""

from __future__ import annotations

import io

import numpy as np


def _draw(ax, V, F, disp_mm, view, vmax, cmap):
    from matplotlib.collections import PolyCollection

    T = V[F]
    n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    if view == "front":  # viewer on +X looking back; subject's right (+Z) on the viewer's left
        P2 = np.stack([-T[..., 2], T[..., 1]], -1); depth = T[..., 0].mean(1); vdir = np.array([1.0, 0, 0])
    else:                # left side: viewer on -Z
        P2 = np.stack([T[..., 0], T[..., 1]], -1); depth = -T[..., 2].mean(1); vdir = np.array([0, 0, -1.0])
    facing = n @ vdir > 0
    shade = 0.35 + 0.65 * np.clip(n @ (0.8 * vdir + 0.45 * np.array([0, 1.0, 0])), 0, None) / 0.92
    d = disp_mm[F].mean(1) / max(vmax, 1e-9)
    C = np.array(cmap(np.clip(d, 0, 1)))
    base = np.array([0.85, 0.78, 0.72, 1.0])
    mix = np.clip(d, 0, 1)[:, None] ** 0.7
    C = base * (1 - mix) + C * mix
    C[:, :3] *= np.clip(shade, 0, 1)[:, None]
    sel = np.flatnonzero(facing)
    order = sel[np.argsort(depth[sel], kind="stable")]
    ax.add_collection(PolyCollection(P2[order] * 1000, facecolors=C[order], edgecolors=C[order],
                                     linewidths=0.25))
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xticks([]); ax.set_yticks([])


def _png(fig, dpi):
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def preview_png(V, F, V0, *, title="", dpi=90, vmax_mm=None) -> bytes:
    """Front and left-side views of the deformed skin ``V`` (rest ``V0``) as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    disp = np.linalg.norm(V - V0, axis=1) * 1000
    vmax = vmax_mm or max(float(np.percentile(disp, 99.5)), 1e-3)
    cmap = plt.get_cmap("inferno")
    fig, axes = plt.subplots(1, 2, figsize=(10, 6))
    for ax, view in zip(axes, ("front", "side")):
        _draw(ax, V, F, disp, view, vmax, cmap)
        ax.set_title(view)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes, shrink=0.6, label="skin displacement (mm)")
    fig.suptitle(title)
    return _png(fig, dpi)


def sheet_png(results, F, V0, *, title="", dpi=80) -> bytes:
    """All presets side by side: ``results`` is a list of ``(name, V)``; front view above,
    side view below; one shared colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    disps = [np.linalg.norm(V - V0, axis=1) * 1000 for _, V in results]
    vmax = max([float(np.percentile(d, 99.5)) for d in disps] + [1e-3])
    cmap = plt.get_cmap("inferno")
    n = len(results)
    fig, axes = plt.subplots(2, n, figsize=(2.6 * n, 6.2), squeeze=False)
    for j, ((name, V), d) in enumerate(zip(results, disps)):
        _draw(axes[0, j], V, F, d, "front", vmax, cmap)
        _draw(axes[1, j], V, F, d, "side", vmax, cmap)
        axes[0, j].set_title(f"{name}\nmax {d.max():.1f} mm", fontsize=9)
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes, shrink=0.5, label="skin displacement (mm)")
    fig.suptitle(title)
    return _png(fig, dpi)
