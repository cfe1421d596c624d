"""Inverted triangles of the morphed skin and their repair (§8).

A triangle is inverted when its normal points against the target's level-set normal at
its barycentre (and, with the prior, against its template normal too); repairs act on a
few rings around the inverted triangles so the rest of the fit is kept. Last, where the
skin crosses itself, the displacement is smoothed in template space so both sides of the
template's gap move together.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from anatomorph.tasks.geometry import face_normals, self_intersecting_faces

from anatomorph.tasks.target.surface_morph.meshops import adjacency, closest_points, grow
from anatomorph.tasks.target.surface_morph.snap import _harmonic_fill


def inverted_faces(V: np.ndarray, F: np.ndarray, normal_fn, face_mask: np.ndarray | None = None,
                   *, phi_fn=None, depth: float = 0.003, far: float = 0.005,
                   prior: np.ndarray | None = None) -> np.ndarray:
    """(m,) bool: face normal · level-set normal at the barycentre <= 0 (within ``face_mask``).

    With ``phi_fn`` (points -> signed distance), faces whose barycentre is deeper than
    ``depth`` inside the shrink-wrap are not tested: there (the bottom of a pocket the wrap
    bridges, the mouth bag of a scan) the level-set normal is not a surface normal.

    With ``prior`` ((m, 3) face normals of the template in the same frame), a face counts
    as inverted only when it points against its prior normal too. The level-set normal
    alone is no surface normal where the skin creases more tightly than the grid resolves
    (lip line, mouth and eye corners): there the exact correspondence of an HM08 head fails
    the level-set test on 67-318 triangles, and passes the combined test with 0-1
    (bench/surface_fit.py ``--truth``). Faces more than ``far`` outside the shrink-wrap
    (with ``phi_fn``; the completed part of a partial scan) are tested against the prior
    alone.
    """
    m = np.ones(len(F), bool) if face_mask is None else face_mask.copy()
    if not m.any():
        return m
    idx = np.flatnonzero(m)
    fn = np.cross(V[F[idx, 1]] - V[F[idx, 0]], V[F[idx, 2]] - V[F[idx, 0]])
    c = V[F[idx]].mean(1)
    ln = normal_fn(c)
    bad = np.einsum("ij,ij->i", fn, ln) <= 0.0
    if phi_fn is not None:
        ph = phi_fn(c)
        bad &= ph > -depth
    if prior is not None:
        against_prior = np.einsum("ij,ij->i", fn, np.asarray(prior)[idx]) <= 0.0
        bad &= against_prior
        if phi_fn is not None:
            # away from the target (the part of a partial scan the second Poisson solve
            # completes) the level set says nothing: the prior alone decides
            bad |= against_prior & (ph > far)
    m[idx] = bad
    return m


def relax_springs(V: np.ndarray, A: sp.csr_matrix, region: np.ndarray) -> np.ndarray:
    """Zero-length springs (uniform graph Laplacian) over ``region`` with every
    non-region neighbour fixed: each free vertex goes to the mean of its neighbours."""
    free = np.flatnonzero(region)
    if len(free) == 0:
        return V.copy()
    deg = np.asarray(A.sum(1)).ravel()
    L = (sp.diags(deg) - A).tocsr()
    fixed = ~region
    Lff = L[free][:, free].tocsc()
    rhs = -(L[free][:, np.flatnonzero(fixed)] @ V[fixed])
    import scipy.sparse.linalg as sla
    X = V.copy()
    # a region without a fixed neighbour would be singular: regularise lightly
    Lff = Lff + sp.eye(len(free)) * 1e-9
    X[free] = sla.splu(Lff).solve(np.ascontiguousarray(rhs + 1e-9 * V[free]))
    return X


def repair_inversions(V: np.ndarray, F: np.ndarray, movable: np.ndarray, normal_fn, resnap, *,
                      check: np.ndarray | None = None, phi_fn=None, rings: int = 1,
                      max_iter: int = 8, grow_rings: bool = False, base: np.ndarray | None = None,
                      prior: np.ndarray | None = None):
    """Relax-and-resnap the regions around inverted faces (Fig. 10 inset).

    Parameters
    ----------
    movable : (n,) bool — vertices the repair may move (snapped outer skin)
    check : (m,) bool — faces that can be tested (default: all)
    grow_rings : widen the region by one ring per pass
    prior : (m, 3) or None — template face normals (see :func:`inverted_faces`)
    base : (n, 3) or None — relax the offsets from this shape (e.g. the Poisson morph)
        instead of the positions (zero-length springs on ``V - base``)
    normal_fn : (k, 3) canonical points -> (k, 3) unit level-set normals
    resnap : callable ``(V, region_mask) -> V`` putting the region's vertices back on the target

    Returns
    -------
    V : (n, 3) the pass with the fewest inverted faces, counts : list of inverted-face
        counts (before each pass, and after the last)
    """
    n = len(V)
    A = adjacency(F, n)
    fmask = movable[F].all(1)
    if check is not None:
        fmask &= check
    counts = []
    X = V.copy()
    best, best_n = X, None
    for it in range(max_iter):
        inv = inverted_faces(X, F, normal_fn, fmask, phi_fn=phi_fn, prior=prior)
        counts.append(int(inv.sum()))
        if best_n is None or counts[-1] < best_n:
            best, best_n = X, counts[-1]
        if not inv.any():
            break
        seed = np.zeros(n, bool)
        seed[F[inv].ravel()] = True
        region = grow(seed, A, rings + (it if grow_rings else 0)) & movable
        if base is None:
            Xr = relax_springs(X, A, region)
        else:
            Xr = base + relax_springs(X - base, A, region)
        Y = resnap(Xr, region)
        # keep the relaxed (unsnapped) position where the re-snap folds a triangle again
        bad = inverted_faces(Y, F, normal_fn, fmask & region[F].any(1), phi_fn=phi_fn, prior=prior)
        back = np.zeros(n, bool)
        back[F[bad].ravel()] = True
        back &= region
        Y[back] = Xr[back]
        X = Y
    else:
        counts.append(int(inverted_faces(X, F, normal_fn, fmask, phi_fn=phi_fn, prior=prior).sum()))
        if best_n is None or counts[-1] < best_n:
            best, best_n = X, counts[-1]
    return best, counts


def reference_normals(normal_fn, Vt: np.ndarray, Ft: np.ndarray):
    """Normal function for the inversion test: the level-set normal, except where it
    disagrees with the target's own closest face (the level-set grid cannot resolve
    folds thinner than a cell, e.g. eyelids, lip corners): there the face normal."""
    fnt = face_normals(Vt, Ft)

    def fn(P):
        n = normal_fn(P)
        _, fi, _, _ = closest_points(P, Vt, Ft)
        nt = fnt[fi]
        return np.where((np.einsum("ij,ij->i", n, nt) > 0.0)[:, None], n, nt)
    return fn



def _template_patch(V: np.ndarray, X: np.ndarray, A: sp.csr_matrix, region: np.ndarray) -> np.ndarray:
    """``X`` with ``region`` replaced by the template's own patch ``V[region]``, moved by the
    similarity that best fits the patch's one-ring outside the region onto ``X``, then
    blended into the surroundings by a harmonic correction of the seam mismatch. A
    similarity turning less than 90 degrees keeps every face of the patch along its
    template normal."""
    from scipy.sparse.csgraph import connected_components
    from anatomorph.tasks.template.bones.core import similarity_fit

    Y = X.copy()
    idx = np.flatnonzero(region)
    if len(idx) == 0:
        return Y
    _, lab = connected_components(A[idx][:, idx], directed=False)
    for c in range(lab.max() + 1):                  # one similarity per patch
        reg = np.zeros(len(X), bool)
        reg[idx[lab == c]] = True
        ring = grow(reg, A, 1) & ~reg
        if ring.sum() < 3:
            continue
        s, R, t = similarity_fit(V[ring], X[ring])
        both = reg | ring
        P = s * V @ R.T + t
        # the ring's mismatch, spread harmonically into the patch (ring vertices stay on X)
        D = np.zeros_like(X)
        D[ring] = X[ring] - P[ring]
        D = _harmonic_fill(D, A, ring, both)
        Y[reg] = P[reg] + D[reg]
    return Y



def untangle_region(V: np.ndarray, X: np.ndarray, F: np.ndarray, region: np.ndarray,
                    face_normal_fn, *, prior: np.ndarray | None = None,
                    min_area_frac: float = 0.25, smooth: float = 0.1,
                    rounds: int = 3, maxiter: int = 300) -> np.ndarray:
    """``X`` with the ``region`` vertices moved so that every triangle touching them faces
    its reference direction: a direct untangling by optimisation (in the spirit of
    Knupp's and Escobar's mesh untangling), for folds no relaxation removes.

    Minimises, over the free vertices (everything outside ``region`` fixed at ``X``),
    ``sum_f max(0, eps_f - a_f)^2 / eps_f^2 + smooth * sum_edges |d_ij - d0_ij|^2 / h^2``
    where ``a_f`` is triangle ``f``'s area projected on its reference normal
    (``face_normal_fn(centroids, face_ids)``: unit vectors, re-evaluated each round),
    ``eps_f = min_area_frac`` times its template area (``V``), ``d_ij`` the edge vectors
    and ``d0_ij`` those of ``X`` (the fold is pulled out with a smooth displacement, the
    rest of the patch keeps its shape), ``h`` the median template edge. L-BFGS-B with the
    analytic gradient; ``rounds`` restarts with the normals re-evaluated where the
    triangles moved to.

    With ``prior`` ((m, 3) template face normals), ``a_f`` is the larger of the two
    projected areas (on the reference normal and on the prior): the inversion test
    (:func:`inverted_faces` with ``prior``) flags a triangle only when it points against
    both, and inside a crease the target's reference normal flips between the two sides
    of the crease as the triangle moves (the lips of a mouth corner thinner than the
    level-set grid: the closest target face is on the opposite lip), while the prior does
    not move. The margin ``eps_f`` makes the repaired triangle face that way by a real
    amount (a quarter of its template area projected), not by a rounding error.
    """
    from scipy.optimize import minimize

    Y = np.asarray(X, np.float64).copy()
    free = np.flatnonzero(region)
    if len(free) == 0:
        return Y
    fsel = np.flatnonzero(region[F].any(1))
    Fr = F[fsel]
    tv = np.cross(V[Fr[:, 1]] - V[Fr[:, 0]], V[Fr[:, 2]] - V[Fr[:, 0]])
    eps = min_area_frac * 0.5 * np.linalg.norm(tv, axis=1)
    eps = np.maximum(eps, 1e-12)
    E = np.unique(np.sort(np.concatenate([Fr[:, [0, 1]], Fr[:, [1, 2]], Fr[:, [2, 0]]]), 1), axis=0)
    h2 = float(np.median(np.sum((V[E[:, 0]] - V[E[:, 1]]) ** 2, 1)))
    Np = None if prior is None else np.asarray(prior, np.float64)[fsel]
    for _ in range(rounds):
        Nf = face_normal_fn(Y[Fr].mean(1), fsel)
        D0 = Y[E[:, 0]] - Y[E[:, 1]]
        base = Y.copy()

        def fun(z):
            P = base.copy()
            P[free] = z.reshape(-1, 3)
            e1 = P[Fr[:, 1]] - P[Fr[:, 0]]
            e2 = P[Fr[:, 2]] - P[Fr[:, 0]]
            cr = np.cross(e1, e2)
            a = 0.5 * np.einsum("ij,ij->i", Nf, cr)
            Nu = Nf
            if Np is not None:   # either orientation passes: pull towards the nearer one
                ap = 0.5 * np.einsum("ij,ij->i", Np, cr)
                use_p = ap > a
                a = np.where(use_p, ap, a)
                Nu = np.where(use_p[:, None], Np, Nf)
            viol = np.maximum(eps - a, 0.0) / eps
            f = float(np.sum(viol ** 2))
            ga = -2.0 * viol / eps                      # d f / d a
            g1 = 0.5 * np.cross(e2, Nu) * ga[:, None]
            g2 = 0.5 * np.cross(Nu, e1) * ga[:, None]
            G = np.zeros_like(P)
            np.add.at(G, Fr[:, 1], g1)
            np.add.at(G, Fr[:, 2], g2)
            np.add.at(G, Fr[:, 0], -(g1 + g2))
            R = (P[E[:, 0]] - P[E[:, 1]]) - D0
            f += smooth * float(np.sum(R ** 2)) / h2
            gr = 2.0 * smooth * R / h2
            np.add.at(G, E[:, 0], gr)
            np.add.at(G, E[:, 1], -gr)
            return f, G[free].ravel()

        res = minimize(fun, Y[free].ravel(), jac=True, method="L-BFGS-B",
                       options={"maxiter": maxiter})
        Y[free] = res.x.reshape(-1, 3)
    return Y


def _smoothed_displacement(V: np.ndarray, D: np.ndarray, idx: np.ndarray, sigma: float,
                           tree: cKDTree) -> np.ndarray:
    """Gaussian mean (in template space, width ``sigma``) of the displacements ``D`` around
    the template vertices ``V[idx]``."""
    out = np.empty((len(idx), 3))
    for k, js in enumerate(tree.query_ball_point(V[idx], 3.0 * sigma)):
        js = np.asarray(js, np.int64)
        w = np.exp(-np.sum((V[js] - V[idx[k]]) ** 2, 1) / (2.0 * sigma * sigma))
        out[k] = w @ D[js] / w.sum()
    return out


def separate_self_intersections(V: np.ndarray, X: np.ndarray, F: np.ndarray, *,
                                sigma: float = 1e-3, rings: int = 2, max_iter: int = 8,
                                A: sp.csr_matrix | None = None) -> tuple[np.ndarray, list[int]]:
    """``(Y, counts)``: the morphed skin ``X`` with its self-intersections removed by
    smoothing the displacement ``X - V`` *in template space* where they are.

    The template skin ``V`` does not cross itself, but its closed lips and eyelids are
    0.07 mm apart (and its nostrils and ear folds a few mm): where both sides snap onto
    the one surface of a target's closed mouth or eyes (or onto a crease the level set
    does not resolve), a displacement that differs across that gap by more than the gap
    pushes one side through the other. A map ``x -> x + d(x)`` is one-to-one where the
    gradient of ``d`` is small, so in a region around the crossing triangles (``rings``
    rings of their vertices, growing by one per pass) the displacement is replaced by
    its Gaussian mean over every template vertex within 3 ``sigma`` *in space* (both lips,
    both lids: they then move together and keep their template gap), blended back into
    the unchanged displacement over two more rings. Repeated while triangles still cross
    (pymeshlab's test, :func:`self_intersecting_faces`), ``sigma`` 1.5x wider per pass,
    up to ``max_iter`` passes; the pass with the fewest crossings is returned. A skin
    that does not cross itself comes back unchanged (the same array values).
    ``counts``: crossing triangles before each pass (and after the last)."""
    V = np.asarray(V, np.float64)
    Y = np.asarray(X, np.float64).copy()
    A = adjacency(F, len(V)) if A is None else A
    tree = cKDTree(V)
    si = self_intersecting_faces(Y, F)
    counts = [int(si.sum())]
    best = (counts[0], Y.copy())
    for it in range(max_iter if si.any() else 0):
        seed = np.zeros(len(V), bool)
        seed[F[si].ravel()] = True
        core_ = grow(seed, A, rings + it)
        r1 = grow(core_, A, 1) & ~core_
        r2 = grow(core_ | r1, A, 1) & ~(core_ | r1)
        idx = np.flatnonzero(core_ | r1 | r2)
        D = Y - V
        Ds = _smoothed_displacement(V, D, idx, sigma * 1.5 ** it, tree)
        a = np.where(core_[idx], 1.0, np.where(r1[idx], 2.0 / 3.0, 1.0 / 3.0))[:, None]
        Y[idx] = V[idx] + a * Ds + (1.0 - a) * D[idx]
        si = self_intersecting_faces(Y, F)
        counts.append(int(si.sum()))
        if counts[-1] < best[0]:
            best = (counts[-1], Y.copy())
        if not si.any():
            break
    return best[1], counts

