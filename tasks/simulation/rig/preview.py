"""The rig's preview PNG: front views of the neutral mesh and of a few targets at weight
1, rendered by the shared numpy renderer (:mod:`tasks.faceprior.render`), the skin
tinted by the displacement magnitude. The task draws what it reads back from the
written .glb, so the picture shows the file's shapes, not the solver's arrays."""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np


def _panel(V, F, view, disp_mm, vmax):
    from anatomorph.tasks.faceprior import render

    grey, ras = render.render(V, F, view, supersample=2)
    hit = ras.face >= 0
    d = np.zeros(ras.face.shape)
    d[hit] = (ras.bary[hit] * disp_mm[F[ras.face[hit]]]).sum(1)
    import matplotlib

    cmap = matplotlib.colormaps["inferno"]
    g = grey.astype(np.float64)[..., None] / 255.0
    base = np.array([0.85, 0.78, 0.72])
    mix = np.clip(d / max(vmax, 1e-9), 0, 1)[..., None] ** 0.7
    col = base * (1 - mix) + cmap(np.clip(d / max(vmax, 1e-9), 0, 1))[..., :3] * mix
    img = np.where(hit[..., None], np.clip(col * (0.25 + 0.75 * g), 0, 1), 1.0)
    return img


def preview_png(V0: np.ndarray, F: np.ndarray, shapes: Sequence[tuple[str, np.ndarray]], *,
                scale_mm: float = 1000.0, size: int = 320, title: str = "", dpi: int = 90) -> bytes:
    """Front views of the neutral ``V0`` and of each ``(name, V)`` in ``shapes``, in the
    canonical frame (+X toward the viewer, +Y up); ``scale_mm`` converts the vertices'
    unit to millimetres for the colour scale (one scale for all panels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from anatomorph.tasks.faceprior import render

    V0 = np.asarray(V0, np.float64)
    F = np.asarray(F, np.int64)
    R = render.camera()
    allv = np.concatenate([V0] + [np.asarray(v, np.float64) for _, v in shapes])
    front = allv[:, 0] > np.percentile(V0[:, 0], 35)  # the face half: a tighter window
    view = render.fit_view(allv[front], R, size=size, margin=0.04)
    disps = [np.linalg.norm(np.asarray(v) - V0, axis=1) * scale_mm for _, v in shapes]
    vmax = max([float(np.percentile(d, 99.5)) for d in disps] + [1e-3])
    panels = [("neutral", _panel(V0, F, view, np.zeros(len(V0)), vmax))]
    for (name, v), d in zip(shapes, disps):
        panels.append((f"{name} (weight 1)\nmax {d.max():.1f} mm", _panel(np.asarray(v, np.float64), F,
                                                                           view, d, vmax)))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.1 * len(panels), 3.9), squeeze=False)
    for ax, (name, img) in zip(axes[0], panels):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xticks([]); ax.set_yticks([])
    sm = plt.cm.ScalarMappable(cmap=matplotlib.colormaps["inferno"], norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes[0].tolist(), shrink=0.7, label="displacement (mm)")
    fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None}, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
