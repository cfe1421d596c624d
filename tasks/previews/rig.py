"""The rig's preview PNG (``rig_preview``): front views of the neutral mesh and of a few
targets at weight 1, rendered by the shared numpy renderer (:mod:`tasks.faceprior.render`),
the skin tinted by the displacement magnitude. The step draws what it reads back from the
``rig`` step's .glb bytes, so the picture shows the file's shapes, not the solver's
arrays; it is a step of its own, so editing the plot re-assembles no rig."""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np

from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.simulation.rig import core
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref

#: targets the preview shows when the rig has them (else the first three)
PREVIEW_TARGETS = ("smile", "brow_raise", "jaw_open")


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
                scale_mm: float = 1000.0, size: int = 420, title: str = "", dpi: int = 90) -> bytes:
    """Front views of the neutral ``V0`` and of each ``(name, V)`` in ``shapes``, in the
    canonical frame (+X toward the viewer, +Y up), all in one window; ``scale_mm``
    converts the vertices' unit to millimetres. Each panel's tint runs from 0 to its own
    largest displacement (a jaw opening moves the skin several times more than a
    muscle, and one shared scale would leave the small shapes untinted)."""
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
    panels = [("neutral", _panel(V0, F, view, np.zeros(len(V0)), 1.0))]
    for name, v in shapes:
        d = np.linalg.norm(np.asarray(v) - V0, axis=1) * scale_mm
        vmax = max(float(np.percentile(d, 99.5)), 1e-3)
        panels.append((f"{name} (weight 1)\nmax {d.max():.1f} mm", _panel(np.asarray(v, np.float64), F,
                                                                           view, d, vmax)))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 4.0), squeeze=False)
    for ax, (name, img) in zip(axes[0], panels):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(name, fontsize=10)
        ax.set_xticks([]); ax.set_yticks([])
    fig.suptitle(title + "  (tint: displacement, 0 to each panel's max)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None}, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


@step("rig_preview", 1)
def rig_preview(ctx, glb: Ref, *, to_target: list | None = None,
                preview_targets: list | None = None) -> dict:
    """Front views of the neutral and of ``preview_targets`` (default
    :data:`PREVIEW_TARGETS`; those the rig has, else its first three) at weight 1, from
    the ``rig`` step's ``glb`` read back, drawn in the canonical frame (``to_target``: the
    canonical -> target similarity the rig was written with)."""
    try:
        back = core.read_glb(ctx.store.get_bytes(glb))
    except MeshError as e:
        raise InputError(f"rig {glb}", str(e)) from e
    inv = None if to_target is None else np.linalg.inv(np.asarray(to_target, np.float64))
    pick = [n for n in (preview_targets or PREVIEW_TARGETS) if n in back["targets"]]
    pick = pick or back["names"][:3]
    base = back["V"]
    png = preview_png(core.to_frame(base, inv), back["F"],
                      [(n, core.to_frame(base + back["targets"][n], inv)) for n in pick],
                      title=f"rig.glb: {len(back['names'])} morph targets")
    return {"preview": ctx.store.put_bytes(png, "image", ".png")}
