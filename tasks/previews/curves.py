"""Preview images of the feature curves: the head from the front and the side with the
landmarks and every curve in its own colour (Fig. 9), and the 2D image transfer (Fig. 8).
Canonical frame (front: viewer at +X, screen (-Z, Y); side: viewer at +Z, screen (X, Y)).

The ``curves_preview`` step draws them from the ``curves`` step's artifacts, so the drawing
is outside the curves computation's cache key: editing a plot re-runs no computation."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from anatomorph.tasks.geometry import apply_transform  # noqa: E402
from anatomorph.tasks.steps import step  # noqa: E402
from anatomorph.tasks.store import Ref  # noqa: E402

_VIEWS = {
    "front": (lambda P: np.stack([-P[:, 2], P[:, 1]], 1), lambda P: P[:, 0], np.array([1.0, 0, 0])),
    "side": (lambda P: np.stack([P[:, 0], P[:, 1]], 1), lambda P: P[:, 2], np.array([0, 0, 1.0])),
}


def _colours(names, order=()):
    """A fixed colour per curve name: its place in ``order`` (the template's curve names),
    then the rest sorted, so the same curve has the same colour in every image."""
    cm = plt.get_cmap("tab20")
    order = list(order) + sorted(set(names) - set(order))
    return {k: cm(order.index(k) % 20) for k in names}


def _draw(ax, V, F, curves, L, view, cols, max_faces=120000):
    proj, depth, toward = _VIEWS[view]
    if len(F) > max_faces:  # painter's algorithm cost; a subset is enough for a preview
        F = F[np.linspace(0, len(F) - 1, max_faces).astype(np.int64)]
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    light = toward + np.array([0.3, 0.4, 0.2])
    light /= np.linalg.norm(light)
    shade = np.clip(np.abs(n @ light), 0.05, 1.0)
    c = plt.cm.copper(0.25 + 0.6 * shade)
    c[(n @ toward) < 0, :3] *= 0.5
    P2 = proj(V)
    order = np.argsort(depth(V)[F].mean(1), kind="stable")
    ax.add_collection(PolyCollection(P2[F[order]], facecolors=c[order], edgecolors="none"))
    dmax = depth(V).max()
    for k, P in sorted(curves.items()):
        P = np.asarray(P)
        Q = proj(P)
        ax.plot(Q[:, 0], Q[:, 1], "-", color=cols[k], lw=1.6, label=k)
        ax.plot(Q[0, 0], Q[0, 1], "o", color=cols[k], ms=2.5)
    for k, p in (L or {}).items():
        x, y = proj(np.asarray(p)[None])[0]
        ax.plot(x, y, "o", ms=3.0, color="cyan", mec="k", mew=0.4)
    ax.set_xlim(P2[:, 0].min() - 0.01, P2[:, 0].max() + 0.01)
    ax.set_ylim(P2[:, 1].min() - 0.01, P2[:, 1].max() + 0.01)
    ax.set_aspect("equal")
    ax.set_facecolor("0.2")
    ax.set_title(view, fontsize=8)
    _ = dmax


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def render_curves_png(V, F, curves, landmarks=None, order=()) -> bytes:
    """PNG bytes: front and side view with landmarks and curves ``{name: (k, 3) points}``
    (``order``: the curve names in colour order, see :func:`_colours`)."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    cols = _colours(curves, order)
    fig, axs = plt.subplots(1, 2, figsize=(11, 6.5))
    for ax, view in zip(axs, ("front", "side")):
        _draw(ax, V, F, curves, landmarks, view, cols)
    h, lab = axs[0].get_legend_handles_labels()
    fig.legend(h, lab, loc="lower center", ncol=5, fontsize=6, frameon=False)
    fig.subplots_adjust(bottom=0.18, top=0.95, left=0.03, right=0.99, wspace=0.05)
    return _png(fig)


def render_curves(V, F, curves, landmarks, path, order=()) -> Path:
    """Write the front/side curve preview of mesh ``(V, F)`` (canonical frame) to ``path``.
    ``curves``: ``{name: (k, 3)}`` or a curves artifact (its ``canonical`` points);
    ``landmarks``: ``{name: (3,)}``."""
    if isinstance(curves, dict) and "curves" in curves:
        curves = curves["curves"]
    curves = {k: (v["canonical"] if isinstance(v, dict) else v) for k, v in curves.items()}
    p = Path(path)
    p.write_bytes(render_curves_png(V, F, curves, landmarks, order))
    return p


def render_transfer_png(image: dict, transfer: dict, order=()) -> bytes:
    """PNG bytes of the 2D transfer (Fig. 8): (b) template correspondence curves and (a)
    hard curves; (c) target correspondence curves and (d) the moved hard curves."""
    fig, axs = plt.subplots(1, 2, figsize=(9, 6.5))
    names = sorted(set(image["correspondence"]) | set(image["hard"]))
    cols = _colours(names, order)
    for ax, (corr, hard, title) in zip(axs, (
            (image["correspondence"], image["hard"], "template image: correspondence (b) + hard curves (a)"),
            (transfer["target_corr"], transfer["moved_uv"], "target image: correspondence (c) + moved hard curves (d)"))):
        for k, uv in sorted(corr.items()):
            uv = np.asarray(uv)
            ax.plot(-uv[:, 0], uv[:, 1], "-", color=cols[k], lw=1.2)
        for k, uv in sorted(hard.items()):
            uv = np.asarray(uv)
            ax.plot(-uv[:, 0], uv[:, 1], ".-", color="crimson", lw=1.0, ms=2)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=8)
    return _png(fig)


@step("curves_preview", 1)
def curves_preview(ctx, mesh: Ref, orientation: Ref, landmarks: Ref, curves: Ref, template_curves: Ref,
                   template_image: Ref | None = None, transfer: Ref | None = None) -> dict:
    """``preview`` PNG (Fig. 9: the head in the canonical frame with the landmarks and the
    curves) and, given the curves step's ``transfer`` and the ``template_image``,
    ``preview_2d`` (Fig. 8)."""
    V, F, _ = ctx.store.load_mesh(mesh)
    o = ctx.store.load_json(orientation)
    Vc = apply_transform(o["T_target_to_canonical"], V)
    L = {k: np.asarray(v, np.float64) for k, v in ctx.store.load_json(landmarks)["canonical"].items()}
    C = ctx.store.load_json(curves)["curves"]
    order = list(ctx.store.load_json(template_curves)["curves"])
    out = {"preview": ctx.store.put_bytes(
        render_curves_png(Vc, F, {k: c["canonical"] for k, c in C.items()}, L, order), "png", "png")}
    if transfer is not None and template_image is not None:
        out["preview_2d"] = ctx.store.put_bytes(
            render_transfer_png(ctx.store.load_json(template_image), ctx.store.load_json(transfer), order),
            "png", "png")
    return out
