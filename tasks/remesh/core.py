"""Remeshing of the morphed flesh (§9): open, re-tetrahedralize, close, relax.

Pure core: arrays in, arrays out.

The volume morph keeps the template's tet connectivity, so thin features (ears, lips,
eyelids) come out with inverted tets and slivers. The flesh is rebuilt from its surfaces:

1. **Open** (optional, :func:`open_flesh`): when the target's mouth / eyes are closed the
   lips or eyelids may touch, and the re-tetrahedralization (whose envelope lets the
   output boundary move by ``epsilon``) could fuse them. A quasistatic mass-spring system
   on the morphed tets (edge springs + tet altitude springs, :class:`Springs`, solved by
   local-global iterations, :func:`relax`) opens them: the jaw-bound nodes are rotated
   about the joint axis by a small angle (the cranium-bound nodes stay), and the springs
   inside an eyelid region may get shorter rest lengths (``shrink``).
2. **Re-tetrahedralize** (:func:`remesh`): the skin (the morphed skin, moved by the
   opening displacement carried from the tets) and the bones (cranium; jaw rotated) are
   meshed anew by :func:`tasks.template_tets.core.flesh_tets` (fTetWild, sliver peeling,
   boundary labels, skin and bone bindings). Labels and bindings come from that call:
   the skin keeps the template's topology, so ``skin_face`` / ``skin_bary`` are valid for
   the closed skin too.
3. **Close**: skin-bound nodes go to their bound point on the closed skin, jaw nodes
   are rotated back exactly, cranium nodes stay; every other node
   moves by the inverse opening displacement interpolated in the opened old tets.
4. **Relax** the interior with the boundary fixed (mass-spring, rest lengths of the new
   opened mesh, which fTetWild made well shaped).
   Tets that closing flattens or inverts (and slivers) on the boundary are peeled
   (:func:`peel_bad`), the boundary relabelled and rebound.
5. Per-tet data of the old tets (muscle ids, weights, fibres) is carried to each new tet
   from the old tet containing its centroid (nearest when none).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from tasks.errors import MeshError
from tasks.template_tets import core as tets_core

__all__ = ["Springs", "springs", "relax", "rotation_about", "locate_bary", "interpolate",
           "open_flesh", "RemeshResult", "remesh"]

_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


@dataclass
class Springs:
    """Linear difference operators of the springs: ``G @ X`` (m, 3) are the spring vectors
    (edge ``x_i - x_j``; altitude ``x_v - sum_k b_k x_k`` over the opposite face), ``L``
    (m,) rest lengths, ``w`` (m,) weights, ``edges`` (e, 2) the first ``e`` rows."""

    G: sp.csr_matrix
    L: np.ndarray
    w: np.ndarray
    edges: np.ndarray


def springs(TV, TT, *, altitude_weight: float = 1.0) -> Springs:
    """Edge and tet-altitude springs of ``(TV, TT)`` at rest in ``TV``. The altitude
    spring of vertex v joins v to its projection on the plane of the opposite face (the
    barycentric weights of that projection are fixed at rest)."""
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    n = len(TV)
    E = np.sort(TT[:, _EDGES].reshape(-1, 2), axis=1)
    E = np.unique(E, axis=0)
    ne = len(E)
    rows = [np.repeat(np.arange(ne), 2)]
    cols = [E.ravel()]
    vals = [np.tile([1.0, -1.0], ne)]
    Le = np.linalg.norm(TV[E[:, 0]] - TV[E[:, 1]], axis=1)
    # altitudes
    r0 = ne
    La = []
    for v in range(4):
        f = [k for k in range(4) if k != v]
        A, B, C = (TV[TT[:, k]] for k in f)
        P = TV[TT[:, v]]
        nrm = np.cross(B - A, C - A)
        nn = np.maximum(np.einsum("ij,ij->i", nrm, nrm), 1e-300)
        Q = P - (np.einsum("ij,ij->i", P - A, nrm) / nn)[:, None] * nrm  # projection
        # barycentrics of Q in ABC
        def area(X, Y, Z):
            return np.einsum("ij,ij->i", np.cross(Y - X, Z - X), nrm)
        bA, bB, bC = area(Q, B, C) / nn, area(A, Q, C) / nn, area(A, B, Q) / nn
        t = len(TT)
        rr = np.arange(t) + r0
        rows += [rr, rr, rr, rr]
        cols += [TT[:, v], TT[:, f[0]], TT[:, f[1]], TT[:, f[2]]]
        vals += [np.ones(t), -bA, -bB, -bC]
        La.append(np.linalg.norm(P - Q, axis=1))
        r0 += t
    G = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(r0, n))
    L = np.concatenate([Le] + La)
    w = np.concatenate([np.ones(ne), np.full(r0 - ne, float(altitude_weight))])
    # scale-free weights: springs of different lengths pull comparably
    # (lengths floored at a tenth of the median: a degenerate tet's zero altitude must not
    # get an unbounded weight)
    med = float(np.median(L)) if len(L) else 1.0
    w = w * (med / np.maximum(L, 0.1 * med)) ** 2
    return Springs(G=G, L=L, w=w, edges=E)


def relax(S: Springs, X0, fixed, *, L=None, iters: int = 30, tol: float = 1e-9):
    """Quasistatic equilibrium of the spring system with the nodes ``fixed`` (bool (n,))
    held at their ``X0`` positions: minimise ``sum w (|G x| - L)^2`` by local-global
    iterations (local: each spring's target vector ``L g / |g|``; global: one sparse
    factorised solve). Returns ``(X (n, 3), iterations)``."""
    from scipy.sparse.linalg import splu

    X = np.array(X0, np.float64)
    fixed = np.asarray(fixed, bool)
    free = ~fixed
    if not free.any():
        return X, 0
    L = S.L if L is None else np.asarray(L, np.float64)
    W = sp.diags(S.w)
    K = (S.G.T @ W @ S.G).tocsc()
    Kff = K[free][:, free].tocsc()
    Kfc = K[free][:, fixed]
    lu = splu(Kff + sp.identity(Kff.shape[0]) * 1e-12 * Kff.diagonal().mean())
    GtW = (S.G.T @ W).tocsr()
    base = Kfc @ X[fixed]
    it = 0
    for it in range(1, iters + 1):
        g = S.G @ X
        n = np.linalg.norm(g, axis=1, keepdims=True)
        d = np.where(n > 1e-300, g / np.maximum(n, 1e-300), 0.0) * L[:, None]
        rhs = (GtW @ d)[free] - base
        Xf = lu.solve(rhs)
        step = np.abs(Xf - X[free]).max()
        X[free] = Xf
        if step < tol:
            break
    return X, it


def rotation_about(P, point, axis, angle_rad) -> np.ndarray:
    """``P (k, 3)`` rotated by ``angle_rad`` about the line ``point + s axis`` (right-hand)."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(axis, np.float64)
    R = Rotation.from_rotvec(angle_rad * a / np.linalg.norm(a)).as_matrix()
    c = np.asarray(point, np.float64)
    return (np.asarray(P, np.float64) - c) @ R.T + c


def locate_bary(TV, TT, P, *, k: int = 16, clip: bool = True):
    """For every point: the tet containing it (else the candidate it is least outside of,
    among the ``k`` nearest tet centroids) and its barycentric coordinates (for a point
    outside every candidate: clipped to >= 0 and renormalised with ``clip``, i.e. the
    value at a point of that tet; else extrapolated). Returns ``(tet (p,), bary (p, 4),
    inside (p,) bool)``."""
    from scipy.spatial import cKDTree

    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    P = np.asarray(P, np.float64).reshape(-1, 3)
    tree = cKDTree(TV[TT].mean(1))
    k = min(k, len(TT))
    tet = np.zeros(len(P), np.int64)
    bary = np.zeros((len(P), 4))
    inside = np.zeros(len(P), bool)
    for s in range(0, len(P), 20000):
        Q = P[s:s + 20000]
        _, cand = tree.query(Q, k=k)
        cand = np.asarray(cand).reshape(len(Q), k)
        A = TV[TT[cand]]
        D = np.stack([A[..., 1, :] - A[..., 0, :], A[..., 2, :] - A[..., 0, :],
                      A[..., 3, :] - A[..., 0, :]], axis=-1)
        det = np.linalg.det(D)
        scale = np.abs(D).max(axis=(-1, -2)) ** 3
        degen = ~(np.abs(det) > 1e-12 * np.maximum(scale, 1e-300))
        D = np.where(degen[..., None, None], np.eye(3), D)
        l = np.linalg.solve(D, (Q[:, None, :] - A[..., 0, :])[..., None])[..., 0]
        b = np.concatenate([1 - l.sum(-1, keepdims=True), l], axis=-1)
        mb = np.where(degen, -np.inf, b.min(-1))
        best = np.argmax(mb, axis=1)
        r = np.arange(len(Q))
        tet[s:s + len(Q)] = cand[r, best]
        bary[s:s + len(Q)] = b[r, best]
        inside[s:s + len(Q)] = mb[r, best] >= -1e-9
    if clip and not inside.all():
        b = np.clip(bary[~inside], 0.0, None)
        bary[~inside] = b / np.maximum(b.sum(1, keepdims=True), 1e-300)
    return tet, bary, inside


def interpolate(TT, tet, bary, U) -> np.ndarray:
    """Per-point values ``sum_j bary[:, j] U[TT[tet, j]]``."""
    return np.einsum("pj,pj...->p...", bary, np.asarray(U)[np.asarray(TT)[tet]])


def open_flesh(TV, TT, *, fixed_nodes, moved_nodes, moved_to, shrink=None,
               altitude_weight: float = 1.0, iters: int = 30):
    """Quasistatic opening: ``moved_nodes`` go to ``moved_to``, ``fixed_nodes`` stay, the
    rest follows the springs (rest state ``TV``); ``shrink`` (e,) optional rest-length
    factors of the edge springs (eyelids: < 1 inside the eyelid region), in the order of
    ``springs(TV, TT).edges``. Returns ``(X (n, 3), Springs)``."""
    S = springs(TV, TT, altitude_weight=altitude_weight)
    X = np.array(TV, np.float64)
    fixed = np.zeros(len(TV), bool)
    fixed[np.asarray(fixed_nodes, np.int64)] = True
    mv = np.asarray(moved_nodes, np.int64)
    fixed[mv] = True
    X[mv] = moved_to
    L = S.L.copy()
    if shrink is not None:
        L[:len(S.edges)] *= np.asarray(shrink, np.float64)
    X, _ = relax(S, X, fixed, L=L, iters=iters)
    return X, S


def fusion_risk(SV, SF, gap: float) -> np.ndarray:
    """Skin vertices facing another part of the skin across less than ``gap`` of outside
    space (closed lips, eyelids): the point ``gap`` out along the vertex normal lies
    inside the closed skin again. Returns ``(n,) bool``."""
    SV = np.asarray(SV, np.float64)
    SF = np.asarray(SF, np.int64)
    n = np.cross(SV[SF[:, 1]] - SV[SF[:, 0]], SV[SF[:, 2]] - SV[SF[:, 0]])
    VN = np.zeros_like(SV)
    for i in range(3):
        np.add.at(VN, SF[:, i], n)
    VN /= np.maximum(np.linalg.norm(VN, axis=1, keepdims=True), 1e-300)
    return tets_core.winding(SV, SF, SV + gap * VN) > 0.5


def peel_bad(TV, TT, bad, *, max_passes: int = 6):
    """Remove the tets flagged ``bad`` (inverted or slivers) that touch the boundary with
    a face, keeping the boundary a manifold (:func:`tasks.template_tets.core.peel_flagged`,
    the rule of ``peel_slivers`` for any flag). Returns ``keep (t,) bool``."""
    return tets_core.peel_flagged(TV, TT, bad, max_passes=max_passes)


def _rebuild(TV, TT, surfaces, tol):
    """Drop unreferenced nodes, relabel the boundary, rebind skin / bone nodes."""
    used = np.zeros(len(TV), bool)
    used[TT.ravel()] = True
    remap = np.cumsum(used) - 1
    TV, TT = TV[used], remap[TT]
    BF, btet, _ = tets_core.boundary_faces(TT)
    label, D = tets_core.label_faces(TV, BF, surfaces, tol=tol)
    sn = np.unique(BF[label == tets_core.LABEL_SKIN].ravel())
    sf, sb, sd = tets_core.bind_points(*surfaces[0], TV[sn])
    bn, bid, bfc, bbar = [], [], [], []
    for i, (BV, BFb) in enumerate(surfaces[1:]):
        nodes = np.unique(BF[label == tets_core.LABEL_SKIN + 1 + i].ravel())
        f_, b_, _ = tets_core.bind_points(BV, BFb, TV[nodes])
        bn.append(nodes)
        bid.append(np.full(len(nodes), i, np.int64))
        bfc.append(f_)
        bbar.append(b_)
    info = tets_core.TetInfo(bface=BF, bface_tet=btet, bface_label=label, bface_dist=D,
                             skin_nodes=sn, skin_face=sf, skin_bary=sb, skin_dist=sd,
                             bone_nodes=np.concatenate(bn).astype(np.int64),
                             bone_id=np.concatenate(bid).astype(np.int64),
                             bone_face=np.concatenate(bfc).astype(np.int64),
                             bone_bary=np.concatenate(bbar),
                             tet_min_dihedral=tets_core.dihedral_angles(TV, TT).min(1))
    return TV, TT, info, used


@dataclass
class RemeshResult:
    """New flesh (closed state, canonical frame) and what was carried to it."""

    TV: np.ndarray
    TT: np.ndarray
    info: tets_core.TetInfo
    cell_data: dict
    TV_open: np.ndarray
    skin_open: np.ndarray
    jaw_open: np.ndarray
    report: dict = field(default_factory=dict)


def remesh(TV, TT, *, skin, cranium, jaw, cranium_nodes=(), jaw_nodes=(), joint=None,
           open_deg: float = 0.0, shrink=None, cell_data=None, edge_length_m: float = 0.007,
           epsilon_rel: float = 2e-3, num_opt_iter: int = 20, stop_energy: float = 10.0,
           min_dihedral_deg: float = 5.0, relax_iters: int = 30,
           num_threads: int = 1, open_mode: str = "auto") -> RemeshResult:
    """Rebuild the flesh tets (module docstring).

    Parameters
    ----------
    TV : (n, 3), TT : (t, 4) — the morphed flesh (canonical metres)
    skin : (V, F) the morphed closed skin; cranium, jaw : (V, F) closed bones
    cranium_nodes, jaw_nodes : nodes of ``TT`` on the cranium / jaw (opening constraints)
    joint : ``(point (3,), axis (3,))`` of the jaw hinge; the jaw opens by ``-open_deg``
        about ``axis`` (the template joint's rule: chin down and back)
    shrink : optional edge-spring rest-length factors (eyelids), see :func:`open_flesh`
    cell_data : {name: (t, ...) array} per old tet, carried to the new tets
    edge_length_m, epsilon_rel, num_opt_iter, stop_energy, min_dihedral_deg : fTetWild and
        sliver peeling (see :func:`tasks.template_tets.core.flesh_tets`)
    open_mode : ``"auto"`` opens only when some skin vertex faces skin across less than
        twice the fTetWild envelope (:func:`fusion_risk`: closed lips or eyelids that the
        remesh could fuse); ``"always"``; ``"never"``
    num_threads : fTetWild threads (1: deterministic output; with several threads
        fTetWild's result varies run to run, and was seen to come back empty once)
    """
    t = {}
    t0 = time.perf_counter()
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    SV, SF = (np.asarray(skin[0], np.float64), np.asarray(skin[1], np.int64))
    CV, CF = (np.asarray(cranium[0], np.float64), np.asarray(cranium[1], np.int64))
    JV, JF = (np.asarray(jaw[0], np.float64), np.asarray(jaw[1], np.int64))
    if len(TT) == 0:
        raise MeshError("the flesh has no tets")
    allV0 = np.vstack([SV, CV, JV])
    eps_abs = epsilon_rel * float(np.linalg.norm(allV0.max(0) - allV0.min(0)))
    risk = fusion_risk(SV, SF, 2.0 * eps_abs)
    opening = bool((open_deg != 0.0 and joint is not None and len(jaw_nodes)) or shrink is not None)
    if open_mode == "never" or (open_mode == "auto" and not risk.any()):
        opening = False
    ang = -np.deg2rad(open_deg)
    # 1. open
    if opening:
        jn = np.asarray(jaw_nodes, np.int64)
        if joint is not None and len(jn) and open_deg:
            to = rotation_about(TV[jn], joint[0], joint[1], ang)
            JVo = rotation_about(JV, joint[0], joint[1], ang)
        else:
            to, JVo = TV[jn], JV
        TVo, _ = open_flesh(TV, TT, fixed_nodes=np.setdiff1d(np.asarray(cranium_nodes, np.int64), jn),
                            moved_nodes=jn, moved_to=to, shrink=shrink, iters=relax_iters)
        U = TVo - TV
        st, sb, s_in = locate_bary(TV, TT, SV)
        SVo = SV + interpolate(TT, st, sb, U)
        if not np.isfinite(SVo).all():
            raise MeshError("opening the flesh gave non-finite skin positions")
    else:
        TVo, SVo, JVo, U = TV, SV, JV, np.zeros_like(TV)
        s_in = np.ones(len(SV), bool)
    t["open"] = time.perf_counter() - t0
    # 2. re-tetrahedralize the opened flesh
    t1 = time.perf_counter()
    allV = np.vstack([SVo, CV, JVo])
    diag = float(np.linalg.norm(allV.max(0) - allV.min(0)))
    eps = epsilon_rel
    for attempt in range(3):
        try:
            NV, NT, info = tets_core.flesh_tets((SVo, SF), [(CV, CF), (JVo, JF)],
                                                edge_length_rel=edge_length_m / diag,
                                                epsilon_rel=eps, stop_energy=stop_energy,
                                                num_opt_iter=num_opt_iter,
                                                min_dihedral_deg=min_dihedral_deg,
                                                num_threads=num_threads)
            break
        except MeshError:
            if attempt == 2:
                raise
            eps *= 0.8   # fTetWild gave nothing usable: retry with a tighter envelope
    t["tetwild"] = time.perf_counter() - t1
    # 3. close
    t2 = time.perf_counter()
    NVo = NV.copy()
    if opening:
        ot, ob, _ = locate_bary(TVo, TT, NVo)
        NVc = NVo - interpolate(TT, ot, ob, U)
    else:
        NVc = NVo.copy()
    # 3b. opened: skin nodes onto the closed skin by their binding (the opening moved the
    # skin non-rigidly), jaw nodes rotated back exactly (rigid: their tets keep their
    # shape); cranium nodes stay where fTetWild put them (within its envelope). Projecting
    # the cranium nodes or, without opening, the skin nodes exactly onto the input surface
    # was measured to flatten tets whose four nodes lie on it (HM08 head 1: 10 inverted).
    if opening:
        if len(info.skin_nodes):
            NVc[info.skin_nodes] = np.einsum("ki,kij->kj", info.skin_bary, SV[SF[info.skin_face]])
        m = info.bone_id == 1
        if m.any():
            jb = info.bone_nodes[m]
            NVc[jb] = (rotation_about(NVo[jb], joint[0], joint[1], -ang)
                       if (joint is not None and open_deg) else NVo[jb])
        m = info.bone_id == 0
        NVc[info.bone_nodes[m]] = NVo[info.bone_nodes[m]]
    # 4. relax the interior, boundary fixed, rest state = the new (opened) mesh
    fixed = np.zeros(len(NV), bool)
    fixed[np.unique(info.bface.ravel())] = True
    n_it = 0
    if np.abs(NVc - NVo).max() > 0:
        NVc, n_it = relax(springs(NVo, NT), NVc, fixed, iters=relax_iters)
    # closing can flatten or invert a few tets (a lip one tet thick whose nodes are all
    # on the skin): peel those on the boundary and relabel / rebind
    bad = (tets_core.tet_volumes(NVc, NT) <= 0) | \
        (tets_core.dihedral_angles(NVc, NT).min(1) < min_dihedral_deg)
    n_bad_closed = int(bad.sum())
    n_peeled = 0
    if bad.any():
        keep = peel_bad(NVc, NT, bad)
        n_peeled = int((~keep).sum())
        if n_peeled:
            tol = float(info.report["settings"]["label_tol_m"])
            NVc, NT2, info, used = _rebuild(NVc, NT[keep], [(SV, SF), (CV, CF), (JV, JF)], tol)
            NVo = NVo[used]
            NT = NT2
    t["close_relax"] = time.perf_counter() - t2
    # 5. per-tet data
    t3 = time.perf_counter()
    cd = {}
    if cell_data:
        ct, _, c_in = locate_bary(TVo, TT, NVo[NT].mean(1))
        for k, v in cell_data.items():
            cd[k] = np.asarray(v)[ct]
        n_cd_out = int((~c_in).sum())
    else:
        n_cd_out = 0
    t["carry"] = time.perf_counter() - t3
    q = tets_core.quality(NVc, NT)
    q_open = tets_core.quality(NVo, NT)
    t["total"] = time.perf_counter() - t0
    report = {
        "opened": bool(opening), "open_deg": float(open_deg), "open_mode": open_mode,
        "fusion_risk_vertices": int(risk.sum()),
        "bad_after_closing": n_bad_closed, "peeled_after_closing": n_peeled,
        "open_max_displacement_m": float(np.linalg.norm(U, axis=1).max()) if len(U) else 0.0,
        "skin_vertices_outside_old_tets": int((~s_in).sum()),
        "quality_open": q_open, "quality": q, "relax_iterations": int(n_it),
        "new_tets_centroid_outside_old": n_cd_out,
        "tetwild": info.report,
        "settings": {"edge_length_m": edge_length_m, "epsilon_rel": epsilon_rel,
                     "epsilon_rel_used": eps, "num_threads": num_threads,
                     "num_opt_iter": num_opt_iter, "stop_energy": stop_energy,
                     "min_dihedral_deg": min_dihedral_deg},
        "seconds": {k: round(v, 3) for k, v in t.items()},
    }
    return RemeshResult(TV=NVc, TT=NT, info=info, cell_data=cd, TV_open=NVo, skin_open=SVo,
                        jaw_open=JVo, report=report)
