"""Preview PNGs of the template skin: front, side, and cut-aways (mid-sagittal, through the
left eye, and axial at eye height) with eyes, teeth and tongue in their own colours and the
landmarks labelled.

Usage: python -m tasks.previews.template_skin [OUTDIR] [--refine 1]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from anatomorph.templates import template_file
from anatomorph.tasks.template.skin import core  # noqa: E402

PART_CMAPS = {"skin": plt.cm.copper, "eye_l": plt.cm.Blues, "eye_r": plt.cm.Blues,
              "teeth_upper": plt.cm.Greys, "teeth_lower": plt.cm.Greys,
              "tongue": plt.cm.Reds}
PART_LINE = {"skin": "orange", "eye_l": "deepskyblue", "eye_r": "deepskyblue",
             "teeth_upper": "white", "teeth_lower": "white", "tongue": "red"}

# view -> (screen-x axis, screen-y axis, depth axis (towards viewer), sign)
#   front: look along -X (viewer at +X): screen (-Z, Y); side: viewer at +Z: screen (X, Y);
#   left: viewer at -Z: screen (-X, Y); top: viewer at +Y: screen (-Z, -X) -> forward = down
_VIEWS = {
    "front": (lambda P: np.stack([-P[:, 2], P[:, 1]], 1), lambda P: P[:, 0], np.array([1.0, 0, 0])),
    "side": (lambda P: np.stack([P[:, 0], P[:, 1]], 1), lambda P: P[:, 2], np.array([0, 0, 1.0])),
    "left": (lambda P: np.stack([-P[:, 0], P[:, 1]], 1), lambda P: -P[:, 2], np.array([0, 0, -1.0])),
    "top": (lambda P: np.stack([-P[:, 2], -P[:, 0]], 1), lambda P: P[:, 1], np.array([0, 1.0, 0])),
}


def _section(V, F, axis, off):
    """Line segments of the triangle mesh on the plane x[axis] = off. (k, 2, 3)."""
    d = V[:, axis] - off - 1e-7  # nudge: many vertices lie exactly on Z = 0
    segs = []
    D = d[F]
    # vectorised: crossing points on the three edges
    pts = np.full((len(F), 3, 3), np.nan)
    for j, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        da, db = D[:, a], D[:, b]
        m = (da * db < 0)
        t = np.where(m, da / np.where(m, da - db, 1.0), 0.0)[:, None]
        p = V[F[:, a]] + t * (V[F[:, b]] - V[F[:, a]])
        pts[m, j] = p[m]
    ok = (~np.isnan(pts[:, :, 0])).sum(axis=1) == 2
    for row in pts[ok]:
        r = row[~np.isnan(row[:, 0])]
        segs.append(r)
    return np.asarray(segs).reshape(-1, 2, 3)


def _draw(ax, meshes, L, view, cut=None, title=""):
    """meshes: list of (name, V, F); cut: (axis, offset, keep_sign) or None."""
    proj, depth, toward = _VIEWS[view]
    light = toward + np.array([0.3, 0.4, 0.2])
    light /= np.linalg.norm(light)
    polys, cols, dep = [], [], []
    lines, lcols = [], []
    for name, V, F in meshes:
        if cut is not None:
            axis, off, sgn = cut
            keep = sgn * (V[F, axis].mean(axis=1) - off) > 0
            S = _section(V, F, axis, off)
            if len(S):
                lines.append(proj(S.reshape(-1, 3)).reshape(-1, 2, 2))
                lcols += [PART_LINE[name]] * len(S)
            F = F[keep]
        if len(F) == 0:
            continue
        n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
        facing = n @ toward
        shade = np.clip(np.abs(n @ light), 0.05, 1.0)
        cm = PART_CMAPS[name]
        c = cm(0.3 + 0.6 * shade)
        c[facing < 0, :3] *= 0.55  # back faces (seen from inside) darker
        P = proj(V)
        polys.append(P[F])
        cols.append(c)
        dep.append(depth(V)[F].mean(axis=1))
    polys = np.concatenate(polys)
    cols = np.concatenate(cols)
    order = np.argsort(np.concatenate(dep), kind="stable")
    ax.add_collection(PolyCollection(polys[order], facecolors=cols[order], edgecolors="none"))
    if lines:
        ax.add_collection(LineCollection(np.concatenate(lines), colors=lcols, linewidths=1.2))
    allP = polys.reshape(-1, 2)
    for k, p in (L or {}).items():
        x, y = proj(np.asarray(p)[None])[0]
        ax.plot(x, y, "o", ms=3.5, color="cyan", mec="k", mew=0.5)
        ax.annotate(k, (x, y), fontsize=5.5, color="yellow", xytext=(3, 2),
                    textcoords="offset points", bbox=dict(fc="black", alpha=0.5, pad=0.4, lw=0))
    ax.set_xlim(allP[:, 0].min() - 0.01, allP[:, 0].max() + 0.01)
    ax.set_ylim(allP[:, 1].min() - 0.01, allP[:, 1].max() + 0.01)
    ax.set_aspect("equal")
    ax.set_facecolor("0.2")
    ax.set_title(title, fontsize=8)


def render(T: core.TemplateSkin, out: Path) -> list[Path]:
    """Write the preview PNGs to ``out``; returns their paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    skin = ("skin", T.V, T.F)
    parts = [(k, p["V"], p["F"]) for k, p in T.parts.items()]
    L = {k: v["position"] for k, v in T.landmarks.items()}
    paths = []

    fig, axs = plt.subplots(1, 2, figsize=(14, 8))
    _draw(axs[0], [skin] + parts, L, "front", title="template skin - front (subject's left on the right)")
    _draw(axs[1], [skin] + parts, L, "side", title="template skin - right side (forward = +X)")
    fig.tight_layout()
    paths.append(out / "skin_front_side.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    eye_z = float(T.parts["eye_l"]["V"][:, 2].mean())
    eye_y = float(T.parts["eye_l"]["V"][:, 1].mean())
    fig, axs = plt.subplots(1, 2, figsize=(14, 8))
    Lmid = {k: v for k, v in L.items() if abs(v[2]) < 1e-9}
    _draw(axs[0], [skin] + parts, Lmid, "left", cut=(2, 0.0, +1),
          title="mid-sagittal cut-away: right half seen from the left (forward = left); "
                "section lines at Z = 0")
    _draw(axs[1], [skin] + parts, {k: L[k] for k in ("eye_inner_left", "eye_outer_left")},
          "side", cut=(2, eye_z, -1),
          title=f"sagittal cut through the left eye (Z = {eye_z:.4f}): left part seen from the right")
    fig.tight_layout()
    paths.append(out / "skin_cut_sagittal.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    mouth_y = float(T.parts["tongue"]["V"][:, 1].max() + T.parts["teeth_lower"]["V"][:, 1].max()) / 2
    fig, axs = plt.subplots(1, 2, figsize=(14, 8))
    _draw(axs[0], [skin] + parts, None, "top", cut=(1, eye_y, -1),
          title=f"axial cut at eye height (Y = {eye_y:.4f}), seen from above (forward = down)")
    _draw(axs[1], [skin] + parts, None, "top", cut=(1, mouth_y, -1),
          title=f"axial cut at mouth height (Y = {mouth_y:.4f}), seen from above (forward = down)")
    fig.tight_layout()
    paths.append(out / "skin_cut_axial.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def main(argv=None):
    from anatomorph.tasks import store as _store
    from anatomorph.tasks.heads import hm08
    from anatomorph.tasks.sources.core import acquire

    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?", default="/tmp/template_png")
    ap.add_argument("--refine", type=int, default=1)
    a = ap.parse_args(argv)
    d = hm08.anny_data_dir(acquire("anny", _store.default_root() / "sources"))
    base = hm08.parse_obj(d / "mpfb2" / "3dobjs" / "base.obj")
    mirror, side = hm08.parse_mirror(d / "mpfb2" / "mesh_metadata" / "hm08.mirror", len(base.V))
    info = json.loads(template_file("hm08_landmarks.json").read_text())
    T = core.build_skin(base, mirror, side, info, refine=a.refine)
    for p in render(T, Path(a.out)):
        print(p)


if __name__ == "__main__":
    main()
