"""Figures of a simulated face shared by the benches and the tests: pure functions, arrays
in, numbers out.

Visible eyeball fraction (:func:`visible_eyeball_fraction`)
-----------------------------------------------------------
How much of an eyeball shows through the lids, seen from in front: parallel rays along
``-front`` on a square grid covering the eyeball's outline; the rays that hit the eyeball
at all are the sample (the first hit of a ray coming from the front is on the eyeball's
front half, so the sample is the front half seen along ``front``); of those, the visible
ones hit an eyeball triangle before any skin triangle. Both tests are one first-hit cast
each (:func:`tasks.geometry.first_ray_hits`): on the eyeball alone, and on the eyeball and
the skin together, where the face index of the first hit tells which surface it is on.
The fraction is that of projected area (uniform grid), so a hole in an opaque plane in
front of a sphere shows ``(hole area) / (sphere outline area)``.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import first_ray_hits, validate_mesh

__all__ = ["visible_eyeball_fraction", "eyeball_rays", "front_basis"]


def front_basis(front, up=None) -> np.ndarray:
    """(3, 3) rows ``front, u, v``: the unit ``front`` and two unit vectors spanning the
    plane across it (right-handed). With ``up``, ``v`` is ``up`` made perpendicular to
    ``front`` (so ``v`` measures height on the face); else a fixed choice, so the ray
    grid is deterministic either way."""
    f = np.asarray(front, np.float64).reshape(3)
    n = np.linalg.norm(f)
    if not np.isfinite(n) or n == 0:
        raise MeshError(f"the front direction {f.tolist()} is not a direction")
    f = f / n
    if up is not None:
        v = np.asarray(up, np.float64).reshape(3)
        v = v - (v @ f) * f
        if not np.linalg.norm(v) > 1e-9:
            raise MeshError(f"the up direction {np.asarray(up).tolist()} is along the front")
        v /= np.linalg.norm(v)
        return np.stack([f, np.cross(v, f), v])
    helper = np.eye(3)[int(np.argmin(np.abs(f)))]
    u = np.cross(f, helper)
    u /= np.linalg.norm(u)
    return np.stack([f, u, np.cross(f, u)])


def eyeball_rays(eye_V, eye_F, skin_V, skin_F, front, *, n_across: int = 64, up=None):
    """The ray grid of :func:`visible_eyeball_fraction` and its two tests.

    Returns
    -------
    dict: ``basis`` (3, 3) rows ``front, u, v`` (:func:`front_basis`); ``u``, ``v``
    (r,) the rays' grid coordinates across ``front``; ``origins`` (r, 3) and ``dir``
    (3,) of the rays; ``on_eye`` (r,) bool, the ray hits the eyeball; ``visible`` (r,)
    bool, it hits the eyeball before any skin triangle
    """
    eye_V, eye_F = validate_mesh(eye_V, eye_F, name="eyeball")
    skin_V = np.asarray(skin_V, np.float64).reshape(-1, 3)
    skin_F = np.asarray(skin_F, np.int64).reshape(-1, 3)
    if len(skin_F):
        skin_V, skin_F = validate_mesh(skin_V, skin_F, name="skin")
    if n_across < 2:
        raise MeshError(f"n_across must be at least 2, got {n_across}")
    B = front_basis(front, up)
    f, u, v = B
    pu, pv = eye_V @ u, eye_V @ v
    # cell-centred grid over the outline's bounding square
    su = pu.min() + (np.arange(n_across) + 0.5) / n_across * (pu.max() - pu.min())
    sv = pv.min() + (np.arange(n_across) + 0.5) / n_across * (pv.max() - pv.min())
    gu, gv = (x.ravel() for x in np.meshgrid(su, sv, indexing="ij"))
    allV = np.vstack([eye_V, skin_V])
    ext = float(np.ptp(allV, axis=0).max())
    start = float((allV @ f).max()) + max(ext, 1e-9)  # in front of every surface
    O = start * f[None] + gu[:, None] * u[None] + gv[:, None] * v[None]
    D = np.broadcast_to(-f, O.shape)
    on_eye = first_ray_hits(O, D, eye_V, eye_F) >= 0
    visible = on_eye.copy()
    if len(skin_F) and on_eye.any():
        both_F = np.vstack([eye_F, skin_F + len(eye_V)])
        hit = first_ray_hits(O[on_eye], D[on_eye], allV, both_F)
        visible[on_eye] = (hit >= 0) & (hit < len(eye_F))
    return {"basis": B, "u": gu, "v": gv, "origins": O, "dir": -f, "on_eye": on_eye, "visible": visible}


def visible_eyeball_fraction(eye_V, eye_F, skin_V, skin_F, front, *, n_across: int = 64) -> dict:
    """The fraction of an eyeball's front half that shows through the skin, seen along
    ``-front`` (module docstring).

    Parameters
    ----------
    eye_V : (n, 3) float64; eye_F : (m, 3) int64 — the eyeball
    skin_V : (p, 3) float64; skin_F : (q, 3) int64 — every surface that may cover it (the
        skin, lids included); q may be 0 (nothing covers the eye)
    front : (3,) the direction the face looks (rays come from there)
    n_across : rays per side of the square grid over the eyeball's outline

    Returns
    -------
    dict: ``fraction`` (visible rays / rays on the eyeball), ``visible``, ``rays_on_eye``,
    ``rays`` (the grid size)
    """
    r = eyeball_rays(eye_V, eye_F, skin_V, skin_F, front, n_across=n_across)
    n_on = int(r["on_eye"].sum())
    if n_on == 0:
        raise MeshError("no ray of the grid hits the eyeball")
    vis = int(r["visible"].sum())
    return {"fraction": vis / n_on, "visible": vis, "rays_on_eye": n_on, "rays": int(len(r["u"]))}
