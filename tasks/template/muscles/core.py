"""Template facial muscles as B-spline solids (paper §8).

Pure core: the muscle table (``templates/muscles.json``, a dict), the template skin, the
cranium and jaw meshes and landmark points in; :class:`Muscle` lattices out.

Construction
------------
Soft-tissue layer
    For every skin vertex: the outward normal ``n`` and the local soft-tissue thickness
    ``t`` = distance along ``-n`` to the first surface met (cranium, jaw, or the skin again:
    the mouth bag / eye pockets / the far side of a lip or lid). A point at *depth
    fraction* ``f`` under a skin point ``S`` is ``S - f t(S) n(S)`` (0 = skin, 1 = bone or
    inner lining). ``t`` is capped at ``max_depth`` (40 mm).
Bone landmarks
    :func:`locate_bone_landmarks`: each table guess (skin landmark + offset) moved to the
    nearest point of its bone (cranium or jaw). Midline ones are snapped to ``z = 0``.
    :func:`build_muscles` takes the resulting points as a plain dict, so an improved jaw
    only changes its inputs.
Lattice
    ``u`` runs origin -> insertion (the fibre direction is ``dX/du`` normalised), ``v``
    across the width, ``w`` through the thickness (``w = 0`` deep, ``w = 1`` superficial).
    The centre line origin -> (via points) -> insertion is resampled to ``n_u`` stations by
    arc length; every station and its ``n_v`` width offsets (in the local tangent plane,
    across the fibre) are projected to the layer at the station's depth fraction (linear
    from origin to insertion), and the ``n_w`` thickness layers are offset along the local
    normal by at most ``0.8 min(f, 1 - f) t`` so the control points stay in the flesh.
    Repair: 400 random samples of the solid are tested against the flesh; the stations
    (nearest Greville abscissa) of samples that fall outside get their thickness scaled by
    0.6 and width by 0.77; up to ``n_repair`` rounds.
    Degrees (3, 2, 1) by default, uniform clamped knots; sphincter rings (orbicularis
    oculi) are periodic in ``u`` around the eye opening.
Symmetry
    Paired muscles are built for the subject's left (-Z); the right lattice is the left
    one with ``z -> -z`` (exact). Unpaired muscles (procerus, orbicularis oris upper /
    lower) are averaged with their own mirror image (reversing ``u`` or ``v``), and the
    control points on the plane get ``z = 0`` exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.template.muscles import bspline
from anatomorph.tasks.geometry import vertex_normals as _vertex_normals, winding_number as _wn
from anatomorph.tasks import geometry

__all__ = ["Muscle", "SkinLayer", "skin_layer", "landmark_points", "locate_bone_landmarks",
           "build_muscles", "evaluate", "fibre_direction", "surface_mesh", "sample_points",
           "inside", "symmetry_error", "mirror_muscle", "inside_fractions"]

_REF = np.array([1.0, 1.0, -1.0])


# ------------------------------------------------------------------ data
@dataclasses.dataclass
class Muscle:
    """One B-spline solid.

    Attributes
    ----------
    name : str  (``<table name>_left`` / ``_right`` for paired muscles)
    side : "left" | "right" | "midline"
    shape : "linear" | "sheet" | "fan" | "sphincter" | "sphincter_arc"
    lattice : (nu, nv, nw, 3) float64, canonical metres (periodic: distinct points only)
    degree : (3,) int
    periodic_u : bool
    table : str  (the table entry it comes from)
    """

    name: str
    side: str
    shape: str
    lattice: np.ndarray
    degree: tuple
    periodic_u: bool
    table: str

    @property
    def knots(self) -> list[np.ndarray]:
        nu, nv, nw = self.lattice.shape[:3]
        pu, pv, pw = self.degree
        ku = bspline.periodic_knots(nu, pu) if self.periodic_u else bspline.clamped_knots(nu, pu)
        return [ku, bspline.clamped_knots(nv, pv), bspline.clamped_knots(nw, pw)]

    def open_lattice(self) -> np.ndarray:
        """The lattice :func:`evaluate` takes (periodic ``u`` wrapped)."""
        return bspline.wrap(self.lattice, self.degree[0], 0) if self.periodic_u else self.lattice

    def to_json(self) -> dict:
        return {"name": self.name, "side": self.side, "shape": self.shape, "table": self.table,
                "degree": list(self.degree), "periodic_u": self.periodic_u,
                "knots": [k.tolist() for k in self.knots],
                "knots_note": "for the open lattice (periodic u: the distinct points plus the first degree_u again)",
                "lattice_shape": list(self.lattice.shape),
                "control_points": self.lattice.tolist(),
                "fibre_axis": "u", "width_axis": "v", "thickness_axis": "w (0 deep, 1 superficial)"}


# ------------------------------------------------------------------ B-spline API
def evaluate(lattice, knots, u, v, w) -> np.ndarray:
    """Points ``(..., 3)`` of the solid; see :func:`tasks.template.muscles.bspline.evaluate`."""
    return bspline.evaluate(lattice, knots, u, v, w)


def fibre_direction(lattice, knots, u, v, w) -> np.ndarray:
    """Unit fibre directions ``(..., 3)``: ``dX/du`` normalised."""
    d = bspline.derivative(lattice, knots, u, v, w, axis=0)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return d / np.maximum(n, 1e-300)


def _grid_params(res, periodic):
    ru, rv, rw = res
    u = np.linspace(0, 1, ru, endpoint=not periodic)
    return u, np.linspace(0, 1, rv), np.linspace(0, 1, rw)


def surface_mesh(m: Muscle, res=(24, 6, 3)):
    """Closed triangle mesh of the solid's boundary (the image of the boundary of the
    parameter box; for a periodic ``u`` a closed tube).

    Returns
    -------
    V : (n, 3) float64, F : (k, 3) int64 (outward for a non-inverted solid)
    """
    ru, rv, rw = res
    if min(res) < 2:
        raise MeshError("surface_mesh needs at least 2 samples per axis")
    u, v, w = _grid_params(res, m.periodic_u)
    U, Vv, W = np.meshgrid(u, v, w, indexing="ij")
    X = evaluate(m.open_lattice(), m.knots, U, Vv, W)
    idx = np.arange(ru * rv * rw).reshape(ru, rv, rw)
    quads = []

    def face(A, flip):  # A: (a, b) grid of vertex ids on one boundary face
        q = np.stack([A[:-1, :-1], A[1:, :-1], A[1:, 1:], A[:-1, 1:]], -1).reshape(-1, 4)
        quads.append(q[:, ::-1] if flip else q)

    if m.periodic_u:
        idx_w = np.concatenate([idx, idx[:1]], 0)  # close the ring
    else:
        idx_w = idx
        face(idx[0], False)
        face(idx[-1], True)
    face(idx_w[:, 0, :], True)
    face(idx_w[:, -1, :], False)
    face(idx_w[:, :, 0], False)
    face(idx_w[:, :, -1], True)
    Q = np.concatenate(quads)
    F = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]]).astype(np.int64)
    V = X.reshape(-1, 3)
    # orientation: outward = positive volume
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    if vol < 0:
        F = F[:, ::-1].copy()
    return V, F


def sample_points(m: Muscle, n: int, *, seed: int = 0) -> np.ndarray:
    """``(n, 3)`` points of the solid at uniform random parameters (fixed seed)."""
    rng = np.random.default_rng(seed)
    u, v, w = rng.random((3, n))
    if m.periodic_u:
        u = u * (1 - 1e-12)
    return evaluate(m.open_lattice(), m.knots, u, v, w)


def inside(m: Muscle, P, *, res=(32, 8, 4)) -> np.ndarray:
    """``(k,)`` bool: points inside the solid (winding number of :func:`surface_mesh`)."""
    V, F = surface_mesh(m, res)
    return _wn(V, F, np.asarray(P, np.float64).reshape(-1, 3)) > 0.5


def mirror_muscle(m: Muscle, name: str, side: str) -> Muscle:
    return dataclasses.replace(m, name=name, side=side, lattice=m.lattice * _REF)


def symmetry_error(muscles: list[Muscle]) -> float:
    """Largest control-point distance between each muscle and the mirror image of its
    partner (itself, reversed along its crossing axis, for midline muscles)."""
    by = {m.name: m for m in muscles}
    err = 0.0
    for m in muscles:
        if m.side == "left":
            o = by.get(m.name[: -len("_left")] + "_right")
            if o is None:
                return float("inf")
            e = np.abs(o.lattice - m.lattice * _REF).max()
        elif m.side == "midline":
            e = min(np.abs(_mirror_reindex(m.lattice, ax) * _REF - m.lattice).max()
                    for ax in ("u", "v"))
        else:
            continue
        err = max(err, float(e))
    return err


def _mirror_reindex(L, axis):
    return L[::-1] if axis == "u" else L[:, ::-1]


# ------------------------------------------------------------------ soft-tissue layer
@dataclasses.dataclass
class SkinLayer:
    """Skin with per-vertex outward normals and (lazily computed) soft-tissue thickness.

    Attributes
    ----------
    V : (n, 3), F : (m, 3) the skin; N : (n, 3) unit outward normals
    T : (n,) thickness (m), NaN where not computed yet (see :meth:`thickness`)
    outer : (m,) bool faces that see the outside (not the mouth bag / eye pockets)
    bones : list of (V, F)
    """

    V: np.ndarray
    F: np.ndarray
    N: np.ndarray
    T: np.ndarray
    outer: np.ndarray
    bones: list
    max_depth: float = 0.035
    step: float = 1.5e-3
    n_bisect: int = 6
    eps: float = 2e-4

    def thickness(self, vids) -> np.ndarray:
        """Thickness of skin vertices ``vids``: march inward along ``-n`` in steps of
        ``step`` until the point leaves the flesh (:func:`flesh_mask`: out of the skin,
        e.g. into the mouth bag, or into a bone, or nearer than ``0.6 step`` to a bone),
        then bisect the last step. So ``t`` is the depth to ~1 mm off the bone."""
        vids = np.unique(np.asarray(vids, np.int64))
        todo = vids[np.isnan(self.T[vids])]
        if len(todo):
            self.T[todo] = _march(self.V[todo], self.N[todo], (self.V, self.F), self.bones,
                                  self.max_depth, self.step, self.n_bisect, self.eps)
        return self.T

    def project(self, P, *, outer_only: bool = True):
        """Nearest skin points ``S``, interpolated normals and thicknesses of ``P (k, 3)``."""
        F = self.F[self.outer] if outer_only else self.F
        P = np.ascontiguousarray(np.asarray(P, np.float64).reshape(-1, 3))
        _, fi, S = geometry.closest_points(self.V, F, P)
        tri = F[np.asarray(fi)]
        S = np.asarray(S)
        B = np.clip(_bary(S, self.V[tri]), 0, 1)
        B /= B.sum(1, keepdims=True)
        N = np.einsum("ij,ijk->ik", B, self.N[tri])
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        T = self.thickness(tri.ravel())
        T = np.einsum("ij,ij->i", B, T[tri])
        return S, N, T


def _march(V0, N0, skin, bones, max_depth, step, n_bisect, eps):
    ks = np.arange(1, int(round(max_depth / step)) + 1) * step
    P = V0[:, None, :] - ks[None, :, None] * N0[:, None, :]
    ok = flesh_mask(P.reshape(-1, 3), skin, bones, bone_clearance=0.6 * step).reshape(len(V0), len(ks))
    bad = ~ok
    first = np.where(bad.any(1), bad.argmax(1), len(ks))
    lo = np.where(first > 0, ks[np.maximum(first - 1, 0)], eps)
    hi = np.where(first < len(ks), ks[np.minimum(first, len(ks) - 1)], max_depth)
    todo = first < len(ks)
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        okm = flesh_mask((V0 - mid[:, None] * N0)[todo], skin, bones, bone_clearance=0.6 * step)
        lo_t, hi_t = lo[todo], hi[todo]
        lo[todo] = np.where(okm, mid[todo], lo_t)
        hi[todo] = np.where(okm, hi_t, mid[todo])
    return np.where(todo, lo, max_depth)


def _bary(P, Tri):
    a, b, c = Tri[:, 0], Tri[:, 1], Tri[:, 2]
    v0, v1, v2 = b - a, c - a, P - a
    d00 = np.einsum("ij,ij->i", v0, v0); d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1); d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1 - v - w, v, w], 1)


def flesh_mask(P, skin, bones, *, bone_clearance: float = 0.0) -> np.ndarray:
    """``(k,)`` bool: inside the skin (winding > 0.5), outside every bone, and (if
    ``bone_clearance > 0``) at least that far from every bone surface (so a march cannot
    step over a thin bone wall into a sinus)."""
    P = np.ascontiguousarray(P, np.float64)
    ok = _wn(skin[0], skin[1], P) > 0.5
    for BV, BF in bones:
        ok &= _wn(BV, BF, P) < 0.5
        if bone_clearance > 0 and ok.any():
            d = geometry.closest_points(BV, BF, P[ok])[0]
            ok[np.flatnonzero(ok)[d < bone_clearance]] = False
    return ok


def outer_faces(V, F, *, dists=(0.002, 0.005, 0.01, 0.02, 0.04, 0.08)) -> np.ndarray:
    """(m,) bool: faces whose outward normal ray does not re-enter the skin volume
    (tested at a few distances with the winding number). False for the walls of the
    mouth bag, eye pockets and nostrils (their normals point across a cavity)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    c = V[F].mean(1)
    P = c[:, None, :] + np.asarray(dists)[None, :, None] * fn[:, None, :]
    w = _wn(V, F, P.reshape(-1, 3)).reshape(len(F), len(dists))
    return ~(w > 0.5).any(1)


def skin_layer(skin_V, skin_F, bones, **kw) -> SkinLayer:
    """A :class:`SkinLayer` of the closed skin ``skin_V (n, 3)``, ``skin_F (m, 3)`` over
    ``bones`` (list of (V, F)); thickness is computed lazily (keywords: ``max_depth``,
    ``step``, ``n_bisect``, ``eps``)."""
    V = np.asarray(skin_V, np.float64)
    F = np.asarray(skin_F, np.int64)
    if len(V) == 0 or len(F) == 0:
        raise MeshError("empty skin")
    bones = [(np.asarray(a, np.float64), np.asarray(b, np.int64)) for a, b in bones]
    return SkinLayer(V=V, F=F, N=_vertex_normals(V, F), T=np.full(len(V), np.nan),
                     outer=outer_faces(V, F), bones=bones, **kw)


def _ring_mean(x, F, n):
    s = np.zeros(n); c = np.zeros(n)
    for a, b in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
        np.add.at(s, F[:, a], x[F[:, b]])
        np.add.at(c, F[:, a], 1)
    return np.where(c > 0, (s + x) / (c + 1), x)


# ------------------------------------------------------------------ table points
def landmark_points(landmarks: dict) -> dict:
    """Name -> (3,) from a landmarks dict (positions or ``{"position": ...}``), plus the
    derived ``eye_centre_left`` / ``eye_centre_right`` (mean of the eye corners)."""
    out = {}
    for k, v in landmarks.items():
        if isinstance(v, dict):
            v = v.get("position")
        if v is not None and len(v) == 3:
            out[k] = np.asarray(v, np.float64)
    for s in ("left", "right"):
        a, b = out.get(f"eye_inner_{s}"), out.get(f"eye_outer_{s}")
        if a is not None and b is not None:
            out[f"eye_centre_{s}"] = 0.5 * (a + b)
    return out


def _anchor(a: dict, lms: dict) -> np.ndarray:
    refs = a["ref"] if isinstance(a["ref"], list) else [a["ref"]]
    for r in refs:
        if r not in lms:
            raise MeshError(f"muscle table refers to landmark {r!r}, which is not given")
    p = np.mean([lms[r] for r in refs], axis=0)
    return p + 1e-3 * np.asarray(a.get("offset_mm", (0, 0, 0)), np.float64)


def locate_bone_landmarks(table: dict, landmarks: dict, cranium, jaw) -> dict:
    """Bone landmark name -> (3,) point on its bone (the table's guess moved to the
    nearest bone point; left-side names, midline ones snapped to z = 0).

    Parameters
    ----------
    table : the muscles.json dict
    landmarks : skin landmark name -> (3,) (or ``{"position": ...}``)
    cranium, jaw : (V, F) meshes
    """
    lms = landmark_points(landmarks)
    bones = {"cranium": cranium, "jaw": jaw}
    out = {}
    for name in sorted(table["bone_landmarks"]):
        d = table["bone_landmarks"][name]
        BV, BF = bones[d["bone"]]
        g = _anchor(d["guess"], lms)
        _, _, S = geometry.closest_points(BV, BF, g[None])
        p = np.asarray(S)[0].copy()
        if d.get("midline"):
            p[2] = 0.0
        out[name] = p
    return out


# ------------------------------------------------------------------ building
def _resample(path: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    if s[-1] <= 0:
        raise MeshError("muscle centre line has zero length")
    t = np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, path[:, k]) for k in range(3)], 1)


def _end_point(e: dict, lms, bone_lms, layer):
    if "bone_landmark" in e:
        if e["bone_landmark"] not in bone_lms:
            raise MeshError(f"bone landmark {e['bone_landmark']!r} is not given")
        return bone_lms[e["bone_landmark"]]
    if "skin" in e:
        return layer.project(_anchor(e["skin"], lms)[None])[0][0]
    return None


def _layer_points(layer, P, f, half, outer_only=True, n_w=2):
    """Project ``P (k, 3)`` to depth fraction ``f (k,)``; thickness layers ``(k, n_w, 3)``
    (deep first)."""
    S, N, T = layer.project(P, outer_only=outer_only)
    f = np.broadcast_to(np.asarray(f, float), (len(S),))
    c = f * T
    h = np.minimum(half, 0.8 * np.minimum(f, 1 - f) * T)
    s = np.linspace(-1, 1, n_w)  # -1 deep, +1 superficial
    return S[:, None, :] - (c[:, None] - s[None, :] * h[:, None])[..., None] * N[:, None, :], N


def _build_one(d: dict, lms: dict, bone_lms: dict, layer: SkinLayer, nv: int, nw: int,
               deg, n_repair: int = 5) -> tuple[np.ndarray, bool]:
    shape = d["shape"]
    nu = int(d.get("n_u", 6))
    f0, f1 = d.get("depth_fraction", (0.5, 0.5))
    half = 0.5e-3 * float(d["thickness_mm"])
    w0, w1 = 1e-3 * float(d["width_mm"]), 1e-3 * float(d.get("insertion_width_mm", d["width_mm"]))
    outer_only = not d.get("any_surface", False)
    if shape == "sphincter" and "ring" in d:
        r = d["ring"]
        c = _anchor(r["centre"], lms) + 1e-3 * np.asarray(r.get("offset_mm", (0, 0, 0)))
        a, b = 1e-3 * np.asarray(r["radii_mm"], float)
        e1, e2 = np.asarray(r["axis_1"], float), np.asarray(r["axis_2"], float)
        th = 2 * np.pi * np.arange(nu) / nu
        C = c + a * np.cos(th)[:, None] * e1 + b * np.sin(th)[:, None] * e2
        # radial (width) direction in the ring plane
        R = np.cos(th)[:, None] * e1 * b + np.sin(th)[:, None] * e2 * a
        R /= np.linalg.norm(R, axis=1, keepdims=True)
        fu = np.full(nu, f0)
        periodic = True
        wid = np.full(nu, w0)
    else:
        o = _end_point(d["origin"], lms, bone_lms, layer)
        i = _end_point(d["insertion"], lms, bone_lms, layer)
        via = [_anchor(a, lms) for a in d.get("via", [])]
        pts = [p for p in [o] + via + [i] if p is not None]
        if len(pts) < 2:
            raise MeshError(f"muscle {d['name']}: needs two end points or via points")
        C = _resample(np.asarray(pts), nu)
        periodic = False
        fu = np.linspace(f0, f1, nu)
        wid = np.linspace(w0, w1, nu)
        if shape == "fan":  # fans spread fast near the wide end
            s = np.linspace(0, 1, nu)
            wid = w1 + (w0 - w1) * (1 - s) ** 0.7
        R = None
    # stations on the layer, their tangent / normal frames
    S, N, _ = layer.project(C, outer_only=outer_only)
    if periodic:
        Tn = np.roll(S, -1, 0) - np.roll(S, 1, 0)
    else:
        Tn = np.gradient(S, axis=0)
    Tn /= np.linalg.norm(Tn, axis=1, keepdims=True)
    Bn = np.cross(N, Tn)
    Bn /= np.linalg.norm(Bn, axis=1, keepdims=True)
    if R is not None:  # keep the ring's width radial, in the tangent plane
        Bn = R - np.einsum("ij,ij->i", R, N)[:, None] * N
        Bn /= np.linalg.norm(Bn, axis=1, keepdims=True)
    sv = np.linspace(-0.5, 0.5, nv)
    skin, bones = (layer.V, layer.F), layer.bones
    scale = np.ones(nu)  # per-station shrink of thickness and width (repair loop)
    rng = np.random.default_rng(0)
    knots = [bspline.periodic_knots(nu, deg[0]) if periodic else bspline.clamped_knots(nu, deg[0]),
             bspline.clamped_knots(nv, deg[1]), bspline.clamped_knots(nw, deg[2])]
    # station of each parameter: nearest Greville abscissa
    gre = (np.arange(nu) / nu) if periodic else np.array(
        [knots[0][i + 1:i + deg[0] + 1].mean() for i in range(nu)])
    for _ in range(n_repair + 1):
        P = S[:, None, :] + (sv[None, :, None] * (wid * np.sqrt(scale))[:, None, None]) * Bn[:, None, :]
        L, _ = _layer_points(layer, P.reshape(-1, 3), np.repeat(fu, nv),
                             np.repeat(half * scale, nv), outer_only, nw)
        L = L.reshape(nu, nv, nw, 3)
        u, v, w = rng.random((3, 400))
        u *= 1 - 1e-9
        Lo = bspline.wrap(L, deg[0], 0) if periodic else L
        X = bspline.evaluate(Lo, knots, u, v, w)
        bad = ~flesh_mask(X, skin, bones)
        if not bad.any():
            break
        d = np.abs(u[bad][:, None] - gre[None, :])
        if periodic:
            d = np.minimum(d, 1 - d)
        hit = np.unique(d.argmin(1))
        scale[hit] *= 0.6
    return L.reshape(nu, nv, nw, 3), periodic


def _symmetrize_midline(L: np.ndarray, axis: str) -> np.ndarray:
    """Average with the mirror image (reversed along ``axis``). IEEE addition commutes and
    ``a - b == -(b - a)``, so the two halves are exact mirror images; the middle row (odd
    count) lands on z = 0 exactly."""
    L = 0.5 * (L + _mirror_reindex(L, axis) * _REF)
    n = L.shape[0] if axis == "u" else L.shape[1]
    if n % 2:
        if axis == "u":
            L[n // 2, ..., 2] = 0.0
        else:
            L[:, n // 2, ..., 2] = 0.0
    return L


def build_muscles(table: dict, skin_V, skin_F, cranium, jaw, landmarks: dict,
                  bone_landmarks: dict, *, layer: SkinLayer | None = None) -> list[Muscle]:
    """All muscles of ``table`` as B-spline solids (left, right, midline).

    Parameters
    ----------
    table : the muscles.json dict
    skin_V : (n, 3) float64, skin_F : (m, 3) int64 the closed template skin
    cranium, jaw : (V, F) bone meshes
    landmarks : skin landmark name -> (3,)
    bone_landmarks : bone landmark name -> (3,) (:func:`locate_bone_landmarks`)
    layer : a precomputed :func:`skin_layer` (optional)

    Returns
    -------
    list of Muscle, table order; each paired entry as ``_left`` then ``_right``
    """
    if layer is None:
        layer = skin_layer(skin_V, skin_F, [cranium, jaw])
    lms = landmark_points(landmarks)
    lat = table.get("lattice", {})
    deg = tuple(int(x) for x in lat.get("degree", (3, 2, 1)))
    nv, nw = int(lat.get("n_v", 4)), int(lat.get("n_w", 2))
    out, seen = [], set()
    for d in table["muscles"]:
        if d["name"] in seen:
            raise MeshError(f"muscle {d['name']!r} is listed twice")
        seen.add(d["name"])
        L, periodic = _build_one(d, lms, bone_lms=bone_landmarks, layer=layer, nv=nv, nw=nw, deg=deg)
        if L.shape[0] < deg[0] + 1:
            raise MeshError(f"muscle {d['name']}: n_u={L.shape[0]} too small for degree {deg[0]}")
        if not np.isfinite(L).all():
            raise MeshError(f"muscle {d['name']}: non-finite control points")
        if d.get("paired", True):
            m = Muscle(d["name"] + "_left", "left", d["shape"], L, deg, periodic, d["name"])
            out += [m, mirror_muscle(m, d["name"] + "_right", "right")]
        else:
            L = _symmetrize_midline(L, d.get("symmetry_axis", "v"))
            out.append(Muscle(d["name"], "midline", d["shape"], L, deg, periodic, d["name"]))
    return out


# ------------------------------------------------------------------ checks
def inside_fractions(muscles, skin_V, skin_F, bones, *, n: int = 2000, res=(24, 6, 3),
                     seed: int = 0) -> dict:
    """Per muscle: fraction of random samples and of surface-mesh vertices inside the skin
    (winding > 0.5) and outside every bone (winding < 0.5)."""
    wn = _wn
    out = {}
    for m in muscles:
        P = sample_points(m, n, seed=seed)
        SV, _ = surface_mesh(m, res)
        r = {}
        for key, X in (("samples", P), ("surface", SV)):
            ok = wn(skin_V, skin_F, X) > 0.5
            ins = ok.copy()
            for BV, BF in bones:
                ok &= wn(BV, BF, X) < 0.5
            r[key] = float(ok.mean())
            r[key + "_in_skin"] = float(ins.mean())
        out[m.name] = r
    return out
