"""§8: finite-volume, area-weighted Laplacian on the template skin with curve Dirichlet data.

Discretisation (paper §8)
-------------------------
* Control area ``A_i`` = one third of the areas of the triangles incident to vertex ``i``.
* Flux between neighbours ``F_ij = L_ij (u_j - u_i) / |x_j - x_i|``; ``A_i ∇²u = Σ_j F_ij``.
* ``L_ij`` is the length of the dual edge: the segments from the edge midpoint to the
  **circumcentres** of the two adjacent triangles (each measured in its triangle's plane,
  signed: negative when the circumcentre lies beyond the edge, i.e. the opposite angle is
  obtuse), so ``L_ij / |x_j - x_i| = (cot α_ij + cot β_ij) / 2`` — the cotangent
  Laplacian. Circumcentres, not centroids: the dual segment is then perpendicular to the
  edge, so the flux is the exact normal flux of a linear field, and the discrete
  Laplacian of a linear function vanishes on any planar mesh (with centroids it does so
  only on very regular meshes).
* Dirichlet at correspondence curves (Gibou, Fedkiw, Cheng & Kang 2002): a curve crossing
  edge ``i-j`` at fraction ``θ`` from ``i`` decouples ``i`` and ``j``; vertex ``i`` gets the flux
  ``L_ij (u_Γ - u_i) / (θ |x_j - x_i|)`` (``L_ij/(θh)`` on the diagonal, the value on the right-hand
  side), ``j`` likewise with ``1 - θ``. Each cut edge then adds ``L_ij/h`` times a positive
  semi-definite 2×2 block to the full cotangent matrix, so the system stays symmetric
  positive definite; a cut edge with a negative dual length (non-Delaunay) is given
  ``L_ij = 0`` to keep that guarantee. Several crossings on one edge: each end uses the
  nearest. ``θ`` is clamped to ``≥ 1e-6``.
* Plain vertex Dirichlet constraints (snapped vertices, §8.1) are eliminated.

Per target only the values change: ``u = solve(system, crossing_values, vertex_values)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import validate_mesh
from anatomorph.tasks.poisson.linsolve import SPDSolver, csr_from_arrays, csr_to_arrays

THETA_MIN = 1e-6


@dataclass
class Crossings:
    """Where correspondence curves cross mesh edges.

    edges : (c, 2) int64 — the crossed edge ``(i, j)``
    theta : (c,) float64 — fraction along ``i -> j`` of the crossing, in (0, 1)
    W : (c, p) csr or None — linear interpolation weights from the curve points' values to
        the crossings' values (``crossing_values = W @ point_values``)
    point : (c, 3) float64 or None — the crossing positions
    """

    edges: np.ndarray
    theta: np.ndarray
    W: sp.csr_matrix | None = None
    point: np.ndarray | None = None

    def values(self, point_values: np.ndarray) -> np.ndarray:
        """``(c, k)`` crossing values from per-curve-point values ``(p, k)``."""
        if self.W is None:
            raise MeshError("these crossings carry no curve interpolation weights")
        return np.asarray(self.W @ np.asarray(point_values, np.float64))


@dataclass
class SurfaceSystem:
    """Precomputed surface Poisson system.

    n : number of mesh vertices
    free : (nf,) int64 — unknown vertices; dvert : (nd,) int64 — Dirichlet vertices
    solver : SPDSolver on ``K (nf, nf)``
    Bc : (nf, c) csr — crossing values → RHS; Bd : (nf, nd) csr — vertex values → RHS
    areas : (n,) float64 — control areas ``A_i``
    edges : (E, 2) int64, dual : (E,) float64 — the edges and their dual lengths ``L_ij``
    cross_edges : (c, 2) int64, cross_theta : (c,) float64 — the crossings used
    """

    n: int
    free: np.ndarray
    dvert: np.ndarray
    solver: SPDSolver
    Bc: sp.csr_matrix
    Bd: sp.csr_matrix
    areas: np.ndarray
    edges: np.ndarray
    dual: np.ndarray
    cross_edges: np.ndarray
    cross_theta: np.ndarray

    def to_arrays(self) -> dict:
        d = {"n": np.array(self.n, np.int64), "free": self.free, "dvert": self.dvert,
             "areas": self.areas, "edges": self.edges, "dual": self.dual,
             "cross_edges": self.cross_edges, "cross_theta": self.cross_theta}
        d.update(self.solver.to_arrays("K"))
        d.update(csr_to_arrays(self.Bc, "Bc"))
        d.update(csr_to_arrays(self.Bd, "Bd"))
        return d

    @classmethod
    def from_arrays(cls, d: dict) -> "SurfaceSystem":
        return cls(n=int(d["n"]), free=np.asarray(d["free"]), dvert=np.asarray(d["dvert"]),
                   solver=SPDSolver.from_arrays(d, "K"), Bc=csr_from_arrays(d, "Bc"),
                   Bd=csr_from_arrays(d, "Bd"), areas=np.asarray(d["areas"]),
                   edges=np.asarray(d["edges"]), dual=np.asarray(d["dual"]),
                   cross_edges=np.asarray(d["cross_edges"]),
                   cross_theta=np.asarray(d["cross_theta"]))


def dual_lengths(V: np.ndarray, F: np.ndarray):
    """Unique edges ``(E, 2)`` (i < j), circumcentric dual lengths ``L (E,)``, control areas ``(n,)``."""
    V, F = validate_mesh(V, F, name="surface Poisson")
    T = V[F]
    L_all, E_all = [], []
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        a = T[:, i] - T[:, k]
        b = T[:, j] - T[:, k]
        cr = np.linalg.norm(np.cross(a, b), axis=1)
        cot = np.einsum("ij,ij->i", a, b) / np.maximum(cr, 1e-300)
        elen = np.linalg.norm(T[:, j] - T[:, i], axis=1)
        L_all.append(0.5 * elen * cot)     # midpoint -> circumcentre, signed
        E_all.append(np.sort(F[:, [i, j]], axis=1))
    E_all = np.concatenate(E_all)
    L_all = np.concatenate(L_all)
    edges, inv = np.unique(E_all, axis=0, return_inverse=True)
    inv = inv.ravel()
    L = np.bincount(inv, weights=L_all, minlength=len(edges))
    area = 0.5 * np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1)
    A = np.bincount(F.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(V))
    return edges, L, A


def build_surface_system(V: np.ndarray, F: np.ndarray, *, crossings: Crossings | None = None,
                         dirichlet_vertices: np.ndarray | None = None, method: str = "splu",
                         rtol: float = 1e-12) -> SurfaceSystem:
    """Precompute the surface Poisson system (matrix, RHS operators, factorization).

    Parameters
    ----------
    V : (n, 3) float64, F : (m, 3) int64
    crossings : curve/edge crossings (see :func:`curve_crossings`), or None
    dirichlet_vertices : (nd,) int64 vertex ids with prescribed values, or None
    method : linear solver, see :mod:`tasks.poisson.linsolve`
    """
    V, F = validate_mesh(V, F, name="surface Poisson")
    n = len(V)
    edges, L, A = dual_lengths(V, F)
    h = np.linalg.norm(V[edges[:, 1]] - V[edges[:, 0]], axis=1)
    if (h <= 0).any():
        raise MeshError("mesh has zero-length edges")
    if crossings is None:
        crossings = Crossings(np.zeros((0, 2), np.int64), np.zeros(0))
    ce = np.asarray(crossings.edges, np.int64).reshape(-1, 2)
    th = np.asarray(crossings.theta, np.float64).ravel()
    if len(ce) != len(th) or ((th < 0) | (th > 1)).any():
        raise MeshError("crossings need one theta in [0, 1] per edge")
    # orient every crossing along its sorted edge
    flip = ce[:, 0] > ce[:, 1]
    ces = np.sort(ce, axis=1)
    ths = np.where(flip, 1.0 - th, th)
    key_all = edges[:, 0] * n + edges[:, 1]
    ckey = ces[:, 0] * n + ces[:, 1]
    pos = np.searchsorted(key_all, ckey)
    pos = np.minimum(pos, len(key_all) - 1)
    if len(ckey) and (key_all[pos] != ckey).any():
        raise MeshError("a crossing names a pair of vertices that is not a mesh edge")
    cut = np.zeros(len(edges), bool)
    cut[pos] = True
    w = L / h
    # uncut edges: cotangent couplings
    ue = edges[~cut]
    uw = w[~cut]
    rows = [ue[:, 0], ue[:, 1], ue[:, 0], ue[:, 1]]
    cols = [ue[:, 1], ue[:, 0], ue[:, 0], ue[:, 1]]
    vals = [-uw, -uw, uw, uw]
    # cut edges: nearest crossing per end, Gibou diagonal + RHS
    c = len(ckey)
    brow, bcol, bval = [], [], []
    if c:
        for end, frac in ((0, ths), (1, 1.0 - ths)):
            order = np.lexsort((frac, pos))
            first = np.r_[True, pos[order][1:] != pos[order][:-1]]
            sel = order[first]
            e = pos[sel]
            coef = np.maximum(L[e], 0.0) / (np.maximum(frac[sel], THETA_MIN) * h[e])
            node = ces[sel, end]
            rows.append(node); cols.append(node); vals.append(coef)
            brow.append(node); bcol.append(sel); bval.append(coef)
    K = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n)).tocsr()
    Bfull = sp.coo_matrix((np.concatenate(bval) if bval else np.zeros(0),
                           (np.concatenate(brow) if brow else np.zeros(0, int),
                            np.concatenate(bcol) if bcol else np.zeros(0, int))),
                          shape=(n, c)).tocsr()
    dv = np.unique(np.asarray(dirichlet_vertices if dirichlet_vertices is not None else [],
                              np.int64))
    if len(dv) and (dv.min() < 0 or dv.max() >= n):
        raise MeshError("Dirichlet vertex ids out of range")
    isd = np.zeros(n, bool)
    isd[dv] = True
    used = np.zeros(n, bool)
    used[F.ravel()] = True
    free = np.flatnonzero(~isd & used)
    Kff = K[free][:, free].tocsr()
    Bd = (-K[free][:, dv]).tocsr()
    Bc = Bfull[free].tocsr()
    # every region needs a Dirichlet condition
    if len(free):
        has_bc = (np.diff(Bc.indptr) > 0) | (np.diff(Bd.indptr) > 0)
        offd = Kff - sp.diags(Kff.diagonal())
        offd.eliminate_zeros()
        ncomp, lab = connected_components(offd, directed=False)
        ok = np.zeros(ncomp, bool)
        ok[lab[has_bc]] = True
        if not ok.all():
            raise MeshError(f"{int((~ok[lab]).sum())} vertices in {int((~ok).sum())} regions have "
                            "no Dirichlet condition (no curve or fixed vertex reaches them)")
    solver = SPDSolver(Kff, method=method, rtol=rtol)
    return SurfaceSystem(n=n, free=free, dvert=dv, solver=solver, Bc=Bc, Bd=Bd, areas=A,
                         edges=edges, dual=L, cross_edges=ces, cross_theta=ths)


def solve(system: SurfaceSystem, crossing_values: np.ndarray | None = None,
          vertex_values: np.ndarray | None = None) -> np.ndarray:
    """Solve for several right-hand sides at once.

    Parameters
    ----------
    crossing_values : (c, k) float64 — ``u_Γ`` at each crossing (order of the crossings given
        to the build), e.g. ``crossings.values(curve_point_displacements)``
    vertex_values : (nd, k) float64 — values at the Dirichlet vertices (sorted id order,
        ``system.dvert``)

    Returns
    -------
    u : (n, k) float64 (``(n,)`` if the values were 1-D)
    """
    c = system.Bc.shape[1]
    nd = len(system.dvert)
    one = False
    cols = []
    for name, val, cnt in (("crossing_values", crossing_values, c), ("vertex_values", vertex_values, nd)):
        if val is None:
            if cnt:
                raise MeshError(f"{name} missing: the system has {cnt} of them")
            continue
        val = np.asarray(val, np.float64)
        one = one or val.ndim == 1
        val2 = val.reshape(len(val), -1)
        if len(val2) != cnt or not np.isfinite(val2).all():
            raise MeshError(f"{name} must be {cnt} finite rows, got shape {val.shape}")
        cols.append(val2.shape[1])
    k = cols[0] if cols else 1
    gc = np.zeros((c, k)) if crossing_values is None else np.asarray(crossing_values, float).reshape(c, -1)
    gd = np.zeros((nd, k)) if vertex_values is None else np.asarray(vertex_values, float).reshape(nd, -1)
    rhs = system.Bc @ gc + system.Bd @ gd
    u = np.zeros((system.n, k))
    u[system.free] = system.solver.solve(rhs)
    u[system.dvert] = gd
    return u[:, 0] if one else u


_ADJ_CACHE: dict[bytes, tuple[int, dict]] = {}


def _face_adjacency(F):
    """Map sorted edge key -> up to two faces (memoised per face array: a curve walked
    segment by segment asks for the same mesh's adjacency many times)."""
    import hashlib

    h = hashlib.sha1(np.ascontiguousarray(F, np.int64).tobytes()).digest()
    if h not in _ADJ_CACHE:
        if len(_ADJ_CACHE) > 4:
            _ADJ_CACHE.clear()
        _ADJ_CACHE[h] = _face_adjacency_uncached(F)
    return _ADJ_CACHE[h]


def _face_adjacency_uncached(F):
    n = int(F.max()) + 1
    E = np.concatenate([np.sort(F[:, [1, 2]], 1), np.sort(F[:, [2, 0]], 1), np.sort(F[:, [0, 1]], 1)])
    fid = np.tile(np.arange(len(F)), 3)
    key = E[:, 0] * n + E[:, 1]
    adj: dict[int, list[int]] = {}
    for kk, f in zip(key.tolist(), fid.tolist()):
        adj.setdefault(kk, []).append(f)
    return n, adj


def _bary_in_plane(Tf, x):
    """Barycentric coordinates of ``x`` projected onto the plane of triangle ``Tf (3, 3)``."""
    e1, e2 = Tf[1] - Tf[0], Tf[2] - Tf[0]
    G = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    r = x - Tf[0]
    u, v = np.linalg.solve(G, [e1 @ r, e2 @ r])
    return np.array([1.0 - u - v, u, v])


def curve_crossings(V: np.ndarray, F: np.ndarray, faces: np.ndarray, bary: np.ndarray, *,
                    closed: bool = False, max_steps: int = 100000,
                    skipped: list | None = None) -> Crossings:
    """Edges crossed by a polyline on the surface, with ``θ`` and interpolation weights.

    The polyline's points are ``(faces[p], bary[p])``; between consecutive points the walk
    goes straight across the triangles (the target point projected into each triangle's
    plane), recording every crossed edge. The crossing value is the linear interpolation
    (by walked length) of the two points' values: ``Crossings.values(point_values)``.

    Parameters
    ----------
    faces : (p,) int64, bary : (p, 3) float64
    closed : join the last point to the first
    skipped : if a list, a segment that cannot be walked (it crosses a fold of the mesh) is
        left out and its ``(a, b)`` appended, instead of raising :class:`MeshError`
    """
    V, F = validate_mesh(V, F, name="surface Poisson")
    faces = np.asarray(faces, np.int64)
    bary = np.asarray(bary, np.float64)
    p = len(faces)
    if bary.shape != (p, 3) or p < 2:
        raise MeshError("a curve needs at least two (face, barycentric) points")
    n, adj = _face_adjacency(F)
    X = np.einsum("pi,pij->pj", bary, V[F[faces]])
    edges, theta, pts, wr, wc, wv = [], [], [], [], [], []
    segs = [(a, a + 1) for a in range(p - 1)] + ([(p - 1, 0)] if closed else [])
    for a, b in segs:
        try:
            f, beta, fb, xb = int(faces[a]), bary[a].copy(), int(faces[b]), X[b]
            entry = -1
            walked, xcur = 0.0, X[a]
            seg_cross = []
            steps = 0
            while f != fb:
                steps += 1
                if steps > max_steps:
                    raise MeshError(f"curve segment {a}->{b} could not be walked across the mesh")
                Tf = V[F[f]]
                bq = _bary_in_plane(Tf, xb)
                dbeta = bq - beta
                s = np.full(3, np.inf)
                for k in range(3):
                    if k != entry and dbeta[k] < -1e-15:
                        s[k] = beta[k] / -dbeta[k]
                k = int(np.argmin(s))
                i, j = int(F[f, (k + 1) % 3]), int(F[f, (k + 2) % 3])
                key = min(i, j) * n + max(i, j)
                nbrs = [g for g in adj.get(key, []) if g != f]
                if not np.isfinite(s[k]) or s[k] >= 1.0:
                    # the projected target lies in this face: step into fb if it is adjacent
                    shared = None
                    for kk in range(3):
                        ii, jj = int(F[f, (kk + 1) % 3]), int(F[f, (kk + 2) % 3])
                        if fb in adj.get(min(ii, jj) * n + max(ii, jj), []):
                            shared = kk
                    if shared is None:
                        raise MeshError(f"curve segment {a}->{b} leaves the surface; resample the curve")
                    k = shared
                    i, j = int(F[f, (k + 1) % 3]), int(F[f, (k + 2) % 3])
                    key = min(i, j) * n + max(i, j)
                    nbrs = [fb]
                    e = Tf[(k + 2) % 3] - Tf[(k + 1) % 3]
                    tj = np.clip((xb - Tf[(k + 1) % 3]) @ e / (e @ e), 1e-9, 1 - 1e-9)
                    newb = np.zeros(3); newb[(k + 1) % 3] = 1 - tj; newb[(k + 2) % 3] = tj
                else:
                    newb = beta + s[k] * dbeta
                    newb[k] = 0.0
                    newb = np.maximum(newb, 0.0)
                    newb /= newb.sum()
                if not nbrs:
                    raise MeshError(f"curve segment {a}->{b} runs off a boundary edge")
                xc = newb @ Tf
                walked += np.linalg.norm(xc - xcur)
                xcur = xc
                tj = newb[(k + 2) % 3] / (newb[(k + 1) % 3] + newb[(k + 2) % 3])
                seg_cross.append((i, j, tj, xc, walked))
                g = nbrs[0]
                # barycentrics of the crossing point in the new face
                beta = np.zeros(3)
                loc = {int(v): m for m, v in enumerate(F[g])}
                beta[loc[i]] = 1 - tj
                beta[loc[j]] = tj
                entry = 3 - loc[i] - loc[j]
                f = g
        except MeshError:
            if skipped is None:
                raise
            skipped.append((a, b))
            continue
        total = walked + np.linalg.norm(xb - xcur)
        for i, j, tj, xc, wl in seg_cross:
            t = wl / total if total > 0 else 0.5
            edges.append((i, j)); theta.append(tj); pts.append(xc)
            r = len(edges) - 1
            wr += [r, r]; wc += [a, b]; wv += [1 - t, t]
    c = len(edges)
    W = sp.csr_matrix((wv, (wr, wc)), shape=(c, p))
    return Crossings(edges=np.asarray(edges, np.int64).reshape(-1, 2),
                     theta=np.asarray(theta, np.float64),
                     W=W, point=np.asarray(pts, np.float64).reshape(-1, 3))
