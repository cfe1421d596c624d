"""tasks.geometry: one analytic oracle per primitive (boxes, spheres, planes with known
answers), so every step that calls them inherits a checked primitive."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks import geometry as g
from anatomorph.tasks.errors import MeshError


def _box(ext=(2.0, 4.0, 6.0)):
    m = trimesh.creation.box(extents=ext)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _sphere(r=1.0, sub=4):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def test_triangle_areas_and_box_area():
    V, F = _box()
    assert g.triangle_areas(V, F).sum() == pytest.approx(2 * (2 * 4 + 4 * 6 + 2 * 6), rel=1e-12)


def test_surface_moments_of_a_box_shell():
    """Thin-shell second moments of a box: each face contributes its own in-plane moment
    plus area times the squared offset; the centroid is the box centre."""
    a, b, c = 2.0, 4.0, 6.0
    V, F = _box((a, b, c))
    V = V + [1.0, -2.0, 3.0]
    cen, C, A = g.surface_moments(V, F)
    assert cen == pytest.approx([1.0, -2.0, 3.0], abs=1e-12)
    # ∫x² over the shell: two faces at x = ±a/2 (area b c) + four faces spanning x (a³/12 · width)
    xx = 2 * b * c * (a / 2) ** 2 + 2 * (a ** 3 / 12) * (b + c)
    assert C[0, 0] == pytest.approx(xx, rel=1e-12)
    assert abs(C[0, 1]) < 1e-12 and A == pytest.approx(2 * (a * b + b * c + a * c))
    with pytest.raises(MeshError, match="the head has zero surface area"):
        g.surface_moments(np.zeros((3, 3)), np.array([[0, 1, 2]]), what="the head")


def test_face_and_vertex_normals_of_a_sphere_point_outward():
    V, F = _sphere()
    fn = g.face_normals(V, F)
    cen = V[F].mean(1)
    assert np.allclose(np.linalg.norm(fn, axis=1), 1.0)
    assert np.min(np.einsum("ij,ij->i", fn, cen / np.linalg.norm(cen, axis=1, keepdims=True))) > 0.99
    vn = g.vertex_normals(V, F)
    assert np.max(np.abs(vn - V)) < 1e-2  # unit sphere: the normal is the position (area weighting on the icosphere: 5e-3)
    assert np.array_equal(g.vertex_normals(V, F), vn)  # same bytes every call
    # a vertex with no face gets a zero normal, not NaN; a degenerate face a zero one
    V2 = np.vstack([V, [[5.0, 5.0, 5.0]]])
    assert np.array_equal(g.vertex_normals(V2, F)[-1], [0.0, 0.0, 0.0])
    assert np.array_equal(g.face_normals(np.zeros((3, 3)), np.array([[0, 1, 2]])), [[0.0, 0.0, 0.0]])


def test_signed_volume_sign_and_value():
    V, F = _box()
    assert g.signed_volume(V, F) == pytest.approx(48.0, rel=1e-12)
    assert g.signed_volume(V, F[:, ::-1]) == pytest.approx(-48.0, rel=1e-12)
    Vs, Fs = _sphere(2.0, 5)
    assert g.signed_volume(Vs, Fs) == pytest.approx(4 / 3 * np.pi * 8, rel=2e-3)


def test_winding_number_inside_outside():
    V, F = _sphere()
    w = g.winding_number(V, F, np.array([[0.0, 0.0, 0.0], [0.5, 0.2, -0.1], [2.0, 0.0, 0.0], [0.0, -3.0, 1.0]]))
    # the fast approximation is within ~1e-3 of the exact value here
    assert w[:2] == pytest.approx([1.0, 1.0], abs=5e-3) and w[2:] == pytest.approx([0.0, 0.0], abs=5e-3)
    assert g.winding_number(V, F[:, ::-1], np.zeros((1, 3)))[0] == pytest.approx(-1.0, abs=5e-3)


def test_closest_points_on_a_box_and_barycentric():
    V, F = _box((2.0, 2.0, 2.0))
    P = np.array([[3.0, 0.2, -0.3], [0.1, 0.0, 0.5]])
    d, fi, C = g.closest_points(V, F, P)
    assert d == pytest.approx([2.0, 0.5], abs=1e-12)
    assert C[0] == pytest.approx([1.0, 0.2, -0.3], abs=1e-12)
    d2, fi2, C2, B = g.closest_on_mesh(V, F, P)
    assert np.array_equal(fi, fi2) and np.allclose(C, C2)
    assert np.allclose(np.einsum("ij,ijk->ik", B, V[F[fi2]]), C2, atol=1e-12)
    Tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    assert g.barycentric(Tri, np.array([[0.25, 0.5, 0.0]]))[0] == pytest.approx([0.25, 0.25, 0.5])


def test_edges_and_components():
    V, F = _box()
    E = g.edges(F)
    assert len(E) == 18 and np.all(E[:, 0] < E[:, 1])  # 12 box edges + 6 face diagonals
    H = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    E2, inv = g.edges(F, inverse=True)
    assert np.array_equal(E2, E) and np.array_equal(np.sort(H, axis=1), E[inv])
    Fs = _sphere(1.0, 3)[1]   # the pairs in lexicographic order, as sorting the rows gives
    assert np.array_equal(g.edges(Fs), np.unique(np.sort(np.concatenate(
        [Fs[:, [0, 1]], Fs[:, [1, 2]], Fs[:, [2, 0]]]), axis=1), axis=0))
    F2 = np.vstack([F, F + len(V)])
    lab = g.components(F2, 2 * len(V))
    assert len(np.unique(lab)) == 2 and len(np.unique(lab[:len(V)])) == 1


def test_segment_triangle_pairs_hits_exactly_the_crossing_segments():
    Vt = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    Ft = np.array([[0, 1, 2]])
    A = np.array([[0.2, 0.2, -1.0], [0.8, 0.8, -1.0], [0.2, 0.2, 0.5], [0.1, 0.1, -1.0]])
    B = np.array([[0.2, 0.2, 1.0], [0.8, 0.8, 1.0], [0.2, 0.2, 2.0], [0.1, 0.1, -0.5]])
    si, ti = g.segment_triangle_pairs(Vt, Ft, A, B)
    assert si.tolist() == [0] and ti.tolist() == [0]  # 1: outside the triangle; 2, 3: do not reach it


@pytest.mark.parametrize("long_segment", [False, True])
def test_segment_triangle_pairs_on_a_plane_grid_all_and_in_order(long_segment):
    """A grid of triangles in z = 0 and random segments: the pairs are exactly the
    segments that change side, each with the triangle holding its z = 0 point (the
    analytic answer), ordered by triangle then segment, whichever side the candidate
    search starts from (a segment much longer than any triangle turns it round)."""
    n = 12
    xs = np.linspace(0.0, 1.0, n + 1)
    V = np.array([[x, y, 0.0] for y in xs for x in xs])
    k = lambda i, j: j * (n + 1) + i   # noqa: E731
    F = np.array([f for j in range(n) for i in range(n)
                  for f in ([k(i, j), k(i + 1, j), k(i + 1, j + 1)], [k(i, j), k(i + 1, j + 1), k(i, j + 1)])])
    rng = np.random.default_rng(5)
    A = np.column_stack([rng.uniform(0.02, 0.98, (400, 2)), rng.uniform(-0.05, 0.05, 400)])
    B = A + rng.normal(scale=0.03, size=A.shape)
    if long_segment:
        A[0], B[0] = [0.013, 0.021, -2.0], [0.517, 0.493, 2.0]   # far longer than a triangle
    si, ti = g.segment_triangle_pairs(V, F, A, B)
    cross = np.flatnonzero(np.sign(A[:, 2]) != np.sign(B[:, 2]))
    t = A[cross, 2] / (A[cross, 2] - B[cross, 2])
    Z = A[cross] + t[:, None] * (B[cross] - A[cross])
    inside = (Z[:, 0] > 0) & (Z[:, 0] < 1) & (Z[:, 1] > 0) & (Z[:, 1] < 1)
    cross, Z = cross[inside], Z[inside]
    cell_i, cell_j = np.floor(Z[:, 0] * n).astype(int), np.floor(Z[:, 1] * n).astype(int)
    fx, fy = Z[:, 0] * n - cell_i, Z[:, 1] * n - cell_j
    tri = 2 * (cell_j * n + cell_i) + (fy > fx)
    order = np.lexsort((cross, tri))
    assert len(cross) > 50
    assert si.tolist() == cross[order].tolist() and ti.tolist() == tri[order].tolist()


def test_plane_section_and_profile_of_a_sphere():
    V, F = _sphere(1.0, 5)
    P = g.plane_section_z0(V, F)
    assert np.all(P[:, 2] == 0.0)
    assert np.linalg.norm(P[:, :2], axis=1) == pytest.approx(np.ones(len(P)), abs=2e-3)
    front = g.profile_front_at(V, F, 0.6)
    assert front == pytest.approx([0.8, 0.6, 0.0], abs=3e-3)
    with pytest.raises(MeshError, match="does not reach height"):
        g.profile_front_at(V, F, 1.5)


def test_boundary_loops_of_an_open_box():
    # unit cube without its top: one boundary loop of 4 vertices
    F = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                  [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    loops = g.boundary_loops(F)
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [4, 5, 6, 7]

def test_apply_transform_maps_points_and_keeps_their_shape():
    c, s = np.cos(0.3), np.sin(0.3)
    T = np.array([[2 * c, -2 * s, 0, 1.0], [2 * s, 2 * c, 0, -2.0], [0, 0, 2, 0.5], [0, 0, 0, 1]])
    P = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    Q = g.apply_transform(T, P)
    assert Q == pytest.approx(np.array([[2 * c + 1, 2 * s - 2, 0.5], [-2 * s + 1, 2 * c - 2, 0.5], [1, -2, 2.5]]))
    assert g.apply_transform(T, P[0]).shape == (3,)
    assert np.array_equal(g.apply_transform(np.linalg.inv(T), Q).round(12), P)


@pytest.mark.parametrize("sign", ["winding", "pseudonormal"])
def test_signed_distance_of_a_box_inside_negative(sign):
    V, F = _box((2.0, 2.0, 2.0))
    P = np.array([[3.0, 0.2, -0.3], [0.1, 0.0, 0.5], [0.0, -0.8, 0.0]])
    d, fi, C, N = g.signed_distance(V, F, P, sign=sign, normals=True)
    tol = 1e-3 if sign == "winding" else 1e-9   # libigl's winding-number path is single precision
    assert d == pytest.approx([2.0, -0.5, -0.2], abs=tol)
    assert C[0] == pytest.approx([1.0, 0.2, -0.3], abs=tol) and C[2] == pytest.approx([0.0, -1.0, 0.0], abs=tol)
    if sign == "pseudonormal":  # the outward normal of the face the point is closest to
        Nn = N / np.linalg.norm(N, axis=1, keepdims=True)
        assert Nn[0] == pytest.approx([1.0, 0, 0], abs=1e-9) and Nn[2] == pytest.approx([0, -1.0, 0], abs=1e-9)
    d2, fi2, C2 = g.signed_distance(V, F, P, sign=sign)
    assert np.array_equal(d, d2) and np.array_equal(fi, fi2)


def test_barycentric_coordinates_reproduce_the_point():
    A, B, C = (np.array([[0.0, 0, 0]]), np.array([[2.0, 0, 0]]), np.array([[0.0, 4, 0]]))
    assert g.barycentric_coordinates(np.array([[0.5, 1.0, 0.0]]), A, B, C)[0] == pytest.approx([0.5, 0.25, 0.25])


def test_line_and_ray_hits_on_a_box():
    V, F = _box((2.0, 2.0, 2.0))
    X = np.array([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]])
    N = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    R = g.line_hits(X, N, V, F)
    assert R[0, 0] >= 0 and R[1, 0] == -1   # from inside a face is hit; a line past the box is not
    tri = V[F[int(R[0, 0])]]
    assert np.allclose(np.abs(tri[:, 0]), 1.0)  # one of the two faces x = +-1
    hits = g.first_ray_hits(np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [3.0, 0.0, 0.0]]),
                            np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]), V, F)
    assert hits[0] >= 0 and hits[1] == -1 and hits[2] >= 0
    assert np.allclose(V[F[hits[0]]][:, 1], 1.0) and np.allclose(V[F[hits[2]]][:, 0], 1.0)


def test_orient_components_makes_each_part_consistent():
    V, F = _box()
    V2, F2 = _sphere(0.5, 1)
    F_all = np.vstack([F, F2 + len(V)])
    V_all = np.vstack([V, V2 + 10.0])
    bad = F_all.copy()
    bad[::3] = bad[::3, ::-1]          # every third face reversed
    FF, comp = g.orient_components(bad)
    assert sorted(np.unique(comp).tolist()) == [0, 1] and (comp[:len(F)] == comp[0]).all()
    for c in (0, 1):  # each component: all faces as given, or all reversed
        m = comp == c
        same = (np.sort(FF[m], 1) == np.sort(F_all[m], 1)).all()
        vol = g.signed_volume(V_all, FF[m])
        assert same and abs(abs(vol) - abs(g.signed_volume(V_all, F_all[m]))) < 1e-9


def test_libigl_is_called_only_from_geometry():
    """One home for the mesh queries: every other module calls tasks/geometry.py."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    bad = []
    for p in sorted((root / "tasks").rglob("*.py")) + sorted((root / "flows").rglob("*.py")):
        if p == root / "tasks" / "geometry.py":
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n == "igl" or n.startswith("igl.") for n in names):
                bad.append(str(p.relative_to(root)))
    assert not bad, bad


def test_mesh_tree_answers_as_the_per_call_functions_bit_for_bit():
    """The cached trees give what the per-call functions give (which build the same
    trees each call): closest points on a box, winding numbers and signed distances of a
    sphere, at points inside, outside and on the surface; and the analytic answers."""
    V, F = _box((2.0, 2.0, 2.0))
    P = np.array([[3.0, 0.2, -0.3], [0.1, 0.0, 0.5], [0.0, -0.8, 0.0], [1.0, 0.3, 0.3]])
    t = g.MeshTree(V, F)
    d, fi, C = t.closest_points(P)
    d0, fi0, C0 = g.closest_points(V, F, P)
    assert np.array_equal(d, d0) and np.array_equal(fi, fi0) and np.array_equal(C, C0)
    assert d == pytest.approx([2.0, 0.5, 0.2, 0.0], abs=1e-12)
    assert C[0] == pytest.approx([1.0, 0.2, -0.3], abs=1e-12)
    sd, sfi, sC, un = t.signed_distance(P, unsigned=True)
    sd0, sfi0, sC0 = g.signed_distance(V, F, P)
    assert np.array_equal(sd, sd0) and np.array_equal(sfi, sfi0) and np.array_equal(sC, sC0)
    assert np.array_equal(un, d0)
    assert sd[:3] == pytest.approx([2.0, -0.5, -0.2], abs=1e-3)
    Vs, Fs = _sphere(1.0, 3)
    rng = np.random.default_rng(3)
    Q = rng.normal(size=(2000, 3)) * 0.8
    ts = g.MeshTree(Vs, Fs)
    assert np.array_equal(ts.winding_number(Q), g.winding_number(Vs, Fs, Q))
    for a, b in zip(ts.signed_distance(Q), g.signed_distance(Vs, Fs, Q)):
        assert np.array_equal(a, b)
    # a subset asks the same of each point (the answers are per point)
    k = rng.choice(len(Q), 300, replace=False)
    assert np.array_equal(ts.signed_distance(Q[k])[0], g.signed_distance(Vs, Fs, Q)[0][k])
    assert len(ts.closest_points(np.zeros((0, 3)))[0]) == 0 and len(ts.winding_number(np.zeros((0, 3)))) == 0


def test_point_triangle_closest_regions():
    """One point in each Voronoi region of a right triangle, distances and weights by hand."""
    A, B, C = np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    P = np.array([[0.2, 0.2, 0.5],     # face: straight above
                  [-1.0, -1.0, 0.0],   # vertex A
                  [0.5, -2.0, 1.0],    # edge AB
                  [1.0, 1.0, 0.0],     # edge BC
                  [3.0, 0.0, 0.0],     # vertex B
                  [-1.0, 3.0, 0.0],    # vertex C
                  [-2.0, 0.5, -1.0]])  # edge AC
    n = len(P)
    d, W = g.point_triangle_closest(P, np.tile(A, (n, 1)), np.tile(B, (n, 1)), np.tile(C, (n, 1)))
    np.testing.assert_allclose(d, [0.5, np.sqrt(2), np.sqrt(5), np.sqrt(0.5), 2.0, np.sqrt(5), np.sqrt(5)],
                               rtol=1e-12)
    np.testing.assert_allclose(W, [[0.6, 0.2, 0.2], [1, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0.5], [0, 1, 0],
                                   [0, 0, 1], [0.5, 0, 0.5]], atol=1e-12)


def test_point_triangle_closest_matches_a_dense_sampling_of_the_triangle():
    """Random points and triangles (some degenerate: two corners equal, or collinear): the
    distance is that of the returned point, which lies on the triangle, and no point of a
    fine barycentric grid of the triangle is closer."""
    rng = np.random.default_rng(3)
    m = 200
    P, A, B, C = (rng.normal(size=(m, 3)) for _ in range(4))
    C[:10] = A[:10]  # degenerate: a segment
    B[10:20] = 0.5 * (A[10:20] + C[10:20])  # degenerate: collinear corners
    d, W = g.point_triangle_closest(P, A, B, C)
    assert (W >= -1e-12).all() and np.allclose(W.sum(1), 1.0)
    Q = W[:, :1] * A + W[:, 1:2] * B + W[:, 2:] * C
    np.testing.assert_allclose(d, np.linalg.norm(P - Q, axis=1), rtol=1e-12)
    k = 60
    u, v = np.meshgrid(np.arange(k + 1) / k, np.arange(k + 1) / k)
    ok = u + v <= 1
    u, v = u[ok], v[ok]
    S = A[:, None] + u[None, :, None] * (B - A)[:, None] + v[None, :, None] * (C - A)[:, None]
    d_grid = np.linalg.norm(S - P[:, None], axis=2).min(1)
    assert (d <= d_grid + 1e-12).all()
    size = np.maximum.reduce([np.linalg.norm(B - A, axis=1), np.linalg.norm(C - A, axis=1),
                              np.linalg.norm(C - B, axis=1)])
    assert (d_grid - d <= size / k + 1e-12).all()  # the grid comes within its spacing


def test_segment_segment_closest_by_hand_and_against_a_dense_sampling():
    """Crossing lines, parallel segments and a point-like segment by hand; random segments
    against a fine sampling of both (no sampled pair is closer)."""
    P0, P1 = np.array([[-1.0, 0, 0], [0, 0, 0], [0, 0, 0]]), np.array([[1.0, 0, 0], [1, 0, 0], [0, 0, 0]])
    Q0, Q1 = np.array([[0, -1.0, 2], [2, 1, 0], [1, 1, 0]]), np.array([[0, 1.0, 2], [3, 1, 0], [1, 3, 0]])
    d, s, t = g.segment_segment_closest(P0, P1, Q0, Q1)
    np.testing.assert_allclose(d, [2.0, np.sqrt(2), np.sqrt(2)], rtol=1e-12)
    np.testing.assert_allclose(s[[0, 1]], [0.5, 1.0], atol=1e-12)
    np.testing.assert_allclose(t, [0.5, 0.0, 0.0], atol=1e-12)
    rng = np.random.default_rng(5)
    m = 300
    A, B, C, D = (rng.normal(size=(m, 3)) for _ in range(4))
    D[:10] = C[:10] + 2.0 * (B[:10] - A[:10])  # parallel
    B[10:20] = A[10:20]  # a point
    d, s, t = g.segment_segment_closest(A, B, C, D)
    assert ((s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)).all()
    X = A + s[:, None] * (B - A)
    Z = C + t[:, None] * (D - C)
    np.testing.assert_allclose(d, np.linalg.norm(X - Z, axis=1), rtol=1e-12)
    u = np.linspace(0, 1, 201)
    S1 = A[:, None] + u[None, :, None] * (B - A)[:, None]
    S2 = C[:, None] + u[None, :, None] * (D - C)[:, None]
    d_grid = np.linalg.norm(S1[:, :, None] - S2[:, None], axis=3).min((1, 2))
    assert (d <= d_grid + 1e-12).all()
