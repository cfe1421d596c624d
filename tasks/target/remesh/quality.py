"""Cleaning the rebuilt flesh: peeling flagged tets with the boundary kept a manifold,
relabelling and rebinding the boundary, the local sliver repair and the node-smoothing
quality pass. Pure core: arrays in, arrays out.
"""

from __future__ import annotations


import numpy as np
import scipy.sparse as sp

from anatomorph.tasks import geometry, tetmesh


def in_bone(TV, TT, bones) -> np.ndarray:
    """``(t,) bool``: tets whose centroid lies inside one of the closed ``bones``
    (``[(V, F), ...]``; generalized winding number > 0.5)."""
    C = np.asarray(TV, np.float64)[np.asarray(TT, np.int64)].mean(1)
    out = np.zeros(len(C), bool)
    for BV, BF in bones:
        if len(BF):
            out |= geometry.winding_number(BV, BF, C) > 0.5
    return out


def peel_bad(TV, TT, bad, *, max_passes: int = 6):
    """Remove the tets flagged ``bad`` (inverted or slivers) that touch the boundary with
    a face, keeping the boundary a manifold (:func:`anatomorph.tasks.tetmesh.peel_flagged`,
    the rule of ``peel_slivers`` for any flag). Returns ``keep (t,) bool``."""
    return tetmesh.peel_flagged(TV, TT, bad, max_passes=max_passes)


#: boundary label of the ear / horn surface (after the skin 1 and the bones 2, 3)
LABEL_EARS = 4


def _label_extra(TV, info, extra, tol):
    """Unlabelled boundary faces of ``info`` that lie on the ``extra`` surface (every
    vertex and the centroid within ``tol``) get :data:`LABEL_EARS` (in place)."""
    free = np.flatnonzero(info.bface_label == tetmesh.LABEL_NONE)
    if not len(free):
        return
    lab, _ = tetmesh.label_faces(TV, info.bface[free], [extra], tol=tol)
    info.bface_label[free[lab == tetmesh.LABEL_SKIN]] = LABEL_EARS


def _rebuild(TV, TT, surfaces, tol):
    """Drop unreferenced nodes, relabel the boundary, rebind skin / bone nodes."""
    used = np.zeros(len(TV), bool)
    used[TT.ravel()] = True
    remap = np.cumsum(used) - 1
    TV, TT = TV[used], remap[TT]
    BF, btet, _ = tetmesh.boundary_faces(TT)
    label, D = tetmesh.label_faces(TV, BF, surfaces, tol=tol)
    sn = np.unique(BF[label == tetmesh.LABEL_SKIN].ravel())
    sf, sb, sd = tetmesh.bind_points(*surfaces[0], TV[sn])
    bn, bid, bfc, bbar = [], [], [], []
    for i, (BV, BFb) in enumerate(surfaces[1:]):
        nodes = np.unique(BF[label == tetmesh.LABEL_SKIN + 1 + i].ravel())
        f_, b_, _ = tetmesh.bind_points(BV, BFb, TV[nodes])
        bn.append(nodes)
        bid.append(np.full(len(nodes), i, np.int64))
        bfc.append(f_)
        bbar.append(b_)
    info = tetmesh.TetInfo(bface=BF, bface_tet=btet, bface_label=label, bface_dist=D,
                             skin_nodes=sn, skin_face=sf, skin_bary=sb, skin_dist=sd,
                             bone_nodes=np.concatenate(bn).astype(np.int64),
                             bone_id=np.concatenate(bid).astype(np.int64),
                             bone_face=np.concatenate(bfc).astype(np.int64),
                             bone_bary=np.concatenate(bbar),
                             tet_min_dihedral=tetmesh.dihedral_angles(TV, TT).min(1))
    return TV, TT, info, used


def _peel_rebuild(NVc, NT, NVo, info, flag, surfaces, tol, extra):
    """Peel the ``flag``-ged tets that :func:`peel_bad` can take (the boundary stays a
    manifold), then relabel and rebind (:func:`_rebuild`; ``extra``: the ear / horn
    surface). Returns ``(NVc, NT, info, NVo, n_peeled)``."""
    if not np.any(flag):
        return NVc, NT, info, NVo, 0
    keep = peel_bad(NVc, NT, flag)
    n = int((~keep).sum())
    if n:
        rep0 = info.report
        NVc, NT, info, used = _rebuild(NVc, NT[keep], surfaces, tol)
        info.report = rep0
        if extra is not None:
            _label_extra(NVc, info, extra, tol)
        NVo = NVo[used]
    return NVc, NT, info, NVo, n


def _repair(NVc, NT, info, NVo, surfs, tol, min_deg, has_extra, flip_tol):
    """:func:`tasks.target.remesh.repair.repair_slivers` on the closed mesh (boundary faces keep
    their labels; a boundary node slides on its label's surface of ``surfs``), then the
    boundary relabelled and rebound when anything changed (a flipped boundary edge's new
    chord within ``flip_tol``, the fTetWild envelope, of the surface); ``NVo`` (opened positions)
    takes the same node displacements. Returns ``(NVc, NT, info, NVo, report)``."""
    from anatomorph.tasks.target.remesh import repair as rp

    key = {tuple(sorted(f)): int(l) for f, l in zip(info.bface.tolist(), info.bface_label.tolist())}

    def face_label(BF):
        return np.array([key.get(tuple(sorted(f)), 0) for f in np.asarray(BF).tolist()], np.int64)

    X, T2, rep = rp.repair_slivers(NVc, NT, surfaces=surfs, face_label=face_label,
                                   min_dihedral_deg=min_deg, surface_tol=flip_tol)
    if np.any(X != NVc) or not np.array_equal(T2, NT):
        NVo = NVo + (X - NVc)
        rep0 = info.report
        X, T2, info, used = _rebuild(X, T2, surfs[:3], tol)
        if has_extra:
            _label_extra(X, info, surfs[3], tol)
        info.report = rep0
        NVo = NVo[used]
    return X, T2, info, NVo, rep


def _tet_score(TV, TT):
    """Per tet: the minimum dihedral angle (degrees), -1 when inverted or flat."""
    s = tetmesh.dihedral_angles(TV, TT).min(1)
    return np.where(tetmesh.tet_volumes(TV, TT) > 0, s, -1.0)


def improve_quality(TV, TT, fixed, *, min_dihedral_deg: float = 5.0, passes: int = 8,
                    ring: int = 1, seed: int = 0):
    """Final quality pass: move the free nodes of the tets whose minimum dihedral angle is
    below ``min_dihedral_deg`` (and of their ``ring``-neighbourhood) to improve the worst
    tet around each, the ``fixed`` nodes (the boundary) untouched.

    Per node, candidates are the current position moved by 1, 1/2, 1/4 towards (a) the
    mean of the ideal apexes of its tets (over each opposite face, at the height of a
    regular tet, on the node's side) and (b) the centroid of its edge neighbours, and 18
    fixed-seed random probes at 0.3, 0.1, 0.03 of the local edge length; the best
    candidate is taken when it raises the minimum of the incident tets' scores (minimum
    dihedral; inverted counts as -1). Gauss-Seidel over the nodes, ``passes`` times.
    Monotone: no incident tet gets a worse minimum. Returns ``(TV_new, report)``.
    """
    TV = np.array(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    fixed = np.asarray(fixed, bool)
    n = len(TV)
    t = len(TT)
    inc = sp.csr_matrix((np.ones(4 * t), (TT.ravel(), np.repeat(np.arange(t), 4))), shape=(n, t))
    rng = np.random.default_rng(seed)
    score = _tet_score(TV, TT)
    before = {"min_deg": float(score.min()) if t else 0.0,
              "n_below": int((score < min_dihedral_deg).sum())}
    n_moved = 0
    p = 0
    for p in range(1, passes + 1):
        bad = np.flatnonzero(score < min_dihedral_deg)
        if not len(bad):
            p -= 1
            break
        nodes = np.unique(TT[bad].ravel())
        for _ in range(ring):
            nodes = np.unique(TT[inc[nodes].indices].ravel())
        nodes = nodes[~fixed[nodes]]
        # worst first
        worst = np.full(n, np.inf)
        np.minimum.at(worst, TT.ravel(), np.repeat(score, 4))
        nodes = nodes[np.argsort(worst[nodes], kind="stable")]
        moved = 0
        for v in nodes:
            tets = inc.indices[inc.indptr[v]:inc.indptr[v + 1]]
            cur = score[tets].min()
            if cur >= 60.0:
                continue
            T4 = TT[tets]
            # ideal apexes: for each tet, over the face opposite v
            pos = np.argmax(T4 == v, axis=1)
            opp = np.array([[k for k in range(4) if k != q] for q in range(4)])[pos]
            F3 = np.take_along_axis(T4, opp, axis=1)
            A, B, C = TV[F3[:, 0]], TV[F3[:, 1]], TV[F3[:, 2]]
            nrm = np.cross(B - A, C - A)
            area2 = np.linalg.norm(nrm, axis=1)
            nrm = nrm / np.maximum(area2, 1e-300)[:, None]
            side = np.sign(np.einsum("ij,ij->i", TV[v] - A, nrm))
            side[side == 0] = 1.0
            edge = (np.linalg.norm(B - A, axis=1) + np.linalg.norm(C - B, axis=1)
                    + np.linalg.norm(A - C, axis=1)) / 3
            apex = (A + B + C) / 3 + (side * np.sqrt(2.0 / 3.0) * edge)[:, None] * nrm
            g1 = apex.mean(0)
            g2 = TV[np.unique(F3.ravel())].mean(0)
            x0 = TV[v].copy()
            best, bx = cur, None
            h = float(edge.mean())
            cands = [x0 + a * (g - x0) for g in (g1, g2) for a in (1.0, 0.5, 0.25)]
            # and a few fixed-seed random probes around the node (local search)
            cands += list(x0 + (rng.normal(size=(18, 3)) * np.repeat([0.3, 0.1, 0.03], 6)[:, None]) * h)
            for x in cands:
                TV[v] = x
                s = _tet_score(TV, T4).min()
                if s > best + 1e-9:
                    best, bx = s, x.copy()
            TV[v] = x0 if bx is None else bx
            if bx is not None:
                score[tets] = _tet_score(TV, T4)
                moved += 1
        n_moved += moved
        if not moved:
            break
    return TV, {"before": before, "after": {"min_deg": float(score.min()) if t else 0.0,
                                            "n_below": int((score < min_dihedral_deg).sum())},
                "passes": int(p), "moves": int(n_moved)}
