"""Skin/part contact: whether two meshes intersect, and the separation of HM08's parts
from the skin.

HM08's eyeballs poke through their pockets and eyelids and the teeth's rims sink into the
gums; the flesh model needs them apart, so the skin is pushed out of the eyeballs and the
teeth out of the flesh, mirrored so the template stays exactly symmetric.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.geometry import boundary_loops
from anatomorph.tasks.template.skin.mirror import symmetrize
from anatomorph.tasks import geometry


def _seg_tri_hits(P0, P1, A, B, C, eps=1e-12):
    """Segment (P0, P1) x triangle (A, B, C), rows paired; strict interior crossings."""
    e1, e2 = B - A, C - A
    d = P1 - P0
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps * (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
                              * np.linalg.norm(d, axis=1) + 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = P0 - A
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, q)
    t = inv * np.einsum("ij,ij->i", e2, q)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def meshes_intersect(V1: np.ndarray, F1: np.ndarray, V2: np.ndarray, F2: np.ndarray, *,
                     chunk: int = 2_000_000) -> int:
    """Number of (edge, triangle) crossings between two triangle meshes.

    Two triangles of different meshes intersect (non-coplanar case) iff an edge of one
    crosses the other, so 0 means the surfaces do not intersect. Candidate pairs are
    pruned by bounding boxes.

    Parameters
    ----------
    V1, V2 : (n, 3) float64
    F1, F2 : (m, 3) int64

    Returns
    -------
    int
    """
    hits = 0
    for (Va, Fa, Vb, Fb) in ((V1, F1, V2, F2), (V2, F2, V1, F1)):
        E = np.unique(np.sort(np.concatenate([Fa[:, [0, 1]], Fa[:, [1, 2]], Fa[:, [2, 0]]]),
                              axis=1), axis=0)
        lo = np.minimum(Va[E[:, 0]], Va[E[:, 1]])
        hi = np.maximum(Va[E[:, 0]], Va[E[:, 1]])
        T = Vb[Fb]
        tlo, thi = T.min(axis=1), T.max(axis=1)
        # keep only elements inside the other mesh's box
        blo, bhi = tlo.min(axis=0), thi.max(axis=0)
        E = E[((hi >= blo) & (lo <= bhi)).all(axis=1)]
        lo = np.minimum(Va[E[:, 0]], Va[E[:, 1]])
        hi = np.maximum(Va[E[:, 0]], Va[E[:, 1]])
        if len(E) == 0:
            continue
        keepT = ((thi >= lo.min(axis=0)) & (tlo <= hi.max(axis=0))).all(axis=1)
        T, tlo, thi = T[keepT], tlo[keepT], thi[keepT]
        if len(T) == 0:
            continue
        step = max(1, chunk // len(T))
        for s in range(0, len(E), step):
            el, eh = lo[s:s + step], hi[s:s + step]
            ov = ((eh[:, None, :] >= tlo[None]) & (el[:, None, :] <= thi[None])).all(axis=2)
            ie, it = np.nonzero(ov)
            if len(ie) == 0:
                continue
            ee = E[s:s + step][ie]
            hits += int(_seg_tri_hits(Va[ee[:, 0]], Va[ee[:, 1]],
                                      T[it, 0], T[it, 1], T[it, 2]).sum())
    return hits


def separate_parts(V: np.ndarray, F: np.ndarray, mirror: np.ndarray, parts: dict, *,
                   margin: float = 3e-4, iters: int = 6) -> tuple[np.ndarray, dict, dict]:
    """Remove the skin/part penetrations HM08 has, keeping everything exactly symmetric.

    In HM08 the eyeballs poke through the eye pockets / eyelids (up to ~1.3 mm) and the
    teeth's open rims are sunk ~3-4 mm into the gums of the mouth bag. Each round:

    1. skin vertices inside a *closed* part (eyes, tongue; winding number > 1/2) or closer
       than ``margin`` to it are moved to the part's closest point plus ``margin`` along
       the part's outward normal (the eyelids and pocket then rest on a round eyeball);
    2. part vertices inside the flesh (winding number of the closed skin > 1/2) or closer
       than ``margin`` to the skin are moved to the skin's closest point plus ``margin``
       into the cavity (teeth rims flattened against the gums);
    3. skin and parts are symmetrized (:func:`symmetrize`).

    Parameters
    ----------
    V : (n, 3) float64
        Closed skin (outward faces); F : (m, 3) int64; mirror : (n,) int64.
    parts : dict name -> {"V", "F", "mirror", ...}
        ``eye_l`` / ``eye_r`` mirror into each other.
    margin : float
        Clearance in metres.
    iters : int
        Maximum rounds; stops early when no vertex moves.

    Returns
    -------
    V2 : (n, 3) float64
    parts2 : dict
        Same structure, new ``"V"``.
    info : dict
        Per part: vertices moved, skin vertices moved, rounds.
    """
    V = np.array(V, dtype=np.float64)
    P = {k: dict(p, V=np.array(p["V"], dtype=np.float64)) for k, p in parts.items()}
    closed = {k: len(boundary_loops(p["F"])) == 0 for k, p in P.items()}
    info = {k: {"part_vertices_moved": 0, "skin_vertices_moved": 0} for k in P}
    rounds = 0
    for rounds in range(1, iters + 1):
        moved = False
        for k, p in P.items():
            Vp, Fp = p["V"], p["F"]
            if closed[k]:
                lo, hi = Vp.min(0) - 4 * margin, Vp.max(0) + 4 * margin
                near = np.flatnonzero(((V >= lo) & (V <= hi)).all(axis=1))
                if len(near):
                    w = geometry.winding_number(Vp, Fp, V[near])
                    sd, _, Cp, Np = geometry.signed_distance(Vp, Fp, V[near], sign="pseudonormal", normals=True)
                    bad = (w > 0.5) | (np.abs(sd) < margin * (1 - 1e-6))
                    if bad.any():
                        Np = Np / np.linalg.norm(Np, axis=1, keepdims=True)
                        V[near[bad]] = Cp[bad] + margin * Np[bad]
                        info[k]["skin_vertices_moved"] += int(bad.sum())
                        moved = True
            w = geometry.winding_number(V, F, Vp)
            sd, _, Cs, Ns = geometry.signed_distance(V, F, Vp, sign="pseudonormal", normals=True)
            bad = (w > 0.5) | (np.abs(sd) < margin * (1 - 1e-6))
            if bad.any():
                Ns = Ns / np.linalg.norm(Ns, axis=1, keepdims=True)
                Vp = Vp.copy()
                Vp[bad] = Cs[bad] + margin * Ns[bad]
                p["V"] = Vp
                info[k]["part_vertices_moved"] += int(bad.sum())
                moved = True
        V = symmetrize(V, mirror)
        for k in ("teeth_upper", "teeth_lower", "tongue"):
            if k in P:
                P[k]["V"] = symmetrize(P[k]["V"], P[k]["mirror"])
        if "eye_l" in P and "eye_r" in P:
            nl = len(P["eye_l"]["V"])
            both = np.concatenate([P["eye_l"]["V"], P["eye_r"]["V"]])
            mb = np.concatenate([nl + P["eye_l"]["mirror"], P["eye_r"]["mirror"]])
            both = symmetrize(both, mb)
            P["eye_l"]["V"], P["eye_r"]["V"] = both[:nl], both[nl:]
        if not moved:
            break
    for k in info:
        info[k]["rounds"] = rounds
    return V, P, info
