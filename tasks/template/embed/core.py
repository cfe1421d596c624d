"""Muscle embedding in the flesh tets: per tet, the muscles occupying it
(volume fraction) and their fibre directions; and the binding of the skin vertices to the
tets' boundary, so a tet displacement field moves the template skin.

Pure core: arrays in, arrays out.

Method (:func:`embed_muscles`)
------------------------------
Each B-spline solid is sampled on a regular grid of cell-centred parameters
``(u, v, w)`` whose spacing is about ``spacing`` metres in space along each parametric
axis (per-muscle counts from the lengths of the lattice's parameter lines). Each sample
carries its volume ``|det dX/d(u,v,w)| du dv dw`` (midpoint rule) and its fibre
direction ``dX/du / |dX/du|`` (the parametric axis along the fibre,
:func:`tasks.template.muscles.core.fibre_direction`). Samples are located in the tets
(barycentric test over the nearest tet centroids); per (tet, muscle) the volume is
summed and the fibre directions are volume-averaged (sign-aligned first: a fibre is an
axis, not a vector). ``weight = muscle volume in the tet / tet volume`` (clipped to 1).
Samples outside every tet (in a bone, outside the skin, in a cavity) are dropped and
counted. Each tet keeps its ``max_per_tet`` heaviest muscles.

Mirror symmetry
---------------
The muscles are exactly mirrored and every side is sampled with the same parameter grid.
When the tets are exactly mirror symmetric (``tet_mirror`` from template_tets: the Z >= 0
half meshed and mirrored), the per-(tet, muscle) volumes and fibre sums are averaged
with those of the mirror tet and mirror muscle (fibre z component negated, sign-aligned),
so weights are exactly equal and fibres exactly mirrored on mirror tets (the raw
sampling differs only where samples fall on shared faces; that difference is reported);
the skin binding is made exactly mirrored too (:func:`mirror_binding`). Without a tet
mirror map the embedding is symmetric up to the tets' asymmetry (reported per left/right
pair as the relative difference of embedded volumes).
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_tets
from anatomorph.tasks.tetmesh import tet_volumes
from anatomorph.tasks.template.muscles import bspline
from anatomorph.tasks.template.muscles.core import Muscle

__all__ = ["muscles_from_json", "sample_muscle", "locate_points", "embed_muscles",
           "bind_surface", "muscle_mirror", "mirror_binding"]

_MZ = np.array([1.0, 1.0, -1.0])


def muscle_mirror(names) -> np.ndarray:
    """Index of each muscle's mirror image: ``*_left`` <-> ``*_right``, others themselves."""
    idx = {n: i for i, n in enumerate(names)}
    out = np.arange(len(names))
    for i, n in enumerate(names):
        for a, b in (("_left", "_right"), ("_right", "_left")):
            if n.endswith(a) and n[: -len(a)] + b in idx:
                out[i] = idx[n[: -len(a)] + b]
    return out


def _symmetrize_entries(T_, M_, V_, Fv, tet_mirror, mmap, nm):
    """Average the (tet, muscle) entries with those of (mirror tet, mirror muscle):
    volumes and sign-aligned, z-negated fibre sums. Returns (T, M, V, F, max mismatch
    volume mismatch before, per entry, in m^3)."""
    key = T_ * nm + M_
    mkey = tet_mirror[T_] * nm + mmap[M_]
    allk = np.union1d(key, mkey)
    ia = np.searchsorted(allk, key)
    ib = np.searchsorted(allk, mkey)
    v_own = np.zeros(len(allk)); v_mir = np.zeros(len(allk))
    f_own = np.zeros((len(allk), 3)); f_mir = np.zeros((len(allk), 3))
    v_own[ia] = V_; f_own[ia] = Fv
    v_mir[ib] = V_; f_mir[ib] = Fv * _MZ
    s = np.where(np.einsum("ij,ij->i", f_own, f_mir) < 0, -1.0, 1.0)
    return (allk // nm, allk % nm, 0.5 * (v_own + v_mir), 0.5 * (f_own + s[:, None] * f_mir),
            np.abs(v_own - v_mir))


def muscles_from_json(obj: dict) -> list[Muscle]:
    """The :class:`Muscle` list of a ``template_muscles`` ``muscles`` artifact."""
    out = []
    for d in obj["muscles"]:
        L = np.asarray(d["control_points"], np.float64)
        if L.ndim != 4 or L.shape[3] != 3:
            raise MeshError(f"muscle {d.get('name')}: control points must be (nu, nv, nw, 3)")
        out.append(Muscle(name=d["name"], side=d["side"], shape=d["shape"], lattice=L,
                          degree=tuple(int(x) for x in d["degree"]),
                          periodic_u=bool(d["periodic_u"]), table=d.get("table", d["name"])))
    return out


def _axis_length(L, axis):
    d = np.linalg.norm(np.diff(L, axis=axis), axis=-1)
    return float(d.sum(axis=axis).max())


def sample_muscle(m: Muscle, *, spacing: float = 1e-3, max_per_axis=(400, 120, 24)):
    """Cell-centred parameter-grid samples of a muscle.

    Returns
    -------
    P : (s, 3) points; vol : (s,) sample volumes (m^3); fib : (s, 3) unit fibre directions
    """
    L = m.open_lattice()
    lens = [_axis_length(L, a) for a in range(3)]
    if m.periodic_u:
        lens[0] += float(np.linalg.norm(L[0] - L[-1], axis=-1).max())
    n = [int(np.clip(np.ceil(l / spacing), 2, mx)) for l, mx in zip(lens, max_per_axis)]
    u, v, w = ((np.arange(k) + 0.5) / k for k in n)
    kn = m.knots
    Bu, Bv, Bw = (bspline.basis(kn[a], L.shape[a], t) for a, t in enumerate((u, v, w)))
    Du, Dv, Dw = (bspline.basis_deriv(kn[a], L.shape[a], t) for a, t in enumerate((u, v, w)))
    P = np.einsum("ai,bj,ck,ijkd->abcd", Bu, Bv, Bw, L, optimize=True)
    Xu = np.einsum("ai,bj,ck,ijkd->abcd", Du, Bv, Bw, L, optimize=True)
    Xv = np.einsum("ai,bj,ck,ijkd->abcd", Bu, Dv, Bw, L, optimize=True)
    Xw = np.einsum("ai,bj,ck,ijkd->abcd", Bu, Bv, Dw, L, optimize=True)
    det = np.einsum("...i,...i->...", Xu, np.cross(Xv, Xw))
    vol = np.abs(det) / (n[0] * n[1] * n[2])
    nu = np.linalg.norm(Xu, axis=-1, keepdims=True)
    fib = Xu / np.maximum(nu, 1e-300)
    return P.reshape(-1, 3), vol.ravel(), fib.reshape(-1, 3)


def locate_points(TV, TT, P, *, k: int = 16, tol: float = 1e-9, tree=None):
    """The tet containing each point (or -1).

    Parameters
    ----------
    TV : (n, 3); TT : (t, 4); P : (p, 3); k : candidates (nearest tet centroids)

    Returns
    -------
    tet : (p,) int64 (-1 outside every candidate)
    """
    from scipy.spatial import cKDTree

    P = np.asarray(P, np.float64)
    if len(P) == 0:
        return np.zeros(0, np.int64)
    if tree is None:
        tree = cKDTree(TV[TT].mean(1))
    k = min(k, len(TT))
    out = -np.ones(len(P), np.int64)
    chunk = 20000
    for s in range(0, len(P), chunk):
        Q = P[s:s + chunk]
        _, cand = tree.query(Q, k=k)
        cand = cand.reshape(len(Q), k)
        A = TV[TT[cand]]  # q k 4 3
        D = np.stack([A[..., 1, :] - A[..., 0, :], A[..., 2, :] - A[..., 0, :],
                      A[..., 3, :] - A[..., 0, :]], axis=-1)
        l = np.linalg.solve(D, (Q[:, None, :] - A[..., 0, :])[..., None])[..., 0]
        b = np.concatenate([1 - l.sum(-1, keepdims=True), l], axis=-1).min(-1)
        best = np.argmax(b, axis=1)
        ok = b[np.arange(len(Q)), best] >= -tol
        out[s:s + chunk] = np.where(ok, cand[np.arange(len(Q)), best], -1)
    return out


def embed_muscles(TV, TT, muscles: list[Muscle], *, spacing: float = 1e-3,
                  max_per_tet: int = 2, tet_mirror=None):
    """Per-tet muscle ids, volume fractions and fibre directions.

    Parameters
    ----------
    TV : (n, 3) float64; TT : (t, 4) int64 (positive volumes); muscles : list of Muscle
    spacing : sample spacing (m); max_per_tet : muscle slots per tet (``K``)
    tet_mirror : (t,) int64, optional, the mirror image of each tet (exactly symmetric
        tets): the result is then made exactly symmetric (weights equal, fibres mirrored
        on mirror tets, for mirror muscles ``*_left`` <-> ``*_right``); ``stats`` gains
        ``"_mirror"`` with the volume / weight mismatch before symmetrizing

    Returns
    -------
    arrays : dict with ``muscle_id`` (t, K) int64 (-1 none, index into ``names``),
        ``weight`` (t, K) float64 volume fraction, ``fibre`` (t, K, 3) unit (zero where
        none), ``tet_muscle_volume`` (t,) total muscle volume fraction (clipped sum)
    stats : dict name -> {"tets", "samples", "inside_frac", "volume_m3",
        "embedded_volume_m3"}
    """
    TV, TT = validate_tets(TV, TT, name="template tets", positive=True)
    from scipy.spatial import cKDTree

    tvol = tet_volumes(TV, TT)
    tree = cKDTree(TV[TT].mean(1))
    t = len(TT)
    rows_t, rows_m, rows_v, rows_f = [], [], [], []
    stats = {}
    for mi, m in enumerate(muscles):
        P, vol, fib = sample_muscle(m, spacing=spacing)
        tet = locate_points(TV, TT, P, tree=tree)
        ok = tet >= 0
        # fibre axis sign: align with the muscle's mean fibre direction
        ref = fib[ok].sum(0) if ok.any() else np.ones(3)
        s = np.where(fib @ ref < 0, -1.0, 1.0)
        tt = tet[ok]
        ut, inv = np.unique(tt, return_inverse=True)
        v_sum = np.bincount(inv, weights=vol[ok], minlength=len(ut))
        f_sum = np.stack([np.bincount(inv, weights=(vol * s * fib[:, j])[ok], minlength=len(ut))
                          for j in range(3)], 1)
        rows_t.append(ut); rows_m.append(np.full(len(ut), mi)); rows_v.append(v_sum); rows_f.append(f_sum)
        stats[m.name] = {"tets": int(len(ut)), "samples": int(len(P)),
                         "inside_frac": float(vol[ok].sum() / max(vol.sum(), 1e-300)),
                         "volume_m3": float(vol.sum()), "embedded_volume_m3": float(vol[ok].sum())}
    K = int(max_per_tet)
    mid = -np.ones((t, K), np.int64)
    wgt = np.zeros((t, K))
    fibre = np.zeros((t, K, 3))
    total = np.zeros(t)
    mmap = muscle_mirror([m.name for m in muscles])
    if rows_t:
        T_ = np.concatenate(rows_t); M_ = np.concatenate(rows_m)
        V_ = np.concatenate(rows_v)
        Fv = np.concatenate(rows_f)
        if tet_mirror is not None:
            tet_mirror = np.asarray(tet_mirror, np.int64)
            if tet_mirror.shape != (t,):
                raise MeshError(f"tet_mirror has shape {tet_mirror.shape}, expected ({t},)")
            T_, M_, V_, Fv, mism = _symmetrize_entries(T_, M_, V_, Fv, tet_mirror, mmap,
                                                       len(muscles))
            wm = mism / tvol[T_]
            stats["_mirror"] = {"symmetrized": True,
                                "max_volume_mismatch_m3": float(mism.max()) if len(mism) else 0.0,
                                "max_weight_mismatch": float(wm.max()) if len(wm) else 0.0,
                                "entries_mismatched": int((wm > 1e-12).sum()),
                                "entries": int(len(wm))}
        W_ = V_ / tvol[T_]
        np.add.at(total, T_, W_)
        # heaviest first within each tet (ties by mirror pair, then muscle index: the
        # same choice on mirror tets)
        order = np.lexsort((M_, np.minimum(M_, mmap[M_]), -W_, T_))
        T_, M_, W_, Fv = T_[order], M_[order], W_[order], Fv[order]
        first = np.r_[0, np.flatnonzero(np.diff(T_)) + 1]
        rank = np.arange(len(T_)) - np.repeat(first, np.diff(np.r_[first, len(T_)]))
        sel = rank < K
        fn = Fv[sel] / np.maximum(np.linalg.norm(Fv[sel], axis=1, keepdims=True), 1e-300)
        mid[T_[sel], rank[sel]] = M_[sel]
        wgt[T_[sel], rank[sel]] = np.minimum(W_[sel], 1.0)
        fibre[T_[sel], rank[sel]] = fn
        # the kept slots of one tet together never exceed the tet
        ws = wgt.sum(1, keepdims=True)
        wgt = np.where(ws > 1.0, wgt / np.maximum(ws, 1e-300), wgt)
    arrays = {"muscle_id": mid, "weight": wgt, "fibre": fibre,
              "tet_muscle_volume": np.minimum(total, 1.0)}
    return arrays, stats


def bind_surface(TV, bface, V, *, VN=None, k: int = 24):
    """Bind surface vertices ``V`` to the nearest of the tet boundary faces ``bface``.

    Parameters
    ----------
    TV : (n, 3) tet nodes; bface : (f, 3) boundary faces (outward)
    V : (p, 3) points to bind (the skin vertices)
    VN : (p, 3) optional unit outward normals of the points: a point whose nearest face
        opposes its normal (the other lip, the other eyelid) is bound instead to the
        nearest of its ``k`` nearest faces (by centroid) whose normal agrees, when there
        is one

    Returns
    -------
    tri : (p, 3) int64 tet nodes; bary : (p, 3) float64 (rows sum to 1);
    dist : (p,) float64 distance to the bound face; n_flipped : int (rebound points)
    """
    from scipy.spatial import cKDTree

    from anatomorph.tasks.tetmesh import bind_points

    TV = np.asarray(TV, np.float64)
    bface = np.asarray(bface, np.int64)
    V = np.asarray(V, np.float64)
    fi, bary, dist = bind_points(TV, bface, V)
    n_re = 0
    if VN is not None and len(V):
        A, B, C = (TV[bface[:, i]] for i in range(3))
        n = np.cross(B - A, C - A)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        bad = np.flatnonzero(np.einsum("ij,ij->i", n[fi], VN) < 0)
        if len(bad):
            cen = (A + B + C) / 3
            _, cand = cKDTree(cen).query(V[bad], k=min(k, len(bface)))
            cand = cand.reshape(len(bad), -1)
            agree = np.einsum("pkj,pj->pk", n[cand], VN[bad]) > 0
            # distance from the point to each candidate's plane-projected, clamped point
            b = _tri_bary(A[cand], B[cand], C[cand], V[bad][:, None])
            Pc = (b[..., 0:1] * A[cand] + b[..., 1:2] * B[cand] + b[..., 2:3] * C[cand])
            dd = np.linalg.norm(Pc - V[bad][:, None], axis=-1)
            dd = np.where(agree, dd, np.inf)
            j = np.argmin(dd, axis=1)
            ok = np.isfinite(dd[np.arange(len(bad)), j])
            r = bad[ok]
            fi[r] = cand[ok, j[ok]]
            bary[r] = b[ok, j[ok]]
            dist[r] = dd[ok, j[ok]]
            n_re = int(ok.sum())
    return bface[fi], bary, dist, n_re


def mirror_binding(tri, bary, dist, V, TV, tmirror, bface=None, *, VN=None, k: int = 8):
    """Make a surface-to-tets binding exactly mirror symmetric.

    ``V`` must be exactly symmetric (:func:`anatomorph.tasks.tetmesh.exact_mirror_map`)
    and ``tmirror`` the tets' node mirror map. Each vertex at Z < 0 gets the mirrored
    binding of its mirror vertex (same barycentrics on the mirror nodes). Each vertex on
    Z = 0 is bound to the closest point of the edges of ``bface`` (the faces it may bind
    to) that lie on Z = 0 (of its own face when ``bface`` is None), so its displacement is
    that of the mirror plane (symmetric: no Z component); with unit normals ``VN``, only
    edges of faces whose normal agrees with the vertex's (the right lip, as
    :func:`bind_surface`) when there is one among the ``k`` nearest. Returns ``(tri, bary, dist,
    n_changed)``, or the input unchanged (n_changed = -1) when ``V`` is not symmetric.
    """
    from scipy.spatial import cKDTree

    from anatomorph.tasks.tetmesh import exact_mirror_map

    vmap = exact_mirror_map(V)
    if vmap is None:
        return tri, bary, dist, -1
    tri, bary, dist = tri.copy(), bary.copy(), dist.copy()
    tmirror = np.asarray(tmirror, np.int64)
    neg = np.flatnonzero((V[:, 2] < 0) & (vmap != np.arange(len(V))))
    src = vmap[neg]
    tri[neg] = tmirror[tri[src]]
    bary[neg] = bary[src]
    dist[neg] = dist[src]
    n = len(neg)
    mid = np.flatnonzero(vmap == np.arange(len(V)))
    faces = np.asarray(bface if bface is not None else tri[mid], np.int64)
    if len(mid) == 0 or len(faces) == 0:
        return tri, bary, dist, n
    onp = TV[faces, 2] == 0.0
    # the plane edges (i, j local slots) of every face
    cand_f, cand_a, cand_b = [], [], []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        sel = np.flatnonzero(onp[:, a] & onp[:, b])
        cand_f.append(sel); cand_a.append(np.full(len(sel), a)); cand_b.append(np.full(len(sel), b))
    cf, ca, cb = (np.concatenate(x) for x in (cand_f, cand_a, cand_b))
    if len(cf) == 0:
        return tri, bary, dist, n
    A = TV[faces[cf, ca]]
    Bq = TV[faces[cf, cb]]
    _, near = cKDTree(0.5 * (A + Bq)).query(V[mid], k=min(k, len(cf)))
    near = near.reshape(len(mid), -1)
    e = Bq[near] - A[near]  # (m, k, 3)
    tt = np.clip(np.einsum("mkj,mkj->mk", V[mid][:, None] - A[near], e)
                 / np.maximum(np.einsum("mkj,mkj->mk", e, e), 1e-300), 0.0, 1.0)
    d = np.linalg.norm(A[near] + tt[..., None] * e - V[mid][:, None], axis=2)
    if VN is not None:
        P0, P1, P2 = (TV[faces[cf, i]] for i in range(3))
        fn = np.cross(P1 - P0, P2 - P0)
        agree = np.einsum("mkj,mj->mk", fn[near], np.asarray(VN)[mid]) > 0
        d = np.where(agree.any(1, keepdims=True) & ~agree, np.inf, d)
    j = np.argmin(d, axis=1)
    r = np.arange(len(mid))
    c = near[r, j]
    nb = np.zeros((len(mid), 3))
    nb[r, ca[c]] = 1.0 - tt[r, j]
    nb[r, cb[c]] = tt[r, j]
    tri[mid] = faces[cf[c]]
    bary[mid] = nb
    dist[mid] = d[r, j]
    return tri, bary, dist, n + len(mid)


def _tri_bary(A, B, C, P):
    """Barycentrics of P projected on triangles ABC, clamped to the triangle (approximate
    closest point: clamp, then renormalise)."""
    e0, e1, ep = B - A, C - A, P - A
    d00 = np.einsum("...i,...i", e0, e0); d01 = np.einsum("...i,...i", e0, e1)
    d11 = np.einsum("...i,...i", e1, e1); d20 = np.einsum("...i,...i", ep, e0)
    d21 = np.einsum("...i,...i", ep, e1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    b = np.clip(np.stack([1 - v - w, v, w], -1), 0, None)
    return b / np.maximum(b.sum(-1, keepdims=True), 1e-300)
