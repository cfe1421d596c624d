"""Surface Poisson (§8): linear exactness, second order at curve crossings, caching."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla
from scipy.spatial import Delaunay, cKDTree

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson import surface


def plane_mesh(n, *, jitter=0.2, seed=0, half=1.0):
    """Delaunay mesh of a jittered ``n x n`` grid on ``[-half, half]^2`` (z = 0)."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-half, half, n + 1)
    X, Y = np.meshgrid(x, x, indexing="ij")
    P = np.c_[X.ravel(), Y.ravel()]
    h = 2 * half / n
    interior = (np.abs(P) < half - 1e-9).all(1)
    P[interior] += rng.uniform(-jitter, jitter, (interior.sum(), 2)) * h
    tri = Delaunay(P)
    V = np.c_[P, np.zeros(len(P))]
    return V, tri.simplices.astype(np.int64), tri, ~interior


def circle_curve(tri, radius, npts, center=(0.05, -0.03)):
    th = np.linspace(0, 2 * np.pi, npts, endpoint=False) + 0.123
    Q = np.c_[center[0] + radius * np.cos(th), center[1] + radius * np.sin(th)]
    return Q, *locate(tri.points, tri.simplices, Q)


def locate(P2, F, Q):
    """Face id and barycentric coordinates of 2D points ``Q`` in the planar mesh ``(P2, F)``."""
    A = P2[F]                                                # (m, 3, 2)
    M = np.stack([A[:, 0] - A[:, 2], A[:, 1] - A[:, 2]], axis=2)
    Minv = np.linalg.inv(M)
    _, cand = cKDTree(A.mean(1)).query(Q, k=12)              # (p, 12)
    b2 = np.einsum("pkij,pkj->pki", Minv[cand], Q[:, None] - A[cand, 2])
    b = np.concatenate([b2, 1 - b2.sum(2, keepdims=True)], axis=2)
    best = np.argmax(b.min(2), axis=1)
    r = np.arange(len(Q))
    return cand[r, best].astype(np.int64), b[r, best]


def test_linear_field_exact_on_plane():
    V, F, tri, border = plane_mesh(24)
    Q, f, bary = circle_curve(tri, 0.6, 60)
    cr = surface.curve_crossings(V, F, f, bary, closed=True)
    assert len(cr.edges) > 20
    assert ((cr.theta > 0) & (cr.theta < 1)).all()
    a, b = np.array([[0.7, -1.3, 0.0], [2.0, 0.5, 0.0], [-0.4, 0.9, 0.0]]), np.array([0.3, -1, 2])
    lin = lambda X: X @ a.T + b
    Q3 = np.c_[Q, np.zeros(len(Q))]
    dv = np.flatnonzero(border)
    S = surface.build_surface_system(V, F, crossings=cr, dirichlet_vertices=dv)
    u = surface.solve(S, cr.values(lin(Q3)), lin(V[S.dvert]))
    assert np.abs(u - lin(V)).max() < 1e-10


def test_linear_field_exact_on_tilted_plane_crossings_given():
    V, F, tri, border = plane_mesh(12, seed=3)
    R = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    V3 = V @ R.T + [1.0, 2.0, 3.0]
    edges, _, _ = surface.dual_lengths(V3, F)
    rng = np.random.default_rng(2)
    pick = rng.choice(len(edges), 25, replace=False)
    theta = rng.uniform(0.01, 0.99, 25)
    X = V3[edges[pick, 0]] + theta[:, None] * (V3[edges[pick, 1]] - V3[edges[pick, 0]])
    cr = surface.Crossings(edges=edges[pick][:, ::-1], theta=1 - theta)   # reversed orientation
    lin = lambda P: P @ np.array([0.5, -0.25, 2.0]) + 1.5
    dv = np.flatnonzero(border)
    S = surface.build_surface_system(V3, F, crossings=cr, dirichlet_vertices=dv)
    u = surface.solve(S, lin(X), lin(V3[S.dvert]))
    assert np.abs(u - lin(V3)).max() < 1e-10


def _disk_error(n):
    V, F, tri, border = plane_mesh(n, jitter=0.0)
    Q, f, bary = circle_curve(tri, 0.77, 8 * n)
    cr = surface.curve_crossings(V, F, f, bary, closed=True)
    exact = lambda X: np.exp(X[:, 0]) * np.sin(X[:, 1])
    S = surface.build_surface_system(V, F, crossings=cr, dirichlet_vertices=np.flatnonzero(border))
    # values at the crossing points themselves: tests the Gibou treatment at arbitrary theta
    u = surface.solve(S, exact(cr.point), exact(V[S.dvert]))
    r = np.linalg.norm(V[:, :2] - [0.05, -0.03], axis=1)
    inside = r < 0.7
    return np.abs(u - exact(V))[inside].max()


def test_second_order_at_curve_crossings():
    errs = [_disk_error(n) for n in (16, 32, 64, 128)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    print("surface disk e^x sin y: max errors", errs, "observed orders", orders)
    assert (orders > 1.7).all()


def _sphere_error(sub):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=sub)
    V, F = np.asarray(m.vertices), np.asarray(m.faces, np.int64)
    edges, _, _ = surface.dual_lengths(V, F)
    # u(polar angle) = log tan(phi/2) is harmonic on the unit sphere; Dirichlet on two latitudes
    crs, pts = [], []
    for z0 in (-0.55, 0.6):
        zi, zj = V[edges[:, 0], 2], V[edges[:, 1], 2]
        m_ = (zi - z0) * (zj - z0) < 0
        th = (z0 - zi[m_]) / (zj[m_] - zi[m_])
        crs.append((edges[m_], th))
        pts.append(V[edges[m_, 0]] + th[:, None] * (V[edges[m_, 1]] - V[edges[m_, 0]]))
    cr = surface.Crossings(np.vstack([c[0] for c in crs]), np.concatenate([c[1] for c in crs]))
    P = np.vstack(pts)
    exact = lambda X: np.log(np.tan(0.5 * np.arctan2(np.linalg.norm(X[:, :2], axis=1), X[:, 2])))
    S = surface.build_surface_system(V, F, crossings=cr)
    u = surface.solve(S, exact(P))
    band = (V[:, 2] > -0.5) & (V[:, 2] < 0.55)
    return np.abs(u[band] - exact(V[band])).max()


def test_sphere_convergence():
    errs = [_sphere_error(s) for s in (3, 4, 5)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    print("surface sphere log tan(phi/2): max errors", errs, "observed orders", orders)
    assert errs[-1] < errs[0] / 8


@pytest.mark.parametrize("method", ["splu", "cg-ilu"])
def test_cached_factorization_matches_direct_solve(method):
    V, F, tri, border = plane_mesh(20, seed=5)
    Q, f, bary = circle_curve(tri, 0.5, 40)
    cr = surface.curve_crossings(V, F, f, bary, closed=True)
    rng = np.random.default_rng(0)
    g = rng.normal(size=(len(Q), 3))
    S = surface.build_surface_system(V, F, crossings=cr, dirichlet_vertices=[0, 7], method=method)
    gd = rng.normal(size=(2, 3))
    u = surface.solve(S, cr.values(g), gd)
    rhs = S.Bc @ cr.values(g) + S.Bd @ gd
    direct = sla.spsolve(S.solver.A.tocsc(), rhs)
    assert np.abs(u[S.free] - direct).max() < 1e-10 * max(1, np.abs(direct).max())
    assert np.abs(u[S.dvert] - gd).max() == 0
    S2 = surface.SurfaceSystem.from_arrays(S.to_arrays())
    assert all(isinstance(v, np.ndarray) for v in S.to_arrays().values())
    u2 = surface.solve(S2, cr.values(g), gd)
    assert np.abs(u2 - u).max() < 1e-10 * max(1, np.abs(u).max())


def test_matrix_is_symmetric_positive_definite():
    V, F, tri, border = plane_mesh(10, jitter=0.35, seed=9)
    Q, f, bary = circle_curve(tri, 0.5, 30)
    cr = surface.curve_crossings(V, F, f, bary, closed=True)
    S = surface.build_surface_system(V, F, crossings=cr)
    K = S.solver.A.toarray()
    assert np.abs(K - K.T).max() < 1e-12
    assert np.linalg.eigvalsh(K).min() > 0


def test_control_areas_sum_to_area():
    V, F, *_ = plane_mesh(8)
    _, _, A = surface.dual_lengths(V, F)
    assert abs(A.sum() - 4.0) < 1e-12


def test_region_without_dirichlet_raises():
    V, F, *_ = plane_mesh(6)
    with pytest.raises(MeshError):
        surface.build_surface_system(V, F)


def test_bad_crossing_edge_raises():
    V, F, *_ = plane_mesh(6)
    with pytest.raises(MeshError):
        surface.build_surface_system(V, F, crossings=surface.Crossings(np.array([[0, 40]]), np.array([0.5])))
