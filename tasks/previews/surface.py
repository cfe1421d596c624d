"""Heat-map preview of the morphed skin's distance to the target (front and side views).

The ``surface_preview`` step draws it from the ``surface_morph`` step's artifacts, so the
drawing is outside the morph's cache key: editing the plot re-runs no morph."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from anatomorph.tasks.steps import step  # noqa: E402
from anatomorph.tasks.store import Ref  # noqa: E402


def distance_png(V: np.ndarray, F: np.ndarray, dist_mm: np.ndarray, *, vmax: float = 2.0,
                 face_mask: np.ndarray | None = None, title: str = "") -> bytes:
    """PNG bytes: the canonical mesh ``V (n, 3)``, ``F (m, 3)`` seen from the front (+X)
    and the right side (+Z), faces coloured by the mean vertex distance (mm, clipped at
    ``vmax``), painter's algorithm, only faces facing the viewer."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    if face_mask is not None:
        F = F[face_mask]
    d = np.asarray(dist_mm, np.float64)[F].mean(1)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fig, axes = plt.subplots(1, 2, figsize=(10, 5.5), dpi=110)
    cmap = plt.cm.inferno
    for ax, (sx, sy, dz, sgn, name) in zip(axes, ((2, 1, 0, -1.0, "front"), (0, 1, 2, 1.0, "right side"))):
        vis = n[:, dz] > 0
        Fv = F[vis]
        depth = V[Fv][:, :, dz].mean(1)
        order = np.argsort(depth, kind="stable")
        P = np.stack([sgn * V[Fv][:, :, sx], V[Fv][:, :, sy]], axis=-1)[order]
        pc = PolyCollection(P, array=np.clip(d[vis][order], 0, vmax), cmap=cmap, edgecolors="none")
        pc.set_clim(0, vmax)
        ax.add_collection(pc)
        ax.autoscale_view()
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(name)
    fig.colorbar(pc, ax=axes, fraction=0.03, label="distance to target (mm)")
    if title:
        fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


@step("surface_preview", 1)
def surface_preview(ctx, skin: Ref, outer: Ref) -> dict:
    """``preview`` PNG: the morphed skin (canonical frame) coloured by its ``distance``
    field, outer-skin faces only (the ``outer`` vertex mask)."""
    V, F, fields = ctx.store.load_mesh(skin)
    keep = ctx.store.load_arrays(outer)["outer"].astype(bool)
    png = distance_png(V, F, np.asarray(fields["distance"], np.float64) * 1000.0, face_mask=keep[F].all(1),
                       title="morphed skin: distance to target (canonical mm)")
    return {"preview": ctx.store.put_bytes(png, "png", ".png")}
