"""The local strategy of the remesh: keep the morphed tets where they are good, repair
them where they are not, and accept the result only when it meets every guarantee of
the whole-head remesh. Pure core: arrays in, arrays out.

The volume morph carries the template's flesh tets onto the target with their
connectivity; most of them stay well shaped. What can be wrong with them, and what
:func:`local_repair` does about it, in order:

1. **Bones moved**: the collisions step moves the cranium and jaw surfaces, so the
   morphed bone-bound nodes are off them. Each goes to its closest point on its
   corrected bone (the jaw's nodes on the jaw), then the interior is relaxed with the
   boundary fixed (mass springs at the morphed rest lengths, :func:`relax`), so the
   tets next to a moved bone follow it.
2. **Flesh in a lid or lip gap**: the template's tets are coarser than a closed slit
   of the target and span it (both lids joined). The tets in the air of a gap
   (:func:`gap_tets` of the gap probes) are peeled with the inverted ones, the slivers
   and those in a bone (:func:`peel_bad`: the boundary stays a manifold), and the gaps
   still bridged end to end are cut (the whole path's ``_cut_gap_bridges``).
3. **Slivers and inverted tets**: node smoothing with the boundary fixed
   (:func:`improve_quality`), then the local repair (edge removal, flips, boundary
   nodes slid on their surface: :mod:`tasks.target.remesh.repair`), then the late peel.
4. The boundary is relabelled against the closed skin and bones and rebound (one
   tolerance rule with the whole path), the per-tet data carried from the morphed tet
   containing each tet's centroid: a tet left as it was finds itself, so its data,
   like its nodes, are the morphed ones bit for bit.

Flesh beyond the skin (the ears / horns volume) has no morphed tets at all, so with
``extra`` the local strategy does not apply. :func:`guarantees` checks the result;
:func:`anatomorph.tasks.target.remesh.core.remesh` falls back to the whole-head remesh
when the local strategy does not apply or misses one, and says why.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks import geometry, tetmesh
from anatomorph.tasks.target.remesh.lids import gap_hits, gap_probes, tet_components
from anatomorph.tasks.target.remesh.quality import (_peel_rebuild, _rebuild, _repair,
                                                    _tet_score, improve_quality, in_bone)
from anatomorph.tasks.target.remesh.springs import relax, springs

__all__ = ["move_nodes", "bones_onto_surfaces", "snap_unlabelled", "split_chord_faces", "guarantees", "local_repair"]


def _ring_nodes(TT, nodes, rings: int) -> np.ndarray:
    """(n,) bool: ``nodes`` and the nodes within ``rings`` edges of them."""
    n = int(TT.max()) + 1 if len(TT) else 0
    m = np.zeros(n, bool)
    m[np.asarray(nodes, np.int64)] = True
    for _ in range(rings):
        m[TT[m[TT].any(1)].ravel()] = True
    return m


def move_nodes(TV, TT, nodes, to, *, rings: int = 2, iters: int = 30):
    """Move ``nodes`` to ``to`` and relax the interior nodes within ``rings`` edges of
    them (mass springs at the rest lengths of ``TV``, every other node fixed), so the
    tets around a moved node follow it and every tet farther away keeps its nodes bit for
    bit. Returns the new nodes."""
    TT = np.asarray(TT, np.int64)
    X = np.array(TV, np.float64)
    nodes = np.asarray(nodes, np.int64)
    if not len(nodes):
        return X
    X[nodes] = to
    BFc, _, _ = tetmesh.boundary_faces(TT)
    fixed = ~_ring_nodes(TT, nodes, rings)
    fixed[np.unique(BFc.ravel())] = True
    fixed[nodes] = True
    if (~fixed).any():
        X, _ = relax(springs(TV, TT), X, fixed, iters=iters)
    return X


def bones_onto_surfaces(TV, TT, nodes_per_bone, bones, *, snap_m: float, iters: int = 30):
    """Bone-bound nodes onto their (moved) bone surfaces: each node of
    ``nodes_per_bone[i]`` farther than ``snap_m`` from ``bones[i]`` goes to its closest
    point on it (a node listed for two bones takes the later one), the interior around
    them following (:func:`move_nodes`). A node within ``snap_m`` stays: it is on its bone
    for the labelling and the binding. Returns ``(X, n_moved, max_move_m)``."""
    idx, to = [], []
    X = np.asarray(TV, np.float64)
    for nodes, (BV, BF) in zip(nodes_per_bone, bones):
        nodes = np.asarray(nodes, np.int64)
        if not len(nodes) or not len(BF):
            continue
        d, _, C = geometry.closest_points(BV, BF, X[nodes])
        off = d > snap_m
        idx.append(nodes[off])
        to.append(C[off])
    if not idx or not sum(len(i) for i in idx):
        return X.copy(), 0, 0.0
    idx, to = np.concatenate(idx), np.vstack(to)
    idx, last = np.unique(idx[::-1], return_index=True)   # the later bone wins
    to = to[::-1][last]
    move = float(np.linalg.norm(to - X[idx], axis=1).max())
    return move_nodes(X, TT, idx, to, iters=iters), int(len(idx)), move


def snap_unlabelled(TV, TT, info, surfaces, *, iters: int = 30):
    """The nodes of the boundary faces on no surface (farther than the labelling
    tolerance: the morphed template boundary off the target's skin) moved to their
    closest point on the face's nearest surface (:func:`move_nodes`). Returns
    ``(X, n_moved)``."""
    m = info.bface_label == tetmesh.LABEL_NONE
    if not m.any():
        return np.asarray(TV, np.float64).copy(), 0
    near = np.argmin(info.bface_dist[m], axis=1)
    idx, to = [], []
    for s, (V, F) in enumerate(surfaces):
        nodes = np.unique(info.bface[m][near == s].ravel())
        if len(nodes):
            _, _, C = geometry.closest_points(V, F, TV[nodes])
            idx.append(nodes)
            to.append(C)
    idx, to = np.concatenate(idx), np.vstack(to)
    idx, first = np.unique(idx, return_index=True)
    return move_nodes(TV, TT, idx, to[first], iters=iters), int(len(idx))


def split_chord_faces(TV, TT, info, surfaces, tol: float):
    """Boundary faces on no surface whose three nodes are on their nearest surface (within
    ``tol``) but whose middle is not (a coarse face across a curved skin: the chord sags
    away from it) are split at the closest surface point of their centroid: the face's
    tet becomes three, each the tet with one of the face's nodes replaced by the new node
    (the same orientation; the boundary stays closed and conforming, the face having one
    tet). Returns ``(TV, TT, n_split)`` (new nodes appended, the split tets replaced in
    place by their first part and the other two appended)."""
    TV = np.asarray(TV, np.float64)
    TT = np.array(TT, np.int64)
    m = np.flatnonzero(info.bface_label == tetmesh.LABEL_NONE)
    if not len(m):
        return TV.copy(), TT, 0
    near = np.argmin(info.bface_dist[m], axis=1)
    newV, newT, n = [], [], 0
    for s, (V, F) in enumerate(surfaces):
        fs = m[near == s]
        if not len(fs):
            continue
        BF = info.bface[fs]
        dv, _, _ = geometry.closest_points(V, F, TV[BF.ravel()])
        on = (dv.reshape(-1, 3) <= tol).all(1)
        _, _, C = geometry.closest_points(V, F, TV[BF[on]].mean(1))
        for f, t, p in zip(BF[on], info.bface_tet[fs[on]], C):
            k = len(TV) + len(newV)
            newV.append(p)
            tet = TT[t].copy()
            parts = []
            for v in f:
                q = tet.copy()
                q[q == v] = k
                parts.append(q)
            TT[t] = parts[0]
            newT += parts[1:]
            n += 1
    if not n:
        return TV.copy(), TT, 0
    return np.vstack([TV, newV]), np.vstack([TT, newT]), n


def guarantees(TV, TT, info, *, min_dihedral_deg, probes=None, cell_data=None,
               n_components_max: int = 1) -> dict:
    """The guarantees a remeshed flesh must meet, checked on ``(TV, TT, info)``: 0
    inverted tets; every minimum dihedral angle >= ``min_dihedral_deg``; no gap of
    ``probes`` bridged by flesh; a conforming mesh with a closed boundary; every boundary
    face labelled (skin, a bone, ears) and its skin nodes bound (finite barycentric
    coordinates in a valid triangle); per-tet data for every tet; at most
    ``n_components_max`` connected pieces. (Tets in a bone: the caller's
    :func:`in_bone`.) Returns ``{"ok": bool, "failed": [what], ...
    figures}``."""
    TT = np.asarray(TT, np.int64)
    s = _tet_score(TV, TT)
    out = {"n_tets": int(len(TT)), "n_inverted": int((tetmesh.tet_volumes(TV, TT) <= 0).sum()),
           "min_dihedral_deg": float(s.min()) if len(s) else 0.0,
           "n_below": int((s < min_dihedral_deg).sum())}
    mc = tetmesh.mesh_checks(TT)
    out["manifold"], out["closed"] = bool(mc["manifold"]), bool(mc["closed"])
    out["unlabelled_faces"] = int((info.bface_label == tetmesh.LABEL_NONE).sum())
    bn = np.unique(info.bface[info.bface_label == tetmesh.LABEL_SKIN].ravel())
    out["skin_nodes_unbound"] = int(len(np.setdiff1d(bn, info.skin_nodes)))
    out["bindings_finite"] = bool(np.isfinite(info.skin_bary).all()
                                  and np.isfinite(info.bone_bary).all()
                                  and (info.skin_face >= 0).all() and (info.bone_face >= 0).all())
    out["bridged"] = int(gap_hits(TV, TT, *probes)[1].sum()) if probes is not None else 0
    comp = tet_components(TT)
    out["components"] = int(comp.max()) + 1 if len(comp) else 0
    out["cell_data_ok"] = all(len(v) == len(TT) and np.isfinite(np.asarray(v, float)).all()
                              for v in (cell_data or {}).values())
    failed = []
    if out["n_inverted"]:
        failed.append(f"{out['n_inverted']} inverted tets")
    if out["n_below"]:
        failed.append(f"{out['n_below']} tets under {min_dihedral_deg:g} deg "
                      f"(min {out['min_dihedral_deg']:.2f})")
    if out["bridged"]:
        failed.append(f"{out['bridged']} lid / lip gaps bridged by flesh")
    if not (out["manifold"] and out["closed"]):
        failed.append("the boundary is not a closed manifold")
    if out["unlabelled_faces"]:
        failed.append(f"{out['unlabelled_faces']} boundary faces on no surface")
    if out["skin_nodes_unbound"] or not out["bindings_finite"]:
        failed.append("skin / bone bindings invalid")
    if out["components"] > n_components_max:
        failed.append(f"{out['components']} separate pieces of flesh")
    if not out["cell_data_ok"]:
        failed.append("per-tet data missing")
    out["failed"] = failed
    out["ok"] = not failed
    return out


def local_repair(TV, TT, *, surfaces, cranium_nodes, jaw_nodes, lid_region, label_tol,
                 min_dihedral_deg: float = 5.0, relax_iters: int = 30, gap_peel: bool = True,
                 envelope_m: float = 0.0, cut_gap_bridges=None, rounds: int = 3,
                 max_repair_frac: float = 0.1):
    """Repair the morphed flesh ``(TV, TT)`` in place of remeshing it (module docstring).

    Parameters
    ----------
    surfaces : ``[(SV, SF), (CV, CF), (JV, JF)]`` the closed skin and the corrected bones
    cranium_nodes, jaw_nodes : the morphed nodes bound to each bone
    lid_region : optional (n_s,) bool, skin vertices whose lid / lip gaps are probed
    label_tol : boundary labelling tolerance (m); ``envelope_m``: the largest distance a
        flipped boundary edge's chord may leave its surface
    cut_gap_bridges : ``f(NV, NT, NVo, info, probes, gaps) -> (NV, NT, info, NVo)`` that
        removes the tets of gaps still bridged (the whole path's)
    max_repair_frac : when more than this fraction of the tets is flagged (bad, in a
        bone, in a gap), nothing is repaired (``report["skipped"]`` says why)
    rounds : the most rounds of snap / smooth / repair / late peel (a peel exposes faces
        that the next round brings onto their surface); a round that leaves as many faces
        on no surface as the one before ends them

    Returns ``(NV, NT, info, X_old, probes, report)``: the repaired nodes and tets, their
    labels and bindings, the morphed nodes after the bone step (the old mesh the per-tet
    data is carried from, with ``TT``), the gap probes (None without ``lid_region``).
    """
    TV = np.asarray(TV, np.float64)
    TT = np.asarray(TT, np.int64)
    thr = float(min_dihedral_deg)
    rep = {}
    jn = np.asarray(jaw_nodes, np.int64)
    cn = np.setdiff1d(np.asarray(cranium_nodes, np.int64), jn)
    X, rep["bone_nodes_moved"], rep["bone_max_move_m"] = bones_onto_surfaces(
        TV, TT, [cn, jn], surfaces[1:3], snap_m=0.05 * label_tol, iters=relax_iters)
    s0 = _tet_score(X, TT)
    rep["morphed"] = {"n_inverted": int((tetmesh.tet_volumes(TV, TT) <= 0).sum()),
                      "n_below": int((_tet_score(TV, TT) < thr).sum()),
                      "min_dihedral_deg": float(_tet_score(TV, TT).min()) if len(TT) else 0.0,
                      "n_below_after_bones": int((s0 < thr).sum())}
    NV, NT, info, _ = _rebuild(X, TT, surfaces, label_tol)
    X, rep["unlabelled_nodes_moved"] = snap_unlabelled(NV, NT, info, surfaces, iters=relax_iters)
    if rep["unlabelled_nodes_moved"]:
        NV, NT, info, _ = _rebuild(X, TT, surfaces, label_tol)
    NVo = NV.copy()
    probes = None
    gaps = None
    bad = _tet_score(NV, NT) < thr
    inb = in_bone(NV, NT, surfaces[1:])
    rep["in_bone"] = int(inb.sum())
    bad |= inb
    if gap_peel and lid_region is not None:
        probes = gap_probes(*surfaces[0], np.asarray(lid_region, bool))
        _, bri, tets_of = gap_hits(NV, NT, *probes)
        gt = tets_of()
        gaps = {"probes": int(len(probes[0])), "bridged_morphed": int(bri.sum()),
                "tets_in_gaps": int(gt.sum())}
        bad |= gt
    rep["flagged"] = int(bad.sum())
    rep["skipped"] = None
    if bad.sum() > max_repair_frac * len(NT):
        # most of the flesh to repair: the whole-head remesh is the better tool
        rep["skipped"] = (f"{int(bad.sum())} of {len(NT)} tets to repair (more than "
                          f"{100 * max_repair_frac:g} %)")
        rep["gaps"] = gaps
        return NV, NT, info, X, probes, rep
    NV, NT, info, NVo, rep["peeled"] = _peel_rebuild(NV, NT, NVo, info, bad, surfaces,
                                                     label_tol, None)
    rep.update(quality_pass=None, sliver_repair=None, peeled_late=0, rounds=0, faces_split=0)
    for rep["rounds"] in range(1, int(rounds) + 1):
        # the faces a peel exposed (a lip's or lid's inside, off the skin by more than
        # the tolerance) onto the skin facing the gap; then the tets that spoiled
        X2, n2 = snap_unlabelled(NV, NT, info, surfaces, iters=relax_iters)
        rep["unlabelled_nodes_moved"] += n2
        if n2:
            NV, NT, info, _ = _rebuild(X2, NT, surfaces, label_tol)
        X2, T2, n3 = split_chord_faces(NV, NT, info, surfaces, label_tol)
        rep["faces_split"] += n3
        if n3:
            NV, NT, info, _ = _rebuild(X2, T2, surfaces, label_tol)
        NVo = NV.copy()   # no opening on this path: the "opened" nodes are the nodes
        if (_tet_score(NV, NT) < thr).any():
            fixed = np.zeros(len(NV), bool)
            fixed[np.unique(info.bface.ravel())] = True
            NV, rep["quality_pass"] = improve_quality(NV, NT, fixed, min_dihedral_deg=thr)
        if (_tet_score(NV, NT) < thr).any():
            NV, NT, info, NVo, rep["sliver_repair"] = _repair(NV, NT, info, NVo, surfaces,
                                                              label_tol, thr, False, envelope_m)
        late = in_bone(NV, NT, surfaces[1:]) | (_tet_score(NV, NT) < thr)
        if probes is not None:
            late |= gap_hits(NV, NT, *probes)[2]()
        NV, NT, info, NVo, n_late = _peel_rebuild(NV, NT, NVo, info, late, surfaces,
                                                  label_tol, None)
        rep["peeled_late"] += n_late
        n_t = len(NT)
        if probes is not None and cut_gap_bridges is not None:
            NV, NT, info, NVo = cut_gap_bridges(NV, NT, NVo, info, probes, gaps)
        left = int((info.bface_label == tetmesh.LABEL_NONE).sum())
        if not (n_late or n_t != len(NT) or left):
            break
        if left >= rep.get("unlabelled_left", np.inf):
            break   # no progress: the next round would only move the problem around
        rep["unlabelled_left"] = left
    rep["gaps"] = gaps
    rep["in_bone_final"] = int(in_bone(NV, NT, surfaces[1:]).sum())
    rep["tets_kept"] = int(len(NT))
    return NV, NT, info, X, probes, rep
