"""Fixed-size stencil curvature (paper §6, Figs. 4-5): pure core, arrays in, arrays out.

At every vertex we place a stencil of ``n_dirs`` points on a circle of geodesic radius
``radius`` and *fold* it onto the surface: from the vertex, ``n_dirs`` straightest
geodesics (Polthier & Schmies) are walked across the triangles, unfolding the
direction across every crossed edge so that the angle to the edge is kept. The folded
arms then give a Taubin-1995 style estimate of the curvature tensor. Because the
stencil has a fixed size in metres and not "one ring of vertices", the estimate does
not depend on the mesh resolution: a walker may cross many small triangles or stay
inside one big triangle.

Sign convention
---------------
Curvatures are positive where the surface bends *away from* the vertex normal, i.e.
convex with respect to the normal: a sphere with outward normals has
``k1 = k2 = +1/R``; a cylinder of radius ``R`` with outward normals has ``k1 = 1/R``,
``k2 = 0``. Flipping the face orientation flips the signs (``abs_sum`` is unchanged).

Resolution independence on coarse meshes
----------------------------------------
If the triangles are larger than the stencil, a point walked on the piecewise-linear
surface lies on a flat facet, whose sag is of the order of the *edge length*, not the
stencil radius; the raw chord curvature would then depend on the triangle size. The
curvature estimate therefore lifts every stencil end point onto the Phong-tessellated
surface with shape factor 1/2 (``phong=0.5``): with exact vertex normals this
reproduces a quadratic height field (small slopes). The lift uses Max's (1999)
vertex normals (corner cross products over the squared edge lengths), which are exact
on spheres and much more accurate than area weights on irregular meshes; the tangent
plane, ``normal`` and the arm curvatures use the area-weighted normal. With 6-7 mm
edges (> the 5 mm stencil) the worst vertex error of |k1|+|k2| on an ellipsoid is
60-85 % without the lift and 0.4 % with it (2 % on an irregular mesh); with 1.5 mm
edges, 4-5 % without and 0.2 % with it.

Noise
-----
The estimate's noise is set by the position noise over ``radius**2`` (mostly the
centre vertex's own), not over the squared edge length as for one-ring estimates, so
it does not grow when the mesh is refined (bench/curvature_stencil.py).

Performance
-----------
Pure numpy: all walkers of a chunk advance one triangle per iteration; the chunks run
on :data:`MAX_THREADS` threads. About 3-4 s for 100k vertices (1.4 mm edges, 5 mm
stencil) on 2 cores.

References
----------
G. Taubin, "Estimating the tensor of curvature of a surface from a polyhedral
approximation", ICCV 1995.
K. Polthier, M. Schmies, "Straightest geodesics on polyhedral surfaces", 1998.
T. Boubekeur, M. Alexa, "Phong tessellation", SIGGRAPH Asia 2008.
N. Max, "Weights for computing vertex normals from facet normals", JGT 1999.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh

__all__ = ["Curvature", "fold_stencil", "stencil_curvature"]

#: Hard cap on the number of edge crossings per walker (pathological slivers only).
MAX_CROSSINGS = 10_000
#: Walkers advanced together (bounded temporaries; the result does not depend on it).
CHUNK = 1 << 16
#: Threads used to walk the chunks (capped by the number of CPUs).
MAX_THREADS = 2


@dataclass(frozen=True)
class Curvature:
    """Per-vertex curvature from the folded stencil.

    Attributes
    ----------
    k1, k2 : (n,) float64
        Principal curvatures, ``k1 >= k2``; positive where the surface bends away from
        ``normal`` (a sphere with outward normals: ``+1/R``). NaN where fewer than 3
        stencil arms stayed on the surface (boundaries) or the arms do not determine the
        tensor.
    d1 : (n, 3) float64
        Unit principal direction of ``k1`` (in the tangent plane); NaN like ``k1``.
        The direction of ``k2`` is ``cross(normal, d1)``.
    normal : (n, 3) float64
        Unit area-weighted vertex normal (zero for vertices without faces).
    abs_sum : (n,) float64
        ``|k1| + |k2|``, the feature measure of §6.
    n_arms : (n,) int64
        Number of stencil arms used (those that did not hit a boundary).
    """

    k1: np.ndarray
    k2: np.ndarray
    d1: np.ndarray
    normal: np.ndarray
    abs_sum: np.ndarray
    n_arms: np.ndarray


# ----------------------------------------------------------------------------- checks


def _check_options(radius, n_dirs, vertices, n):
    try:
        radius = float(radius)
        n_int = int(n_dirs)
    except (TypeError, ValueError):
        raise MeshError(f"radius and n_dirs must be numbers, got {radius!r}, {n_dirs!r}") from None
    if not np.isfinite(radius) or radius <= 0:
        raise MeshError(f"stencil radius must be a positive finite number, got {radius}")
    if n_int != n_dirs or n_int < 3:
        raise MeshError(f"n_dirs must be an integer >= 3, got {n_dirs}")
    if vertices is None:
        vertices = np.arange(n, dtype=np.int64)
    else:
        vertices = np.asarray(vertices)
        if vertices.ndim != 1 or not (
            np.issubdtype(vertices.dtype, np.integer) or vertices.size == 0
        ):
            raise MeshError("vertices must be a 1-D array of vertex indices")
        vertices = vertices.astype(np.int64)
        if vertices.size and (vertices.min() < 0 or vertices.max() >= n):
            raise MeshError(f"vertex indices out of range [0, {n})")
    return radius, n_int, vertices


# --------------------------------------------------------------------------- geometry


def _unit(X):
    """Rows of ``X`` (..., 3) scaled to unit length (zero rows stay zero)."""
    nrm = np.sqrt(np.einsum("...j,...j->...", X, X))[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(nrm > 0, X / nrm, 0.0)


class _Mesh:
    """Per-face and per-vertex quantities the walkers need (built once per call)."""

    def __init__(self, V, F):
        n = len(V)
        self.V, self.F = V, F
        A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
        cr = np.cross(B - A, C - A)  # |cr| = 2 * area, along the face normal
        cr2 = np.einsum("ij,ij->i", cr, cr)
        scale = np.ptp(V, axis=0).max() if n > 1 else 1.0
        self.good = cr2 > (1e-24 * max(scale, 1e-300) ** 4)
        # gradients of the barycentric coordinates: grad b_i = cr x e_i / |cr|^2,
        # e_i the edge opposite vertex i (counter-clockwise)
        E = np.stack([C - B, A - C, B - A], axis=1)  # (m, 3, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            G = np.cross(cr[:, None, :], E) / cr2[:, None, None]
        G[~self.good] = 0.0
        self.G = G
        # area-weighted vertex normals (cr already carries 2*area)
        N = np.zeros((n, 3))
        for c in range(3):
            N[:, c] = sum(np.bincount(F[:, i], weights=cr[:, c], minlength=n) for i in range(3))
        self.N = _unit(N)
        # Max (1999) weights for the Phong lift: exact on spheres, and more accurate
        # than area weights on irregular meshes (the lift needs accurate normals)
        Nm = np.zeros((n, 3))
        for i in range(3):
            e1 = V[F[:, (i + 1) % 3]] - V[F[:, i]]
            e2 = V[F[:, (i + 2) % 3]] - V[F[:, i]]
            den = np.einsum("ij,ij->i", e1, e1) * np.einsum("ij,ij->i", e2, e2)
            with np.errstate(invalid="ignore", divide="ignore"):
                w = np.where(self.good[:, None], cr / den[:, None], 0.0)
            for c in range(3):
                Nm[:, c] += np.bincount(F[:, i], weights=w[:, c], minlength=n)
        self.N_lift = _unit(Nm)
        self.nbr, self.nbr_he = self._adjacency(F, n, self.good)
        # corners of every vertex (CSR, increasing corner index), good faces only
        cv = F.ravel()
        corners = np.flatnonzero(np.repeat(self.good, 3))
        corners = corners[np.argsort(cv[corners], kind="stable")]
        self.corners = corners
        self.corner_ptr = np.r_[0, np.cumsum(np.bincount(cv[corners], minlength=n))]
        self.T, self.perm = _transfer(self)
        nh = self.nbr_he.ravel()
        self.entry = np.where(nh >= 0, nh % 3, 3)  # 3: no entry edge
        self.nbr_flat = self.nbr.ravel()

    @staticmethod
    def _adjacency(F, n, good):
        """Neighbour across the edge opposite local vertex i (``-1``: boundary).

        Edges with other than exactly two faces (non-manifold), and edges of
        degenerate faces, are treated as boundaries.
        """
        m = len(F)
        a = F[:, [1, 2, 0]].ravel()
        b = F[:, [2, 0, 1]].ravel()
        key = np.minimum(a, b) * np.int64(n) + np.maximum(a, b)
        order = np.argsort(key, kind="stable")
        ks = key[order]
        start = np.r_[True, ks[1:] != ks[:-1]]
        gid = np.cumsum(start) - 1
        counts = np.bincount(gid)
        first = np.flatnonzero(start)
        pairs = first[counts == 2]
        he0, he1 = order[pairs], order[pairs + 1]
        keep = good[he0 // 3] & good[he1 // 3]
        he0, he1 = he0[keep], he1[keep]
        nbr_he = np.full(3 * m, -1, dtype=np.int64)
        nbr_he[he0], nbr_he[he1] = he1, he0
        nbr = np.where(nbr_he >= 0, nbr_he // 3, -1)
        return nbr.reshape(m, 3), nbr_he.reshape(m, 3)

    def tangent_frames(self, verts):
        """Deterministic tangent basis (t1, t2) per vertex: t1 is the first incident
        edge (lowest non-degenerate face, then corner) projected onto the tangent
        plane; ``valid`` is False for vertices without faces or normal."""
        V, F, N = self.V, self.F, self.N
        lo = self.corner_ptr[verts]
        has = self.corner_ptr[verts + 1] > lo
        c = self.corners[np.where(has, lo, 0)] if self.corners.size else np.zeros_like(lo)
        other = F.ravel()[(c // 3) * 3 + (c % 3 + 1) % 3]
        nv = N[verts]
        e = V[other] - V[verts]
        t1 = e - np.einsum("ij,ij->i", e, nv)[:, None] * nv
        # fallback (isolated vertex or edge along the normal): least-aligned axis
        bad = np.linalg.norm(t1, axis=1) <= 1e-12 * np.linalg.norm(e, axis=1)
        if bad.any():
            ax = np.eye(3)[np.argmin(np.abs(nv[bad]), axis=1)]
            ax = np.where(np.linalg.norm(nv[bad], axis=1)[:, None] > 0, ax, np.eye(3)[[0]])
            t1[bad] = ax - np.einsum("ij,ij->i", ax, nv[bad])[:, None] * nv[bad]
        t1 = _unit(t1)
        t2 = np.cross(nv, t1)
        return t1, t2, has & (np.linalg.norm(nv, axis=1) > 0)


# ---------------------------------------------------------------------------- walking


def _start(mesh, verts, t1, t2, valid, n_dirs):
    """Initial face, barycentric coordinates and 3-D direction of every walker.

    Direction j has tangent-plane angle ``2*pi*(j + 1/2)/n_dirs`` from ``t1`` (the half
    step keeps the arms off the reference edge). It starts in the incident triangle
    whose corner, projected along the normal onto the tangent plane, contains it
    (closed angular intervals; ties go to corners not folded over in the projection,
    then to the lowest corner index).
    """
    V, F = mesh.V, mesh.F
    k, W = len(verts), len(verts) * n_dirs
    step = 2.0 * np.pi / n_dirs

    # incident corners of the (valid) vertices, grouped by vertex, increasing index
    c_lo, c_hi = mesh.corner_ptr[verts], mesh.corner_ptr[verts + 1]
    cnt = np.where(valid, c_hi - c_lo, 0)
    vi = np.repeat(np.arange(k), cnt)
    corner = mesh.corners[np.repeat(c_lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(cnt.sum())]
    cv = F.ravel()
    cf, ci = corner // 3, corner % 3
    p = V[cv[corner]]
    e1 = V[F[cf, (ci + 1) % 3]] - p
    e2 = V[F[cf, (ci + 2) % 3]] - p
    T1, T2 = t1[vi], t2[vi]
    a1, b1 = np.einsum("ij,ij->i", e1, T1), np.einsum("ij,ij->i", e1, T2)
    a2, b2 = np.einsum("ij,ij->i", e2, T1), np.einsum("ij,ij->i", e2, T2)
    det = a1 * b2 - b1 * a2
    tiny = 1e-14 * (np.einsum("ij,ij->i", e1, e1) + np.einsum("ij,ij->i", e2, e2))
    live = np.abs(det) > tiny
    phi1, phi2 = np.arctan2(b1, a1), np.arctan2(b2, a2)
    pos = det > 0
    lo = np.where(pos, phi1, phi2)
    span = np.mod(np.where(pos, phi2 - phi1, phi1 - phi2), 2.0 * np.pi)
    # directions (j + 1/2) * step in [lo, lo + span], as integers j (not yet mod n)
    jlo = np.ceil(lo / step - 0.5 - 1e-9).astype(np.int64)
    jhi = np.floor((lo + span) / step - 0.5 + 1e-9).astype(np.int64)
    cnt = np.where(live, np.clip(jhi - jlo + 1, 0, n_dirs), 0)
    rows = np.repeat(np.arange(corner.size), cnt)
    offs = np.arange(rows.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    js = np.mod(jlo[rows] + offs, n_dirs)
    key = vi[rows] * n_dirs + js
    big = max(corner.size, 1)
    code = (~pos[rows]).astype(np.int64) * big + rows  # rows follow the corner order
    best = np.full(W, np.iinfo(np.int64).max)
    np.minimum.at(best, key, code)
    w = np.flatnonzero(best != np.iinfo(np.int64).max)
    c_idx = best[w] % big

    f = np.zeros(W, dtype=np.int64)
    b = np.zeros((W, 3))
    d = np.zeros((W, 3))
    started = np.zeros(W, dtype=bool)
    started[w] = True
    f[w] = cf[c_idx]
    b[w, ci[c_idx]] = 1.0
    # 3-D direction in the start face whose projection has the wanted angle
    th = (np.mod(w, n_dirs) + 0.5) * step
    cs, sn = np.cos(th), np.sin(th)
    A1, B1, A2, B2, De = a1[c_idx], b1[c_idx], a2[c_idx], b2[c_idx], det[c_idx]
    al = np.clip((cs * B2 - sn * A2) / De, 0.0, None)
    be = np.clip((A1 * sn - B1 * cs) / De, 0.0, None)
    d[w] = _unit(al[:, None] * e1[c_idx] + be[:, None] * e2[c_idx])
    # walkers whose vertex has no face, or that point out of an open fan, never start
    b[~started, 0] = 1.0
    return f, b, d, started


def _transfer(mesh):
    """Per interior half-edge ``h = 3*f + i`` (edge opposite local vertex ``i`` of
    face ``f``): the 3x3 map ``T[h]`` taking a barycentric velocity in ``f`` to the
    velocity of the unfolded direction in the neighbour ``g`` (the direction keeps its
    angle to the edge), and the permutation ``perm[h]`` with ``b_g = b_f[perm[h]]`` for
    a point on the shared edge."""
    m = len(mesh.F)
    nbr_he = mesh.nbr_he.ravel()
    hs = np.flatnonzero(nbr_he >= 0)
    T = np.zeros((3 * m, 3, 3))
    perm = np.zeros((3 * m, 3), dtype=np.int64)
    for lo in range(0, hs.size, CHUNK):  # bounded temporaries
        _transfer_block(mesh, hs[lo : lo + CHUNK], nbr_he, T, perm)
    return T, perm


def _transfer_block(mesh, h, nbr_he, T, perm):
    V, F, G = mesh.V, mesh.F, mesh.G
    f, i = h // 3, h % 3
    hg = nbr_he[h]
    g, jo = hg // 3, hg % 3
    ip, iq = (i + 1) % 3, (i + 2) % 3
    pid, qid = F[f, ip], F[f, iq]
    P = V[pid]
    e = _unit(V[qid] - P)
    A_f = V[F[f, i]] - P
    O_g = V[F[g, jo]] - P
    m_f = -_unit(A_f - np.einsum("ij,ij->i", A_f, e)[:, None] * e)  # out of f
    m_g = _unit(O_g - np.einsum("ij,ij->i", O_g, e)[:, None] * e)  # into g
    # T = G_g (e e^T + m_g m_f^T) [V_f0 V_f1 V_f2], a sum of two outer products
    Gg, Vf = G[g], V[F[f]]
    u1, u2 = np.einsum("hij,hj->hi", Gg, e), np.einsum("hij,hj->hi", Gg, m_g)
    w1, w2 = np.einsum("hkj,hj->hk", Vf, e), np.einsum("hkj,hj->hk", Vf, m_f)
    T[h] = u1[:, :, None] * w1[:, None, :] + u2[:, :, None] * w2[:, None, :]
    jp = (jo + 1) % 3
    same = F[g, jp] == pid
    pos_p = np.where(same, jp, (jo + 2) % 3)
    pos_q = np.where(same, (jo + 2) % 3, jp)
    n_ = np.arange(h.size)
    pr = np.empty((h.size, 3), dtype=np.int64)
    pr[n_, jo] = i
    pr[n_, pos_p] = ip
    pr[n_, pos_q] = iq
    perm[h] = pr


def _walk(mesh, f, b, d, started, radius):
    """Advance the walkers by ``radius`` along their straightest geodesics.

    All active walkers make one triangle step (to the exit edge, or to the end point)
    per iteration; the state is the face, the barycentric position and the
    barycentric velocity of the unit-speed direction. Returns the final ``f``, ``b``
    and ``ok`` (False if a boundary edge was hit, the walker could not start, or
    :data:`MAX_CROSSINGS` was reached).
    """
    T, perm, nbr, entry = mesh.T, mesh.perm, mesh.nbr_flat, mesh.entry
    f_out, b_out = f.copy(), b.copy()
    ok = started.copy()
    wid = np.flatnonzero(started)
    fa = f[wid]
    ba = b[wid]
    va = np.einsum("wij,wj->wi", mesh.G[fa], d[wid])  # barycentric velocity
    La = np.full(wid.size, float(radius))
    ent = np.full(wid.size, 3, dtype=np.int64)  # local vertex opposite the entry edge
    not_entry = np.ones((4, 3), dtype=bool)
    not_entry[np.arange(3), np.arange(3)] = False
    it = 0
    while wid.size and it < MAX_CROSSINGS:
        it += 1
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where((va < 0) & not_entry.take(ent, axis=0), ba / -va, np.inf)
        ix = np.argmin(t, axis=1)
        rows = np.arange(wid.size)
        tmin = t[rows, ix]
        fin = ~(tmin < La)  # also catches inf / nan
        if fin.any():
            sf = np.flatnonzero(fin)
            bf = ba[sf] + La[sf, None] * va[sf]
            np.clip(bf, 0.0, None, out=bf)
            w = wid[sf]
            b_out[w] = bf / bf.sum(axis=1, keepdims=True)
            f_out[w] = fa[sf]
            sc = np.flatnonzero(~fin)
            wid, fa, ix, tmin, La = wid[sc], fa[sc], ix[sc], tmin[sc], La[sc]
            ba, va = ba[sc], va[sc]
            rows = rows[: sc.size]
        bx = ba + tmin[:, None] * va
        bx[rows, ix] = 0.0
        np.clip(bx, 0.0, None, out=bx)
        bx /= bx.sum(axis=1, keepdims=True)
        La = La - tmin
        h = fa * 3 + ix
        g = nbr.take(h)
        hit = g < 0
        if hit.any():  # boundary: stop on the boundary edge, arm unusable
            w = wid[hit]
            b_out[w], f_out[w] = bx[hit], fa[hit]
            ok[w] = False
            sc = np.flatnonzero(~hit)
            wid, h, g, bx, La, va = wid[sc], h[sc], g[sc], bx[sc], La[sc], va[sc]
            rows = rows[: sc.size]
        va = np.einsum("wij,wj->wi", T.take(h, axis=0), va)
        ba = np.take_along_axis(bx, perm.take(h, axis=0), axis=1)
        fa = g
        ent = entry.take(h)
    if wid.size:  # crossing cap reached
        b_out[wid], f_out[wid] = ba, fa
        ok[wid] = False
    return f_out, b_out, ok


def _prepare(V, F, radius, n_dirs, vertices):
    """Validate; build the walking structures. Returns ``mesh, radius, n_dirs, uniq,
    inv`` with ``uniq`` the distinct requested vertices, ``vertices == uniq[inv]``."""
    V, F = validate_mesh(V, F, name="curvature")
    radius, n_dirs, verts = _check_options(radius, n_dirs, vertices, len(V))
    uniq, inv = np.unique(verts, return_inverse=True)
    return _Mesh(V, F), radius, n_dirs, uniq, inv


def _fold_chunks(mesh, uniq, radius, n_dirs, finish):
    """Fold the stencils around ``uniq`` chunk by chunk; ``finish(sl, t1, t2, f, b, ok,
    started)`` consumes each chunk (``sl`` a slice of ``uniq``, walker arrays of
    length ``len * n_dirs``, vertex-major).

    Chunks of about :data:`CHUNK` walkers keep the temporaries small; they run on up
    to :data:`MAX_THREADS` threads (numpy releases the GIL). Chunks are independent and
    write disjoint outputs, so the result depends on neither.
    """
    per = max(CHUNK // n_dirs, 1)

    def run(lo):
        sl = slice(lo, min(lo + per, len(uniq)))
        vs = uniq[sl]
        t1, t2, valid = mesh.tangent_frames(vs)
        f, b, d, started = _start(mesh, vs, t1, t2, valid, n_dirs)
        f, b, ok = _walk(mesh, f, b, d, started, radius)
        finish(sl, t1, t2, f, b, ok, started)

    starts = range(0, len(uniq), per)
    n_threads = min(len(starts), MAX_THREADS, os.cpu_count() or 1)
    if n_threads > 1:
        with ThreadPoolExecutor(n_threads) as pool:
            list(pool.map(run, starts))
    else:
        for lo in starts:
            run(lo)


def _points(mesh, f, b, phong):
    """End points from (face, barycentric); optionally Phong-lifted (shape factor)."""
    idx = mesh.F[f]  # (W, 3)
    X = np.einsum("wi,wij->wj", b, mesh.V[idx])
    if phong:
        Nk = mesh.N_lift[idx]
        h = np.einsum("wij,wij->wi", X[:, None, :] - mesh.V[idx], Nk)
        X = X - phong * np.einsum("wi,wij->wj", b * h, Nk)
    return X


def fold_stencil(V, F, *, radius=0.005, n_dirs=8, vertices=None, phong=0.0):
    """Fold a fixed-size circular stencil onto the mesh around each vertex (Fig. 4).

    From each vertex, ``n_dirs`` straightest geodesics of length ``radius`` are walked
    across the triangles, starting in the tangent plane (area-weighted vertex normal)
    at the equally spaced angles ``2*pi*(j + 1/2)/n_dirs`` from a deterministic
    reference direction (the vertex's first incident edge, projected). At every
    crossed edge the direction is unfolded into the next triangle, keeping its angle
    to the edge. An arm that reaches a boundary (or non-manifold) edge stops there.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions.
    F : (m, 3) int64
        Triangles.
    radius : float
        Geodesic stencil radius, in the units of ``V`` (paper: 0.005 m).
    n_dirs : int
        Number of stencil arms (paper: 8), at least 3.
    vertices : (k,) int64, optional
        Stencil centres; all vertices by default.
    phong : float
        If non-zero, lift each end point onto the Phong-tessellated surface with this
        shape factor (0.5 reproduces quadratic surfaces; see the module notes).
        Default 0: the points lie on the triangles.

    Returns
    -------
    P : (k, n_dirs, 3) float64
        End points of the folded stencil arms.
    ok : (k, n_dirs) bool
        False for arms that hit a boundary edge (their point is where they stopped),
        could not start (isolated vertex, direction outside an open fan; point is the
        vertex) or exceeded :data:`MAX_CROSSINGS`.

    Raises
    ------
    MeshError
        Malformed arrays or options.

    Notes
    -----
    Vectorised over all ``k * n_dirs`` walkers: each iteration advances every active
    walker by one triangle, so the cost is ``O(k * n_dirs * crossings)``.
    """
    mesh, radius, n_dirs, uniq, inv = _prepare(V, F, radius, n_dirs, vertices)
    P = np.zeros((len(uniq), n_dirs, 3))
    OK = np.zeros((len(uniq), n_dirs), dtype=bool)

    def finish(sl, t1, t2, f, b, ok, started):
        X = _points(mesh, f, b, float(phong))
        X[~started] = mesh.V[np.repeat(uniq[sl], n_dirs)[~started]]
        P[sl] = X.reshape(-1, n_dirs, 3)
        OK[sl] = ok.reshape(-1, n_dirs)

    _fold_chunks(mesh, uniq, radius, n_dirs, finish)
    return P[inv], OK[inv]


def stencil_curvature(V, F, *, radius=0.005, n_dirs=8, vertices=None, phong=0.5):
    """Principal curvatures from the folded fixed-size stencil (§6, Taubin 1995).

    For each arm ``i`` of the folded stencil (:func:`fold_stencil`) with end point
    ``p_i`` around vertex ``p`` with unit normal ``n``, the directional normal
    curvature is ``kappa_i = -2 n.(p_i - p) / |p_i - p|**2`` (the circle through
    ``p_i`` tangent to the plane at ``p``), in the tangent direction ``T_i`` (the
    normalised tangential part of ``p_i - p``). The symmetric 2x2 curvature tensor
    ``K`` is the least-squares fit of ``kappa(T) = T^T K T`` over the arms that did
    not hit a boundary; its eigenpairs are the principal curvatures and directions.

    Parameters
    ----------
    V : (n, 3) float64
        Vertex positions.
    F : (m, 3) int64
        Triangles, consistently oriented (the orientation fixes the sign).
    radius : float
        Geodesic stencil radius in the units of ``V`` (paper: 0.005 m).
    n_dirs : int
        Number of stencil arms (paper: 8), at least 3.
    vertices : (k,) int64, optional
        Evaluate only at these vertices (outputs then have length ``k``).
    phong : float
        Phong shape factor used to lift the end points off the flat triangles; 0.5
        (default) makes the estimate independent of triangles larger than the
        stencil; 0 uses the points on the triangles as they are.

    Returns
    -------
    Curvature
        ``k1 >= k2`` (n,), ``d1`` (n, 3), ``normal`` (n, 3), ``abs_sum`` (n,),
        ``n_arms`` (n,). Sign: positive where the surface bends away from the normal
        (sphere with outward normals: ``k1 = k2 = 1/R``). NaN where fewer than 3 arms
        are usable or they leave the tensor undetermined.

    Raises
    ------
    MeshError
        Malformed arrays or options.
    """
    mesh, radius, n_dirs, uniq, inv = _prepare(V, F, radius, n_dirs, vertices)
    k = len(uniq)
    k1, k2 = np.empty(k), np.empty(k)
    d1 = np.empty((k, 3))
    n_arms = np.empty(k, dtype=np.int64)

    def finish(sl, t1, t2, f, b, ok, started):
        X = _points(mesh, f, b, float(phong)).reshape(-1, n_dirs, 3)
        k1[sl], k2[sl], d1[sl], n_arms[sl] = _fit(
            mesh.V[uniq[sl]], mesh.N[uniq[sl]], t1, t2, X, ok.reshape(-1, n_dirs), radius
        )

    _fold_chunks(mesh, uniq, radius, n_dirs, finish)
    k1, k2 = k1[inv], k2[inv]
    return Curvature(
        k1=k1,
        k2=k2,
        d1=d1[inv],
        normal=mesh.N[uniq][inv],
        abs_sum=np.abs(k1) + np.abs(k2),
        n_arms=n_arms[inv],
    )


def _fit(p, nv, t1, t2, X, ok, radius):
    """Least-squares curvature tensor from the arms ``X`` (k, a, 3) around ``p`` (k, 3):
    returns ``k1, k2, d1, n_arms``."""
    k = len(p)
    D = X - p[:, None, :]
    h = np.einsum("kaj,kj->ka", D, nv)
    x = np.einsum("kaj,kj->ka", D, t1)
    y = np.einsum("kaj,kj->ka", D, t2)
    r2 = x * x + y * y
    d2 = r2 + h * h
    use = ok & (r2 > (1e-6 * radius) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        kap = np.where(use, -2.0 * h / d2, 0.0)
        r = np.sqrt(r2)
        c = np.where(use, x / r, 0.0)
        s = np.where(use, y / r, 0.0)
    wgt = use.astype(np.float64)
    A = np.stack([c * c, 2.0 * c * s, s * s], axis=-1) * wgt[..., None]  # (k, a, 3)
    M = np.einsum("kai,kaj->kij", A, A)
    rhs = np.einsum("kai,ka->ki", A, kap)
    n_arms = use.sum(axis=1).astype(np.int64)
    ev = np.linalg.eigvalsh(M)
    solvable = (n_arms >= 3) & (ev[:, 0] > 1e-8 * np.maximum(ev[:, 2], 1e-300))
    sol = np.full((k, 3), np.nan)
    if solvable.any():
        sol[solvable] = np.linalg.solve(M[solvable], rhs[solvable][..., None])[..., 0]
    a, bb, dd = sol[:, 0], sol[:, 1], sol[:, 2]
    mean = 0.5 * (a + dd)
    rad = np.hypot(0.5 * (a - dd), bb)
    phi = 0.5 * np.arctan2(2.0 * bb, a - dd)
    d1 = np.cos(phi)[:, None] * t1 + np.sin(phi)[:, None] * t2
    return mean + rad, mean - rad, d1, n_arms
