"""Preview PNG of the template muscles on the skull (matplotlib Agg): front and side."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.template.muscles import core

LABELS = ("frontalis_left", "temporalis_left", "masseter_left", "zygomaticus_major_left",
          "orbicularis_oculi_orbital_left", "orbicularis_oris_upper", "platysma_left",
          "buccinator_left", "depressor_anguli_oris_left", "procerus", "corrugator_supercilii_right",
          "levator_labii_superioris_right", "mentalis_right", "risorius_right")


def render(muscles, cranium, jaw, path, *, res=(20, 5, 2), dpi=110):
    """Front (+X towards the viewer) and left side (-Z towards the viewer) views; painter's
    algorithm over bone and muscle triangles; each muscle its own colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    cmap = plt.get_cmap("tab20")
    tris, cols, depth_key = [], [], []
    for BV, BF in (cranium, jaw):
        tris.append(BV[BF]); cols.append(np.tile([0.86, 0.84, 0.78, 1.0], (len(BF), 1)))
    surf = {}
    for i, m in enumerate(muscles):
        V, F = core.surface_mesh(m, res)
        surf[m.name] = V
        c = np.array(cmap(i % 20)); c[3] = 0.95
        tris.append(V[F] + 0.0); cols.append(np.tile(c, (len(F), 1)))
    T = np.concatenate(tris); C = np.concatenate(cols)
    fig, axes = plt.subplots(1, 2, figsize=(13, 7))
    light = np.array([0.5, 0.4, 0.75]); light /= np.linalg.norm(light)
    for ax, (title, view) in zip(axes, (("front (+X)", 0), ("left side (-Z)", 1))):
        if view == 0:   # screen x = -Z (subject's right on the viewer's left), y = Y, depth = X
            P2 = T[..., [2, 1]] * [-1, 1]; d = T[..., 0].mean(1); vdir = np.array([1.0, 0, 0])
            P2 = T[..., [2, 1]]; P2[..., 0] *= 1.0
        else:           # seen from the subject's left: the face (+X) points to the viewer's left
            P2 = T[..., [0, 1]] * [-1, 1]; d = -T[..., 2].mean(1); vdir = np.array([0, 0, -1.0])
        if view == 0:
            P2 = np.stack([T[..., 2], T[..., 1]], -1)  # viewer facing the subject: subject's right (+Z) on the viewer's left
            P2[..., 0] *= -1
        n = np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        shade = 0.45 + 0.55 * np.abs(n @ (0.6 * vdir + 0.4 * np.array([0, 1.0, 0]))) / 1.0
        order = np.argsort(d, kind="stable")
        Cs = C.copy(); Cs[:, :3] *= np.clip(shade, 0, 1)[:, None]
        pc = PolyCollection(P2[order] * 1000, facecolors=Cs[order], edgecolors="none")
        ax.add_collection(pc)
        for nm in LABELS:
            if nm in surf:
                c3 = surf[nm].mean(0)
                xy = ((-c3[2], c3[1]) if view == 0 else (-c3[0], c3[1]))
                facing = (view == 0) or (c3[2] < 0)
                if facing:
                    ax.annotate(nm.replace("_left", " L").replace("_right", " R"), np.array(xy) * 1000,
                                fontsize=7, ha="center", color="k",
                                bbox=dict(boxstyle="round,pad=0.1", fc="white", alpha=0.6, lw=0))
        ax.set_aspect("equal"); ax.autoscale_view(); ax.set_title(title)
        ax.set_xlabel("mm"); ax.grid(alpha=0.2)
    fig.suptitle(f"anatomorph template: {len(muscles)} facial muscles (B-spline solids) on the cranium and jaw")
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def render_png(muscles, cranium, jaw, **kw) -> bytes:
    """:func:`render` as PNG bytes (``muscles``: :class:`core.Muscle` list; ``cranium``,
    ``jaw``: ``(V, F)``)."""
    import io

    buf = io.BytesIO()
    render(muscles, cranium, jaw, buf, **kw)  # a file object: matplotlib's default format, PNG
    return buf.getvalue()
