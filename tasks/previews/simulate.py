"""Preview PNGs of simulated skins (matplotlib Agg, painter's algorithm): front and side
of one result (``simulate_preview``), and the sheet of all presets (``preset_sheet``,
like the paper's Fig. 1). Colour: the skin displacement magnitude (mm) over grey shading.

Both are cached steps of their own, drawn from the ``simulate`` step's stored outputs:
``simulate`` imports no drawing code, so editing a plot here re-runs only preview steps,
never a solve. Skins written in a target's frame (``to_target``) are drawn back in the
canonical frame (front view along -X, millimetres of the template-size head).
"""

from __future__ import annotations

import io

import numpy as np

from anatomorph.tasks.geometry import apply_transform
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref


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


def _back(to_target):
    """The target -> canonical map of ``to_target`` (None: the identity, as None)."""
    return None if to_target is None else np.linalg.inv(np.asarray(to_target, np.float64))


def _to(T, X):
    return X if T is None else apply_transform(T, X)


def preview_title(rep: dict) -> str:
    """The title of one result's preview from its ``simulate`` report."""
    return (f"{rep.get('label') or 'simulation'}: max skin displacement "
            f"{rep['skin_max_displacement_mm']:.1f} mm, {rep['newton_iterations']} Newton its, "
            f"rel residual {rep['rel_residual']:.1e}")


@step("simulate_preview", 1)
def simulate_preview(ctx, skin: Ref, rest: Ref, report: Ref, *,
                     to_target: list | None = None) -> dict:
    """Front and side views of one ``simulate`` result: ``skin`` its deformed skin (written
    with ``to_target``, the canonical -> target similarity, or canonical), ``rest`` the
    rest skin the step was given (its ``skin`` input, canonical frame), ``report`` its
    report (label, largest displacement, Newton iterations, residual: the title)."""
    V, F, _ = ctx.store.load_mesh(skin)
    V0, _, _ = ctx.store.load_mesh(rest)
    png = preview_png(_to(_back(to_target), V), F, V0, title=preview_title(ctx.store.load_json(report)))
    return {"preview": ctx.store.put_bytes(png, "image", ".png")}


@step("preset_sheet", 1)
def preset_sheet(ctx, skins: dict, rest: Ref, *, order: list | None = None, title: str = "",
                 to_target: list | None = None) -> dict:
    """One PNG with every preset's skin (front and side), ``skins`` = {preset: skin Ref}
    (same frame as ``rest``). ``to_target``: the canonical -> target similarity the skins
    were written with; they are drawn back in the canonical frame (front view along -X,
    millimetres of the template-size head), as the single-preset previews are."""
    back = _back(to_target)
    V0, F, _ = ctx.store.load_mesh(rest)
    V0 = _to(back, V0)
    names = list(order or sorted(skins))
    results = [(n, _to(back, ctx.store.load_mesh(skins[n])[0])) for n in names if n in skins]
    png = sheet_png(results, F, V0, title=title)
    return {"sheet": ctx.store.put_bytes(png, "image", ".png")}
