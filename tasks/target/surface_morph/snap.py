"""Two-way snap of the morphed template onto the target (§8, Fig. 10).

Target samples are projected onto the morphed template and each template vertex moves by
the weighted mean of the offsets of the samples that landed on its triangles, then onto
the target along its normal: sampling both ways keeps the template's spacing where a
one-way closest-point projection would bunch vertices at creases.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from anatomorph.tasks.geometry import face_normals, vertex_normals

from anatomorph.tasks.target.surface_morph.meshops import (adjacency, boundary_vertex_mask, closest_points,
                                                        project_along_normals)


@dataclass
class SnapResult:
    V : np.ndarray          # (n, 3) snapped positions (unsnapped vertices unchanged)
    snapped: np.ndarray     # (n,) bool
    n_samples: int          # target samples that found a correspondence
    n_fallback: int         # snapped vertices no sample reached (interpolated offsets)


_SAMPLE_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6],
                         [1 / 6, 1 / 6, 2 / 3]])


def _target_samples(Vt, Ft, valid_t):
    """Target vertices and four points per face (so a coarse target still reaches every
    template vertex), with their normals."""
    fv = valid_t[Ft].all(1)
    Fv = Ft[fv]
    C = np.einsum("sk,fkj->fsj", _SAMPLE_BARY, Vt[Fv]).reshape(-1, 3)
    fn = np.repeat(face_normals(Vt, Fv), len(_SAMPLE_BARY), axis=0)
    P = np.vstack([Vt[valid_t], C])
    N = np.vstack([vertex_normals(Vt, Ft)[valid_t], fn])
    return P, N


def envelope_faces(Vt: np.ndarray, Ft: np.ndarray, phi_fn, offset: float) -> np.ndarray:
    """(m,) bool: the target triangles on the scan's outer envelope -- the point ``offset``
    out along the face normal is outside the shrink-wrapped level set ``phi_fn`` (> 0).
    The others face an enclosed or slit-narrow space: a scan's own mouth bag, eye sockets,
    the back of a nostril. On HM08 head 7008 the cheek snapped onto the scan's mouth bag
    20 mm inside, a fold of the skin that cut the jaw (12 skin-jaw crossings; 0 when only
    these faces are snapped onto). Off by default (``surface_morph.envelope_mm`` = 0): on
    the 16 development heads it also changed the creature's morph so that its jaw and left
    eye no longer cleared the skin (and in that batch one head's lid muscle fell under its
    rule, which fTetWild's run-to-run variance also does without it)."""
    Vt = np.asarray(Vt, np.float64)
    Ft = np.asarray(Ft, np.int64)
    if len(Ft) == 0:
        return np.zeros(0, bool)
    return np.asarray(phi_fn(Vt[Ft].mean(1) + float(offset) * face_normals(Vt, Ft))) > 0.0


def envelope_target(Vt: np.ndarray, Ft: np.ndarray, phi_fn, offset: float):
    """The target cut to its outer envelope (:func:`envelope_faces`) and compacted to the
    kept faces' vertices (the snap samples every target vertex): ``(Vt, Ft, n_left_out)``.
    When no face or every face is on the envelope the target comes back unchanged."""
    env = envelope_faces(Vt, Ft, phi_fn, offset)
    if not env.any() or env.all():
        return Vt, Ft, 0
    used = np.unique(Ft[env].ravel())
    remap = np.full(len(Vt), -1, np.int64)
    remap[used] = np.arange(len(used))
    return Vt[used], remap[Ft[env]], int((~env).sum())


def _harmonic_fill(D: np.ndarray, A: sp.csr_matrix, known: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Values ``D`` on ``region & ~known`` replaced by the graph-harmonic interpolation of
    the ``known`` values (uniform weights, only through region vertices)."""
    import scipy.sparse.linalg as sla

    unk = np.flatnonzero(region & ~known)
    if len(unk) == 0:
        return D
    Ar = A.multiply(region[:, None]).multiply(region[None, :]).tocsr()
    deg = np.asarray(Ar.sum(1)).ravel()
    L = (sp.diags(deg) - Ar).tocsr()
    kn = np.flatnonzero(region & known)
    Luu = L[unk][:, unk] + sp.eye(len(unk)) * 1e-9
    rhs = -(L[unk][:, kn] @ D[kn]) + 1e-9 * D[unk]
    out = D.copy()
    out[unk] = sla.splu(Luu.tocsc()).solve(np.ascontiguousarray(rhs))
    return out


def snap(Vm: np.ndarray, F: np.ndarray, snappable: np.ndarray, Vt: np.ndarray, Ft: np.ndarray, *,
         target_valid: np.ndarray | None = None, max_dist: float = 0.02, min_cos: float = 0.0,
         boundary_clearance: float = 0.002) -> SnapResult:
    """Two-way snap of the morphed template ``(Vm, F)`` onto the target ``(Vt, Ft)``.

    Parameters
    ----------
    Vm : (n, 3) float64 — morphed template; F : (m, 3) int64
    snappable : (n,) bool — vertices allowed to move
    Vt : (nt, 3) float64, Ft : (mt, 3) int64 — target (canonical)
    target_valid : (nt,) bool — target vertices that may be used (ear boxes excluded)
    max_dist : a correspondence farther than this is ignored
    min_cos : normals of the two surfaces must agree better than this
    boundary_clearance : a template vertex whose closest target point lies within this of
        the target's open boundary has no counterpart (partial scans)
    """
    Vm = np.asarray(Vm, np.float64)
    n = len(Vm)
    if target_valid is None:
        target_valid = np.ones(len(Vt), bool)
    sf = snappable[F].all(1)
    out = Vm.copy()
    if not sf.any():
        return SnapResult(out, np.zeros(n, bool), 0, 0)
    Fs = F[sf]
    fn_m = face_normals(Vm, Fs)
    # (1) target -> morphed template: barycentric correspondences
    P, N = _target_samples(Vt, Ft, target_valid)
    d, fi, B, C = closest_points(P, Vm, Fs)
    ok = (d <= max_dist) & (np.einsum("ij,ij->i", N, fn_m[fi]) > min_cos)
    off = (P - C)[ok]
    W = B[ok]
    tri = Fs[fi[ok]]
    wsum = np.zeros(n)
    dsum = np.zeros((n, 3))
    for k in range(3):
        np.add.at(wsum, tri[:, k], W[:, k])
        np.add.at(dsum, tri[:, k], W[:, k, None] * off)
    # (2) which template vertices have a counterpart on the target
    Ftv = Ft[target_valid[Ft].all(1)]
    if len(Ftv) == 0:
        return SnapResult(out, np.zeros(n, bool), 0, 0)
    cand = np.flatnonzero(snappable)
    dt, ft, Bt, Ct = closest_points(Vm[cand], Vt, Ftv)
    vn_m = vertex_normals(Vm, F)[cand]
    has = (dt <= max_dist) & (np.einsum("ij,ij->i", vn_m, face_normals(Vt, Ftv)[ft]) > min_cos)
    bmask = boundary_vertex_mask(Ftv, len(Vt))
    if bmask.any():
        # closest point on the open boundary of the scan: no counterpart
        E = np.sort(np.concatenate([Ftv[:, [1, 2]], Ftv[:, [2, 0]], Ftv[:, [0, 1]]]), 1)
        u, inv, cnt = np.unique(E, axis=0, return_inverse=True, return_counts=True)
        bedge = (cnt[inv.ravel()] == 1).reshape(3, -1).T          # (faces, 3): edge opposite k
        on_edge = (bedge[ft] & (Bt < 1e-9)).any(1)
        corner = np.take_along_axis(Ftv[ft], np.argmax(Bt, 1)[:, None], 1)[:, 0]
        on_vert = (Bt.max(1) > 1 - 1e-9) & bmask[corner]
        near = np.zeros(len(cand), bool)
        if boundary_clearance > 0:
            be = u[cnt == 1]
            ts = np.linspace(0, 1, 9)[:, None, None]
            BP = (Vt[be[:, 0]][None] * (1 - ts) + Vt[be[:, 1]][None] * ts).reshape(-1, 3)
            db, _ = cKDTree(BP).query(Ct)
            near = db <= boundary_clearance
        has &= ~(on_edge | on_vert | near)
    snapped = np.zeros(n, bool)
    snapped[cand[has]] = True
    reached = snapped & (wsum > 1e-3)
    D = np.zeros((n, 3))
    D[reached] = dsum[reached] / wsum[reached, None]
    # vertices no sample reached: harmonic interpolation of their neighbours' offsets
    D = _harmonic_fill(D, adjacency(F, n), reached, snapped)
    out[snapped] = Vm[snapped] + D[snapped]
    # (3) onto the target surface, along the normals
    idx = np.flatnonzero(snapped)
    out[idx] = project_along_normals(out[idx], vertex_normals(out, F)[idx], Vt, Ftv)
    return SnapResult(out, snapped, int(ok.sum()), int((snapped & ~reached).sum()))

