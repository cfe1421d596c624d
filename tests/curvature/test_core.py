"""Analytic oracles for the fixed-size stencil curvature (§6, Figs. 4-5)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from anatomorph.tasks.target.curvature.core import Curvature, fold_stencil, stencil_curvature
from anatomorph.tasks.errors import MeshError

RADIUS = 0.005  # the paper's stencil radius (m)

# Tolerances on estimated quantities are the worst error measured on each case times
# 2.5-3.5, rounded (the measured figure is given next to each), so that a change that
# makes the estimate a few times worse fails. Tolerances on what is exact up to rounding
# (rigid motions, planes, unit vectors) stay at rounding level: 1e-12 where the measured
# rounding error is 1e-16..1e-13, or about 50x a larger measured rounding error (rounding
# differs between machines and BLAS builds, unlike the estimates' error).


# ----------------------------------------------------------------------------- meshes


def make_icosphere(subdivisions, radius):
    """Icosphere ``(V, F)`` with outward faces, centred at the origin."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def grid(nx, ny, spacing, *, height=None, jitter=0.0, seed=0):
    """Triangulated grid centred at the origin, faces counter-clockwise seen from +z.

    ``height(x, y)`` gives z; ``jitter`` moves interior vertices in x, y by up to
    ``jitter * spacing`` (an irregular mesh of the same surface).
    """
    x = (np.arange(nx) - (nx - 1) / 2) * spacing
    y = (np.arange(ny) - (ny - 1) / 2) * spacing
    X, Y = np.meshgrid(x, y, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel()])
    if jitter:
        rng = np.random.default_rng(seed)
        inner = ((X > x[0]) & (X < x[-1]) & (Y > y[0]) & (Y < y[-1])).ravel()
        P[inner] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) * spacing
    Z = np.zeros(len(P)) if height is None else height(P[:, 0], P[:, 1])
    V = np.column_stack([P, Z])
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    a = (i * ny + j).ravel()
    b, c, d = a + ny, a + ny + 1, a + 1
    F = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return V, F.astype(np.int64)


def tube(radius, length, n_theta, n_z):
    """Open cylinder about the z axis, outward-facing triangles."""
    th = 2 * np.pi * np.arange(n_theta) / n_theta
    z = np.linspace(-length / 2, length / 2, n_z)
    T, Z = np.meshgrid(th, z, indexing="ij")
    V = np.column_stack([radius * np.cos(T.ravel()), radius * np.sin(T.ravel()), Z.ravel()])
    i, j = np.meshgrid(np.arange(n_theta), np.arange(n_z - 1), indexing="ij")
    a = (i * n_z + j).ravel()
    b = (((i + 1) % n_theta) * n_z + j).ravel()
    F = np.concatenate([np.column_stack([a, b, b + 1]), np.column_stack([a, b + 1, a + 1])])
    return V, F.astype(np.int64)


def perturbed_sphere(subdivisions, radius, amount, seed=0):
    """Icosphere with vertices moved randomly by up to ``amount`` edge lengths, then
    projected back onto the sphere: an irregular mesh of the exact sphere."""
    V, F = make_icosphere(subdivisions, radius)
    edge = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).mean()
    rng = np.random.default_rng(seed)
    V = V + rng.uniform(-amount, amount, V.shape) * edge
    V = radius * V / np.linalg.norm(V, axis=1, keepdims=True)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.all(np.einsum("ij,ij->i", fn, V[F].mean(axis=1)) > 0)  # no folded triangles
    return V, F


def ellipsoid(subdivisions, axes, amount=0.0, seed=0):
    """(Irregular, like :func:`perturbed_sphere`) ellipsoid with semi-axes ``axes``,
    and its exact mean and Gaussian curvature at the vertices (outward normals)."""
    V, F = perturbed_sphere(subdivisions, 1.0, amount, seed)
    a2 = np.asarray(axes, dtype=np.float64) ** 2
    V = V * np.sqrt(a2)
    q = (V**2 / a2**2).sum(axis=1)
    H = (a2.sum() - (V**2).sum(axis=1)) / (2 * np.prod(a2) * q**1.5)
    K = 1 / (np.prod(a2) * q**2)
    return V, F, H, K


def interior(V, margin):
    """Vertices of a centred grid at least ``margin`` from its border (x, y)."""
    lim = np.abs(V[:, :2]).max(axis=0) - margin
    return np.flatnonzero((np.abs(V[:, 0]) < lim[0]) & (np.abs(V[:, 1]) < lim[1]))


# ----------------------------------------------------------------------------- spheres


# worst relative errors measured on the coarse mesh at R = 2, 5, 10 cm: |k1| + |k2|
# 4.2e-5, 2.9e-4, 1.3e-3; k1 and k2 1.6e-4, 3.4e-4, 1.6e-3 (the larger the sphere, the
# longer its edges against the stencil and the more the arms rely on the Phong lift); on
# the fine mesh: |k1| + |k2| 2.1e-6, 1.5e-6, 4.8e-6, k1 and k2 1.2e-5, 1.1e-5, 1.0e-5
@pytest.mark.parametrize("R,rtol_sum,rtol_k,fine_sum", [(0.02, 1.5e-4, 5e-4, 6e-6), (0.05, 1e-3, 1e-3, 5e-6),
                                                        (0.1, 5e-3, 5e-3, 1.5e-5)])
def test_sphere_every_vertex_at_two_resolutions(R, rtol_sum, rtol_k, fine_sum):
    # 2562 and 40962 vertices; icosphere subdivision keeps the coarse vertices as the
    # fine mesh's first ones, so the two estimates can be compared vertex by vertex
    Vc, Fc = make_icosphere(4, R)
    Vf, Ff = make_icosphere(6, R)
    assert np.allclose(Vf[: len(Vc)], Vc)
    cc = stencil_curvature(Vc, Fc, radius=RADIUS)
    cf = stencil_curvature(Vf, Ff, radius=RADIUS)
    for c, tol_sum, tol_k in ((cc, rtol_sum, rtol_k), (cf, fine_sum, 3.5e-5)):
        assert isinstance(c, Curvature)
        assert np.all(np.isfinite(c.abs_sum))
        np.testing.assert_allclose(c.abs_sum, 2 / R, rtol=tol_sum)
        # positive with outward normals (sign convention), umbilic
        assert np.all(c.k2 > 0) and np.all(c.k1 >= c.k2)
        np.testing.assert_allclose(c.k1, 1 / R, rtol=tol_k)
        np.testing.assert_allclose(c.k2, 1 / R, rtol=tol_k)
        np.testing.assert_allclose(np.einsum("ij,ij->i", c.d1, c.normal), 0, atol=1e-12)  # measured 2.8e-16
        np.testing.assert_allclose(np.linalg.norm(c.d1, axis=1), 1, atol=1e-12)
        assert np.all(c.n_arms == 8)
    np.testing.assert_allclose(cf.abs_sum[: len(Vc)], cc.abs_sum, rtol=rtol_sum)


@pytest.mark.parametrize("R,rtol", [(0.02, 1e-3), (0.05, 7e-4)])  # measured 3.1e-4, 2.3e-4
def test_irregular_sphere(R, rtol):
    V, F = perturbed_sphere(5, R, 0.3, seed=1)
    el = np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2)
    assert el.max() / el.min() > 3  # really irregular
    c = stencil_curvature(V, F, radius=RADIUS)
    np.testing.assert_allclose(c.abs_sum, 2 / R, rtol=rtol)


def test_sphere_endpoints_at_geodesic_distance_radius():
    R = 0.05
    V, F = make_icosphere(6, R)
    vid = np.arange(0, len(V), 97)
    P, ok = fold_stencil(V, F, radius=RADIUS, vertices=vid)
    assert P.shape == (len(vid), 8, 3) and ok.all()
    chord = np.linalg.norm(P - V[vid, None, :], axis=2)
    np.testing.assert_allclose(chord, 2 * R * np.sin(RADIUS / (2 * R)), rtol=1e-4)  # measured 3.4e-5
    # straightest geodesics: each pair of opposite arms lies on one great circle,
    # i.e. in the plane through the centre spanned by the vertex and one end point
    n = np.cross(V[vid], P[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    off = np.einsum("kj,kj->k", n, P[:, 4] - V[vid])
    assert np.abs(off).max() < 5e-4 * RADIUS  # measured 1.8e-4
    # end points lie on the triangles (inside the sphere: the facets' sag, 3.5e-6 m), the
    # Phong-lifted ones on it (measured 3.8e-10 m off)
    Pl, _ = fold_stencil(V, F, radius=RADIUS, vertices=vid, phong=0.5)
    assert np.abs(np.linalg.norm(P, axis=2) - R).max() < 1e-5
    assert np.abs(np.linalg.norm(Pl, axis=2) - R).max() < 1e-9


def test_coarse_sphere_stencil_inside_one_ring():
    # edge ~7 mm > stencil radius: arms stay in the first triangle; the Phong lift
    # keeps the estimate accurate, the raw points on the facets do not
    R = 0.1
    V, F = make_icosphere(4, R)
    P, ok = fold_stencil(V, F, radius=RADIUS)
    assert ok.all()
    c = stencil_curvature(V, F, radius=RADIUS)
    np.testing.assert_allclose(c.abs_sum, 2 / R, rtol=4e-3)  # measured 1.3e-3
    raw = stencil_curvature(V, F, radius=RADIUS, phong=0.0)
    assert np.abs(raw.abs_sum * R / 2 - 1).max() > 0.4  # measured 0.82


def test_flipped_orientation_flips_sign():
    # (the reference direction changes with the orientation, so the arms sample other
    # directions: equal only up to the estimate's accuracy)
    V, F = make_icosphere(4, 0.05)
    c = stencil_curvature(V, F, radius=RADIUS)
    cflip = stencil_curvature(V, F[:, ::-1], radius=RADIUS)
    assert np.all(cflip.k1 < 0)
    np.testing.assert_allclose(cflip.k1, -c.k2, rtol=4e-4)  # measured 1.3e-4
    np.testing.assert_allclose(cflip.k2, -c.k1, rtol=2.5e-4)  # measured 8.3e-5
    np.testing.assert_allclose(cflip.normal, -c.normal, atol=1e-12)
    np.testing.assert_allclose(cflip.abs_sum, c.abs_sum, rtol=2e-4)  # measured 6.3e-5


# ------------------------------------------------------------------------------ planes


@pytest.mark.parametrize("spacing,jitter", [(0.001, 0.0), (0.0007, 0.3), (0.02, 0.0)])
def test_plane_zero_curvature_and_endpoints_at_radius(spacing, jitter):
    # spacing 0.02 > radius: the arms stay inside one big triangle
    n = max(int(0.03 / spacing), 4)
    V, F = grid(n, n, spacing, jitter=jitter, seed=2)
    vid = interior(V, RADIUS + 1e-9)
    assert vid.size
    P, ok = fold_stencil(V, F, radius=RADIUS, vertices=vid)
    assert ok.all()
    np.testing.assert_allclose(np.linalg.norm(P - V[vid, None, :], axis=2), RADIUS,
                               rtol=4e-11)  # measured 7.7e-13 (irregular)
    np.testing.assert_allclose(P[..., 2], 0.0, atol=1e-15)
    # equally spaced directions
    D = P[..., :2] - V[vid, None, :2]
    ang = np.arctan2(D[..., 1], D[..., 0])
    step = np.mod(np.diff(ang, axis=1), 2 * np.pi)
    np.testing.assert_allclose(step, 2 * np.pi / 8, atol=2e-11)  # measured 5.1e-13 (irregular)
    c = stencil_curvature(V, F, radius=RADIUS, vertices=vid)
    assert np.abs(c.k1).max() < 1e-9 and np.abs(c.k2).max() < 1e-9
    np.testing.assert_allclose(c.normal, [[0, 0, 1]] * len(vid), atol=1e-12)


def test_plane_boundary_arms_are_masked():
    V, F = grid(21, 21, 0.001)
    P, ok = fold_stencil(V, F, radius=RADIUS)
    c = stencil_curvature(V, F, radius=RADIUS)
    far = interior(V, RADIUS + 1e-9)
    # the arms are at 22.5 degrees off the grid axes: they reach r cos(22.5) across
    near = np.setdiff1d(np.arange(len(V)), interior(V, RADIUS * np.cos(np.pi / 8) - 1e-9))
    assert ok[far].all() and not ok[near].all(axis=1).any()
    # stopped arms end on the border, never outside
    assert np.abs(P[..., :2]).max() <= 0.01 + 1e-12
    np.testing.assert_array_equal(c.n_arms, ok.sum(axis=1))
    # corner vertex: 2 arms enter the quarter plane -> no estimate
    corner = 0
    assert ok[corner].sum() < 3
    assert np.isnan(c.k1[corner]) and np.isnan(c.abs_sum[corner]) and np.isnan(c.d1[corner]).all()
    # edge vertices keep >= 3 arms and stay flat
    fine = (c.n_arms >= 3) & ~np.isin(np.arange(len(V)), far)
    assert fine.any()
    assert np.nanmax(np.abs(c.k1[fine])) < 1e-9


# ---------------------------------------------------------------- cylinder and saddle


def test_cylinder():
    R = 0.02
    V, F = tube(R, 0.06, 96, 41)  # ~1.3 x 1.5 mm quads
    vid = np.flatnonzero(np.abs(V[:, 2]) < 0.03 - RADIUS - 1e-3)
    c = stencil_curvature(V, F, radius=RADIUS, vertices=vid)
    np.testing.assert_allclose(c.k1, 1 / R, rtol=6e-3)  # measured 2.0e-3
    assert np.abs(c.k2).max() < 2.5e-4 / R  # measured 7.9e-5 / R
    # k1 direction: around the axis
    assert np.abs(c.d1[:, 2]).max() < 8e-4  # measured 2.6e-4
    # near the open ends, arms hit the boundary
    _, ok = fold_stencil(V, F, radius=RADIUS, vertices=np.flatnonzero(V[:, 2] == V[:, 2].max()))
    assert not ok.all()


# measured worst relative error of k1, k2: 3.1e-4 (regular), 6.8e-4 (irregular)
@pytest.mark.parametrize("jitter,rtol", [(0.0, 1e-3), (0.3, 2e-3)])
def test_saddle_at_origin(jitter, rtol):
    a = 5.0  # z = a (x^2 - y^2): principal curvatures +-2a at the origin
    V, F = grid(41, 41, 0.0005, height=lambda x, y: a * (x**2 - y**2), jitter=jitter, seed=3)
    o = int(np.argmin(np.linalg.norm(V[:, :2], axis=1)))
    if jitter:  # put a vertex exactly at the origin
        V[o] = 0.0
    c = stencil_curvature(V, F, radius=RADIUS, vertices=[o])
    np.testing.assert_allclose(c.k1, 2 * a, rtol=rtol)
    np.testing.assert_allclose(c.k2, -2 * a, rtol=rtol)
    # (irregular: measured 4.9e-4)
    np.testing.assert_allclose(c.normal[0], [0, 0, 1], atol=1e-12 if not jitter else 1.5e-3)
    # with the +z normal the surface bends away along y: k1 (>0) direction is y
    assert abs(c.d1[0, 1]) > 1 - 4e-7  # measured 1 - 1.2e-7 (irregular), exactly 1 (regular)


# --------------------------------------------------------------------------- invariance


def test_rigid_motion_invariance():
    V, F = perturbed_sphere(4, 0.04, 0.2, seed=4)
    V = V * np.array([1.0, 0.8, 0.6])  # ellipsoid: non-umbilic, directions matter
    c = stencil_curvature(V, F, radius=RADIUS)
    Rm = Rotation.random(random_state=5).as_matrix()
    t = np.array([0.3, -0.1, 0.2])
    cr = stencil_curvature(V @ Rm.T + t, F, radius=RADIUS)
    # the same mesh moved: the arms sample the same directions, so the estimate is the
    # same up to rounding (measured 2.0e-12 of the largest curvature, normals 1.4e-14,
    # directions 1 - 5.6e-16)
    scale = np.abs(c.k1).max()
    np.testing.assert_allclose(cr.k1, c.k1, atol=1e-10 * scale)
    np.testing.assert_allclose(cr.k2, c.k2, atol=1e-10 * scale)
    np.testing.assert_allclose(cr.normal, c.normal @ Rm.T, atol=1e-12)
    aniso = c.k1 - c.k2 > 0.05 * scale
    dots = np.abs(np.einsum("ij,ij->i", cr.d1[aniso], c.d1[aniso] @ Rm.T))
    assert dots.min() > 1 - 1e-12


def test_subset_matches_full_and_deterministic():
    V, F = perturbed_sphere(3, 0.03, 0.2, seed=6)
    full = stencil_curvature(V, F, radius=RADIUS)
    again = stencil_curvature(V, F, radius=RADIUS)
    np.testing.assert_array_equal(full.k1, again.k1)
    vid = np.array([5, 0, 17, 5])
    sub = stencil_curvature(V, F, radius=RADIUS, vertices=vid)
    np.testing.assert_array_equal(sub.k1, full.k1[vid])
    np.testing.assert_array_equal(sub.d1, full.d1[vid])
    P, ok = fold_stencil(V, F, radius=RADIUS)
    Ps, oks = fold_stencil(V, F, radius=RADIUS, vertices=vid)
    np.testing.assert_array_equal(Ps, P[vid])
    np.testing.assert_array_equal(oks, ok[vid])


def test_n_dirs_option():
    V, F = make_icosphere(4, 0.05)
    # measured 2.5e-4, 3.6e-4, 2.4e-4
    for n_dirs, rtol in ((3, 7.5e-4), (6, 1e-3), (12, 7.5e-4)):
        P, ok = fold_stencil(V, F, radius=RADIUS, n_dirs=n_dirs, vertices=[0, 1])
        assert P.shape == (2, n_dirs, 3) and ok.shape == (2, n_dirs)
        c = stencil_curvature(V, F, radius=RADIUS, n_dirs=n_dirs)
        np.testing.assert_allclose(c.abs_sum, 2 / 0.05, rtol=rtol)


# ------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "V,F",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)),
        (np.zeros((3, 2)), np.array([[0, 1, 2]])),
        (np.eye(3), np.array([[0, 1, 3]])),
        (np.eye(3), np.array([[0, 1, -1]])),
        (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), np.array([[0, 1, 2]])),
        (np.eye(3), np.array([[0.0, 1.0, 2.0]])),
        (np.eye(3), np.array([0, 1, 2])),
    ],
)
def test_bad_mesh_raises(V, F):
    with pytest.raises(MeshError):
        stencil_curvature(V, F)
    with pytest.raises(MeshError):
        fold_stencil(V, F)


@pytest.mark.parametrize(
    "kw",
    [
        {"radius": 0.0},
        {"radius": -1.0},
        {"radius": np.inf},
        {"n_dirs": 2},
        {"n_dirs": 4.5},
        {"n_dirs": "eight"},
        {"radius": None},
        {"vertices": [0, 99]},
        {"vertices": [[0, 1]]},
    ],
)
def test_bad_options_raise(octahedron, kw):
    V, F = octahedron
    with pytest.raises(MeshError):
        fold_stencil(V, F, **kw)


def test_degenerate_and_isolated_vertices_do_not_crash():
    V, F = grid(15, 15, 0.001)
    # an isolated vertex and a zero-area face glued to nothing
    V = np.vstack([V, [[1.0, 1.0, 1.0]], [[2.0, 2.0, 2.0]], [[2.0, 2.0, 2.0]]])
    n = len(V)
    F = np.vstack([F, [[n - 2, n - 1, n - 2]]])
    c = stencil_curvature(V, F, radius=0.003)
    assert np.isnan(c.k1[n - 3]) and c.n_arms[n - 3] == 0
    np.testing.assert_array_equal(c.normal[n - 3], 0.0)
    ok_vid = interior(V[: n - 3], 0.003 + 1e-9)
    assert np.abs(c.k1[ok_vid]).max() < 1e-9


# ------------------------------------------------------------------- more geometry


def test_arms_through_vertices_and_along_edges():
    # n_dirs=4 on a square grid with diagonals: the arm at 45 degrees runs exactly
    # along diagonal edges, the one at 135 degrees passes exactly through vertices
    V, F = grid(31, 31, 0.001)
    vid = interior(V, RADIUS + 1e-9)
    P, ok = fold_stencil(V, F, radius=RADIUS, n_dirs=4, vertices=vid)
    assert ok.all()
    D = P - V[vid, None, :]
    np.testing.assert_allclose(np.linalg.norm(D, axis=2), RADIUS, rtol=1e-9)
    # the reference edge is axis-aligned or diagonal, so arms are at multiples of 45 deg
    ang = np.degrees(np.arctan2(D[..., 1], D[..., 0]))
    np.testing.assert_allclose(np.mod(ang + 1e-9, 45.0) - 1e-9, 0.0, atol=1e-6)


def test_ellipsoid_pole_principal_curvatures():
    a, b, c = 0.05, 0.04, 0.03  # at the pole (0, 0, c): c/a^2 along x, c/b^2 along y
    V, F = make_icosphere(5, 1.0)
    # rotate vertex 0 onto +z, then scale to the ellipsoid
    z = V[0] / np.linalg.norm(V[0])
    rot, _ = Rotation.align_vectors([[0, 0, 1]], [z])
    V = rot.apply(V) * np.array([a, b, c])
    assert np.allclose(V[0], [0, 0, c])
    k = stencil_curvature(V, F, radius=RADIUS, vertices=[0])
    np.testing.assert_allclose(k.k1, c / b**2, rtol=5e-3)  # measured 1.7e-3
    np.testing.assert_allclose(k.k2, c / a**2, rtol=5e-3)  # measured 1.6e-3
    assert abs(k.d1[0, 1]) > 1 - 1.5e-9  # k1 along y (measured 1 - 4.5e-10)


def test_non_manifold_edge_is_a_boundary():
    V, F = grid(21, 21, 0.001)
    centre = int(np.argmin(np.linalg.norm(V[:, :2], axis=1)))
    far = int(np.argmin(np.linalg.norm(V[:, :2] - [-0.004, 0.0], axis=1)))
    # fins on the grid edges along x = 2 mm, |y| <= 5 mm: those edges have 3 faces
    col = np.flatnonzero(np.isclose(V[:, 0], 0.002) & (np.abs(V[:, 1]) < 0.0055))
    col = col[np.argsort(V[col, 1])]
    tips = V[col[:-1]] + [0.0, 0.0005, 0.002]
    tip_ids = len(V) + np.arange(len(tips))
    V = np.vstack([V, tips])
    F = np.vstack([F, np.column_stack([col[:-1], col[1:], tip_ids])])
    _, ok = fold_stencil(V, F, radius=RADIUS, vertices=[centre, far])
    assert 2 <= (~ok[0]).sum() <= 4  # the arms towards +x stop at the fins' edges
    assert ok[1].all()  # 6 mm away: unaffected


# measured worst relative errors of 2H and K: 1.8e-3, 3.2e-3 (regular); 4.9e-3, 1.5e-2
# (irregular)
@pytest.mark.parametrize("amount,rtol_h,rtol_k", [(0.0, 6e-3, 1e-2), (0.25, 1.5e-2, 4.5e-2)])
def test_ellipsoid_every_vertex(amount, rtol_h, rtol_k):
    # curvatures 6..28 /m, varying over the stencil; (irregular) 3 mm edges
    V, F, H, K = ellipsoid(5, (0.1, 0.08, 0.06), amount, seed=7)
    c = stencil_curvature(V, F, radius=RADIUS)
    np.testing.assert_allclose(c.abs_sum, 2 * H, rtol=rtol_h)  # convex: k1 + k2 = 2H
    np.testing.assert_allclose(c.k1 * c.k2, K, rtol=rtol_k)
