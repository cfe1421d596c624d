"""Preview of the exported model: the anatomy inside a cut-away skin (front and side).

Pure: arrays in, PNG bytes out (matplotlib, Agg, painter's algorithm, flat shading).
Drawn in the canonical frame (+X forward, +Y up, +Z the subject's right), so every
target's preview looks the same way round whatever its own frame.
"""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from anatomorph.tasks.geometry import face_normals as _normals

#: RGB per layer kind
COLOURS = {"skin": (0.93, 0.78, 0.66), "cranium": (0.95, 0.93, 0.85), "jaw": (0.90, 0.88, 0.78),
           "eye": (0.75, 0.85, 1.0), "teeth": (1.0, 1.0, 0.95), "tongue": (0.85, 0.45, 0.45),
           "muscle": (0.75, 0.15, 0.15), "ear": (0.55, 0.75, 0.55)}


def anatomy_png(layers, *, cut_axis: int = 2, title: str = "", dpi: int = 100) -> bytes:
    """PNG bytes: ``layers`` = list of ``(kind, V (n, 3), F (m, 3))`` (canonical frame;
    kind a key of :data:`COLOURS`). Two views: from the front (+X) with the skin's right
    half (z > 0) cut away, and from the right side (+Z) with the same half cut away, so
    the bones, eyes, teeth and muscles of the right half show inside the left half's skin.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.5), dpi=dpi)
    light = np.array([0.5, 0.4, 0.77])
    light /= np.linalg.norm(light)
    views = ((2, 1, 0, -1.0, "front, right half of the skin cut away"),
             (0, 1, 2, 1.0, "right side, right half of the skin cut away"))
    for ax, (sx, sy, dz, sgn, name) in zip(axes, views):
        polys, cols, depth = [], [], []
        for kind, V, F in layers:
            V = np.asarray(V, np.float64)
            F = np.asarray(F, np.int64)
            if len(F) == 0:
                continue
            if kind == "skin":
                F = F[V[F][:, :, cut_axis].max(1) <= 0.0]
            n = _normals(V, F)
            vis = n[:, dz] > 0 if kind != "skin" else np.ones(len(F), bool)
            Fv = F[vis]
            shade = np.abs(n[vis] @ light) * 0.7 + 0.3
            base = np.array(COLOURS.get(kind, (0.6, 0.6, 0.6)))
            if kind == "skin":  # inside of the skin seen through the cut: darker
                back = n[vis][:, dz] <= 0
                shade = np.where(back, shade * 0.6, shade)
            polys.append(np.stack([sgn * V[Fv][:, :, sx], V[Fv][:, :, sy]], axis=-1))
            cols.append(np.clip(shade[:, None] * base[None], 0, 1))
            depth.append(V[Fv][:, :, dz].mean(1))
        if not polys:
            continue
        P = np.concatenate(polys)
        C = np.concatenate(cols)
        order = np.argsort(np.concatenate(depth), kind="stable")
        ax.add_collection(PolyCollection(P[order], facecolors=C[order], edgecolors="none"))
        ax.autoscale_view()
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name, fontsize=9)
    if title:
        fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()
