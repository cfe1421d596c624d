"""Exactly mirror-symmetric flesh tets (module docstring of
:mod:`anatomorph.tasks.template.tets.core`): mirror maps of exactly symmetric surfaces,
the half domain at Z >= 0, and the half meshed by fTetWild and mirrored.

Pure core: arrays in, arrays out.
"""

from __future__ import annotations

import time

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import winding_number as winding
from anatomorph.tasks.tetmesh import (
    LABEL_SKIN, MIRROR_Z, bind_points, exact_mirror_map, boundary_faces, dihedral_angles, label_faces, mesh_checks,
    orient_tets, peel_flagged, quality, tet_volumes)
from anatomorph.tasks.tetwild import FleshTetsOptions, checked_surfaces, compact_nodes, finish_tets

def _row_lookup(A, B):
    """For each row of B (k, c) int, the index of an equal row of A (m, c), or -1."""
    A = np.asarray(A, np.int64)
    B = np.asarray(B, np.int64)
    if len(A) == 0 or len(B) == 0:
        return -np.ones(len(B), np.int64)
    _, inv = np.unique(np.vstack([A, B]), axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    pos = -np.ones(inv.max() + 1, np.int64)
    pos[inv[:len(A)][::-1]] = np.arange(len(A))[::-1]  # first occurrence
    return pos[inv[len(A):]]


def surface_mirror(V, F):
    """Vertex and face mirror maps of an exactly mirror-symmetric surface, or None.

    Returns
    -------
    (vmap, fmap, perm) : ``V[vmap] == V * (1, 1, -1)``; face ``fmap[f]`` is the mirror
    image of face ``f``, with ``F[fmap[f], k] == vmap[F[f, perm[f, k]]]``; or None.
    """
    vmap = exact_mirror_map(V)
    if vmap is None:
        return None
    F = np.asarray(F, np.int64)
    G = vmap[F]
    fmap = _row_lookup(np.sort(F, axis=1), np.sort(G, axis=1))
    if (fmap < 0).any():
        return None
    eq = F[fmap][:, :, None] == G[:, None, :]
    if not eq.any(2).all():
        return None
    return vmap, fmap, np.argmax(eq, axis=2)


def half_domain(skin, bones):
    """The flesh (inside ``skin``, outside every bone) clipped to Z >= 0 and capped at Z = 0.

    Exact booleans with ``manifold3d`` (double precision). The cap vertices have Z = 0
    exactly.

    Returns
    -------
    HV : (n, 3) float64; HF : (m, 3) int64 (closed, outward); cap : (m,) bool (faces
    with all three vertices at Z = 0)
    """
    import manifold3d as mf

    def man(name, V, F):
        m = mf.Manifold(mf.Mesh64(vert_properties=np.ascontiguousarray(V, np.float64),
                                  tri_verts=np.ascontiguousarray(F, np.uint64)))
        if m.status() != mf.Error.NoError:
            raise MeshError(f"{name}: not a closed oriented 2-manifold, cannot clip it at "
                            f"Z = 0 ({m.status().name})")
        return m

    flesh = man("skin", *skin)
    for i, (BV, BF) in enumerate(bones):
        flesh = flesh - man(f"bone {i}", BV, BF)
    half = flesh.trim_by_plane((0.0, 0.0, 1.0), 0.0)
    if half.is_empty():
        raise MeshError("the flesh has no part at Z >= 0")
    mesh = half.to_mesh64()
    HV = np.array(mesh.vert_properties, np.float64)[:, :3]
    HF = np.array(mesh.tri_verts, np.int64)
    cap = (HV[HF, 2] == 0.0).all(1)
    return HV, HF, cap


def _bind_mirrored(V, F, smir, TV, nodes, nh, tmirror):
    """:func:`bind_points` of ``TV[nodes]`` on (V, F): nodes ``< nh`` (the meshed half and
    the cap) directly, the others as the mirror images of their mirror nodes' bindings
    (exactly symmetric), when the surface has mirror maps ``smir``."""
    nodes = np.asarray(nodes, np.int64)
    if smir is None:
        return bind_points(V, F, TV[nodes])
    _, fmap, perm = smir
    direct = nodes[nodes < nh]
    f, b, d = bind_points(V, F, TV[direct])
    face = np.empty(len(nodes), np.int64)
    bary = np.empty((len(nodes), 3))
    dist = np.empty(len(nodes))
    isd = nodes < nh
    face[isd], bary[isd], dist[isd] = f, b, d
    tgt = tmirror[nodes[~isd]]
    src = np.searchsorted(direct, tgt)
    if len(tgt) and (len(direct) == 0 or (src >= len(direct)).any()
                     or not np.array_equal(direct[src], tgt)):
        return bind_points(V, F, TV[nodes])  # node set not symmetric: bind directly
    fs = f[src]
    face[~isd] = fmap[fs]
    bary[~isd] = np.take_along_axis(b[src], perm[fs], axis=1)
    dist[~isd] = d[src]
    return face, bary, dist


def symmetric_flesh_tets(skin, bones, *, edge_length_rel: float = 0.02,
                         epsilon_rel: float = 1e-3, stop_energy: float = 10.0,
                         num_opt_iter: int = 80, simplify: bool = True, coarsen: bool = False,
                         min_dihedral_deg: float = 5.0,
                         peel_passes: int = 5, label_tol_rel: float | None = None,
                         mirror_size: float | None = None, loglevel: int = 6):
    """Exactly mirror-symmetric (about Z = 0) flesh tets: the Z >= 0 half meshed by fTetWild
    and mirrored (see the module docstring). Same parameters and returns as
    :func:`flesh_tets`; the edge length and envelope are relative to the *whole* input's
    bounding-box diagonal, as there. ``info.tmirror`` and ``info.tet_mirror`` are set."""
    t0 = time.perf_counter()
    opt = FleshTetsOptions.pick(locals())   # the keyword arguments above
    SV, SF, B = checked_surfaces(skin, bones)
    mirrors = [surface_mirror(SV, SF)] + [surface_mirror(*b) for b in B]
    return mirrored_flesh_tets(SV, SF, B, opt, mirrors, t0)


def _filter_half(TV, TT, HV, HF, vtol):
    """Stage 2 after fTetWild: the tets inside the half surface (winding number at the
    centroid), oriented, degenerate ones dropped, unreferenced nodes dropped. Returns
    ``(TV, TT, counts)``."""
    n_raw = len(TT)
    keep = winding(HV, HF, TV[TT].mean(1)) > 0.5
    n_filtered = int((~keep).sum())
    TT, n_flipped = orient_tets(TV, TT[keep])
    vol = tet_volumes(TV, TT)
    n_degenerate = int((vol <= vtol).sum())
    TT = TT[vol > vtol]
    TV, TT, _ = compact_nodes(TV, TT)
    if len(TT) == 0:
        raise MeshError("no tets inside the skin and outside the bones")
    return TV, TT, {"tetwild_tets": n_raw, "filtered_out": n_filtered, "flipped": n_flipped,
                    "degenerate_removed": n_degenerate}


def _snap_cap(TV, TT, HV, HF, hcap, surfaces, tol, vtol):
    """Stage 3: the boundary faces nearest to the cap triangles (labelled against the cap,
    the skin and the bones) are the cap; their nodes are snapped to Z = 0 exactly (fTetWild
    leaves them within its envelope) and the tets with all four nodes on the cap dropped.
    Every other node must lie at Z > 0 and no tet may degenerate, else MeshError (the
    envelope is too wide for the mirror construction). Returns
    ``(TV, TT, is_cap_node, cap_faces, snap_max, n_flat)``."""
    BFh, _, _ = boundary_faces(TT)
    used_cap = np.unique(HF[hcap].ravel())
    cmap = -np.ones(len(HV), np.int64)
    cmap[used_cap] = np.arange(len(used_cap))
    capsurf = (HV[used_cap], cmap[HF[hcap]])
    _, Dh = label_faces(TV, BFh, [capsurf] + surfaces, tol=tol)
    capf = (np.argmin(Dh, axis=1) == 0) & (Dh[:, 0] <= tol)
    capn = np.unique(BFh[capf].ravel())
    isS = np.zeros(len(TV), bool)
    isS[capn] = True
    snap = float(np.abs(TV[capn, 2]).max()) if len(capn) else 0.0
    n_below = int(((TV[:, 2] <= 0) & ~isS).sum())
    if n_below:
        raise MeshError(f"{n_below} tet nodes off the Z = 0 cap lie at Z <= 0 (fTetWild "
                        f"envelope too wide for the mirror construction: lower epsilon)")
    TV[capn, 2] = 0.0
    flat = isS[TT].all(1)
    n_flat = int(flat.sum())
    TT = TT[~flat]
    vol = tet_volumes(TV, TT)
    if (vol <= vtol).any():
        raise MeshError(f"{int((vol <= vtol).sum())} tets degenerate or inverted after snapping "
                        f"the cap nodes to Z = 0 (up to {snap:.2g} m; lower epsilon)")
    return TV, TT, isS, capf, snap, n_flat


def _peel_off_cap(TV, TT, isS, opt: FleshTetsOptions):
    """Stage 3 (peel): slivers not touching the cap peeled as in the whole-domain pipeline
    (a cap sliver's mirror image would be peeled too, which the cap cannot take). Returns
    ``(TV, TT, isS, quality_before_peel, n_peeled)``."""
    q_before = quality(TV, TT)
    mind = dihedral_angles(TV, TT).min(1)
    kp = peel_flagged(TV, TT, (mind < opt.min_dihedral_deg) & ~isS[TT].any(1),
                      max_passes=opt.peel_passes, score=mind)
    n_peeled = int((~kp).sum())
    TT = TT[kp]
    TV, TT, used = compact_nodes(TV, TT)
    return TV, TT, isS[used], q_before, n_peeled


def _mirror_halves(TV, TT, isS):
    """Stage 4: nodes ``[H; M(H without cap nodes)]``, tets ``[T; mirror(T)]`` re-oriented
    (two vertices swapped), cap nodes shared; the result must conform at Z = 0
    (:func:`mesh_checks`), else MeshError. Returns ``(TVf, TTf, tmirror, tet_mirror,
    checks)``."""
    nh, th = len(TV), len(TT)
    nonS = np.flatnonzero(~isS)
    mid = np.arange(nh)
    mid[nonS] = nh + np.arange(len(nonS))
    TVf = np.vstack([TV, TV[nonS] * MIRROR_Z])
    tmirror = np.concatenate([mid, nonS]).astype(np.int64)
    TTf = np.vstack([TT, mid[TT][:, [0, 1, 3, 2]]]).astype(np.int64)
    tet_mirror = np.concatenate([np.arange(th) + th, np.arange(th)]).astype(np.int64)
    checks = mesh_checks(TTf)
    checks_half = mesh_checks(TT)
    if not checks["manifold"] or not checks["closed"]:
        raise MeshError(f"the mirrored halves do not conform at Z = 0: {checks} (half: {checks_half})")
    return TVf, TTf, tmirror, tet_mirror, checks


def _label_and_bind_mirrored(TVf, TTf, th, nh, tmirror, SV, SF, B, mirrors, tol):
    """Stage 6: labels computed on the half and copied to the mirror faces; bindings on the
    half and mirrored (:func:`_bind_mirrored`), so both are exactly symmetric. Returns
    ``(BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist, bn, bid, bfc, bbar)``."""
    BFc, btet, _ = boundary_faces(TTf)
    first = btet < th
    label = np.zeros(len(BFc), np.int64)
    D = np.zeros((len(BFc), 1 + len(B)))
    label[first], D[first] = label_faces(TVf, BFc[first], [(SV, SF)] + B, tol=tol)
    src = _row_lookup(np.sort(BFc[first], axis=1), np.sort(tmirror[BFc[~first]], axis=1))
    if (src < 0).any():
        raise MeshError("boundary faces without a mirror image")
    label[~first] = label[first][src]
    D[~first] = D[first][src]
    skin_nodes = np.unique(BFc[label == LABEL_SKIN].ravel())
    s_face, s_bary, s_dist = _bind_mirrored(SV, SF, mirrors[0], TVf, skin_nodes, nh, tmirror)
    bn, bid, bfc, bbar = [], [], [], []
    for i, (BV, BF) in enumerate(B):
        nodes = np.unique(BFc[label == LABEL_SKIN + 1 + i].ravel())
        f_, b_, _ = _bind_mirrored(BV, BF, mirrors[1 + i], TVf, nodes, nh, tmirror)
        bn.append(nodes)
        bid.append(np.full(len(nodes), i, np.int64))
        bfc.append(f_)
        bbar.append(b_)
    return BFc, btet, label, D, skin_nodes, s_face, s_bary, s_dist, bn, bid, bfc, bbar


def mirrored_flesh_tets(SV, SF, B, opt: FleshTetsOptions, mirrors, t0):
    """The half + mirror pipeline on checked surfaces (``mirrors``: their
    :func:`surface_mirror` maps; ``t0``: the start time of the report's total)."""
    AV = np.vstack([SV] + [b[0] for b in B])
    diag = float(np.linalg.norm(AV.max(0) - AV.min(0)))
    edge_abs = opt.edge_length_rel * diag
    eps_abs = opt.epsilon_rel * diag
    tol = opt.label_tol(diag)
    # 1. the half domain, 2. fTetWild on it
    HV, HF, hcap = half_domain((SV, SF), B)
    if not hcap.any():
        raise MeshError("the flesh does not cross the mirror plane Z = 0")
    t_half = time.perf_counter() - t0
    diag_h = float(np.linalg.norm(HV.max(0) - HV.min(0)))
    TV, TT, run = opt.tetwild(HV, HF, edge_abs=edge_abs, epsilon=eps_abs / diag_h)
    t_tetwild = time.perf_counter() - t0 - t_half
    t1 = time.perf_counter()
    vtol = 1e-12 * edge_abs ** 3
    TV, TT, counts = _filter_half(TV, TT, HV, HF, vtol)
    # 3. the cap, snapped to Z = 0; slivers off the cap peeled
    TV, TT, isS, capf, snap, n_flat = _snap_cap(TV, TT, HV, HF, hcap, [(SV, SF)] + B, tol, vtol)
    TV, TT, isS, q_before, n_peeled = _peel_off_cap(TV, TT, isS, opt)
    # 4. mirror
    nh, th = len(TV), len(TT)
    TVf, TTf, tmirror, tet_mirror, checks = _mirror_halves(TV, TT, isS)
    t_clean = time.perf_counter() - t1
    # 6. labels and bindings
    t2 = time.perf_counter()
    bound = _label_and_bind_mirrored(TVf, TTf, th, nh, tmirror, SV, SF, B, mirrors, tol)
    t_label = time.perf_counter() - t2
    counts["degenerate_removed"] += n_flat
    counts["slivers_peeled"] = 2 * n_peeled
    symmetry = {"method": "Z >= 0 half (manifold3d clip) meshed by fTetWild, mirrored",
                "half_surface_faces": int(len(HF)), "half_cap_faces": int(hcap.sum()),
                "half_tets": int(th), "half_nodes": int(nh), "cap_faces": int(capf.sum()),
                "cap_nodes": int(isS.sum()), "cap_snap_max_m": snap,
                "flat_cap_tets_removed": n_flat, "checks": checks}
    seconds = {"half_domain": t_half, "tetwild": t_tetwild, "filter_orient_peel": t_clean,
               "label_bind": t_label}
    return finish_tets(TVf, TTf, SV, SF, B, *bound, q_before=q_before, counts=counts,
                   seconds=seconds, settings=opt.settings(edge_abs, diag, tol, run),
                   mirror_size=opt.mirror_size, t0=t0, symmetry=symmetry, tmirror=tmirror,
                   tet_mirror=tet_mirror)
