"""Preview of the exported model: the anatomy inside a cut-away skin (front and side).

:func:`anatomy_png` is pure: arrays in, PNG bytes out (matplotlib, Agg, painter's
algorithm, flat shading). The ``model_preview`` step draws it from the canonical artifacts
the model is exported from, so the drawing is outside the export's cache key.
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
from anatomorph.tasks.geometry import face_normals as _normals  # noqa: E402
from anatomorph.tasks.steps import step  # noqa: E402
from anatomorph.tasks.store import Ref  # noqa: E402

#: the template's rigid parts (keys of its ``parts`` NPZ) in drawing order, with their kind
PART_KINDS = {"eye_l": "eye", "eye_r": "eye", "teeth_upper": "teeth", "teeth_lower": "teeth", "tongue": "tongue"}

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


def anatomy_layers(store, *, skin: Ref | None, cranium: Ref, jaw: Ref, parts: Ref, muscles: Ref,
                   muscle_surfaces: Ref, tongue: Ref | None = None, ears: Ref | None = None) -> list:
    """``(kind, V, F)`` layers for :func:`anatomy_png` from a model's canonical artifacts
    (skin, bones, the rigid parts, the tongue mesh when it was morphed on its own, the
    ears/horns, every muscle surface)."""
    layers = []
    if skin is not None:
        layers.append(("skin", *store.load_mesh(skin)[:2]))
    layers += [("cranium", *store.load_mesh(cranium)[:2]), ("jaw", *store.load_mesh(jaw)[:2])]
    P = store.load_arrays(parts)
    for key, kind in PART_KINDS.items():
        if key == "tongue" and tongue is not None:
            layers.append(("tongue", *store.load_mesh(tongue)[:2]))
        elif f"{key}_V" in P:
            layers.append((kind, P[f"{key}_V"], P[f"{key}_F"]))
    if ears is not None:
        layers.append(("ear", *store.load_mesh(ears)[:2]))
    MS = store.load_arrays(muscle_surfaces)
    for m in store.load_json(muscles)["muscles"]:
        if f"{m['name']}_V" in MS:
            layers.append(("muscle", MS[f"{m['name']}_V"], MS[f"{m['name']}_F"]))
    return layers


@step("model_preview", 1)
def model_preview(ctx, cranium: Ref, jaw: Ref, parts: Ref, muscles: Ref, muscle_surfaces: Ref,
                  skin: Ref | None = None, tongue: Ref | None = None, ears: Ref | None = None, *,
                  name: str = "") -> dict:
    """``preview`` PNG (``model/preview.png``): the anatomy inside a cut-away skin, drawn in
    the canonical frame from the artifacts ``export_model`` writes the model from."""
    layers = anatomy_layers(ctx.store, skin=skin, cranium=cranium, jaw=jaw, parts=parts, muscles=muscles,
                            muscle_surfaces=muscle_surfaces, tongue=tongue, ears=ears)
    return {"preview": ctx.store.put_bytes(anatomy_png(layers, title=name or "anatomorph model"),
                                           "file", ".png")}
