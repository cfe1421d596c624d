"""Contact in the quasistatic solve (tasks/simulation/simulate/contact.py): analytic
distances, barrier derivatives against finite differences, impact times, and two tet
slabs pushed together by a Dirichlet motion (they cross without contact and keep a gap
with it)."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.geometry import TET_FACES, point_triangle_closest
from anatomorph.tasks.simulation.simulate import contact as cm
from anatomorph.tasks.simulation.simulate import core
from tests.simulate._block import block



def _check_gradient(c, X, P, g, V, *, eps, atol):
    """The contact energy's gradient ``g`` at nodes ``X`` against a central difference
    along ``V`` (relative 1e-5, plus ``atol``)."""
    Ep = c.energy(c.positions(X + eps * V, c.part_positions()), P, need_grad=False)[0]
    Em = c.energy(c.positions(X - eps * V, c.part_positions()), P, need_grad=False)[0]
    fd = (Ep - Em) / (2 * eps)
    assert abs(fd - float((g * V).sum())) <= 1e-5 * abs(fd) + atol

def _boundary(TT):
    """Outward boundary faces of a tet mesh."""
    F = TT[:, TET_FACES].reshape(-1, 3)
    key = np.sort(F, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return F[cnt[inv.ravel()] == 1]


def _fine_skin(TV, F, n=4):
    """A finer skin on the boundary faces ``F`` of tets (nodes ``TV``), bound to them as a
    model's skin is: each coarse face split into ``n * n`` triangles (a barycentric grid),
    shared vertices merged; returns ``(V, F, tri, bary)``."""
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    idx = {p: k for k, p in enumerate(ij)}
    B = np.array([[(n - i - j) / n, i / n, j / n] for i, j in ij])
    loc = []
    for i in range(n):
        for j in range(n - i):
            loc.append([idx[(i, j)], idx[(i + 1, j)], idx[(i, j + 1)]])
            if i + j < n - 1:
                loc.append([idx[(i + 1, j)], idx[(i + 1, j + 1)], idx[(i, j + 1)]])
    loc = np.array(loc)
    P = np.einsum("kj,fjd->fkd", B, TV[F]).reshape(-1, 3)
    tri = np.repeat(F, len(B), axis=0)
    bary = np.tile(B, (len(F), 1))
    FF = (loc[None] + len(B) * np.arange(len(F))[:, None, None]).reshape(-1, 3)
    _, first, inv = np.unique(np.round(P / 1e-9).astype(np.int64), axis=0, return_index=True,
                              return_inverse=True)
    return P[first], inv.ravel()[FF], tri[first], bary[first]


def _slabs(gap=2e-3):
    """A 4 x 1 x 4 cm slab and a 2 x 1 x 2 cm one centred above it, ``gap`` between them;
    the skin is a finer mesh on their boundary, bound to the tet nodes."""
    TV1, TT1 = block(3, 1, 3, size=(0.04, 0.01, 0.04))
    TV2, TT2 = block(3, 1, 3, size=(0.02, 0.01, 0.02))
    TV2 = TV2 + [0.01, 0.01 + gap, 0.01]
    TV = np.concatenate([TV1, TV2])
    TT = np.concatenate([TT1, TT2 + len(TV1)])
    SV, SF, tri, bary = _fine_skin(TV, _boundary(TT))
    bottom = np.flatnonzero(np.isclose(TV[:, 1], 0.0))
    top = np.flatnonzero(np.isclose(TV[:, 1], TV[:, 1].max()))
    return TV, TT, SV, SF, tri, bary, bottom, top


def _push(TV, TT, bottom, top, contact, deg=0.3, tol=1e-6):
    """The top slab's top face moved down by about 5 mm (a turn about a far axis), the
    bottom slab's bottom face held."""
    p0 = np.array([-1.0, TV[:, 1].max(), 0.02])
    return core.solve(TV, TT, fixed_nodes=bottom, jaw_nodes=top, jaw_point=p0,
                      jaw_axis=[0, 0, 1.0], jaw_deg=deg, contact=contact, max_step_deg=0.2, tol=tol)


def test_barrier_is_c1_at_dhat_and_infinite_at_zero():
    h = 1e-3
    b, b1, b2 = cm.barrier(np.array([h, 2 * h, 0.999999 * h]), np.full(3, h))
    assert b[0] == b[1] == 0 and abs(b[2]) < 1e-15 and abs(b1[2]) < 1e-9
    b, b1, _ = cm.barrier(np.array([1e-12]), np.array([h]))
    assert b[0] > 20 * h * h and b1[0] < 0


def test_contact_energy_and_gradient_match_finite_differences():
    TV, TT, SV, SF, tri, bary, bottom, top = _slabs(gap=2e-3)
    c = cm.Contact(TV, SV, SF, tri, bary, dhat=3e-3, stiffness=1e3)
    rng = np.random.default_rng(0)
    X = TV.copy()
    up = TV[:, 1] > 0.011
    X[up, 1] -= 1.5e-3  # the gap closed to 0.5 mm: rest 2 mm, so pairs activate at 1 mm
    X += 1e-4 * rng.standard_normal(X.shape)
    Y = c.positions(X, c.part_positions())
    P = c.pairs(Y)
    assert len(P) > 0
    E, g, _, dmin = c.energy(Y, P, need_hess=False)
    assert np.isfinite(E) and E > 0 and 0 < dmin < 1e-3
    _check_gradient(c, X, P, g, rng.standard_normal(X.shape), eps=1e-8, atol=1e-12)


def _pressed_slabs():
    TV, TT, SV, SF, tri, bary, bottom, top = _slabs(gap=2e-3)
    X = TV.copy()
    X[TV[:, 1] > 0.011, 1] -= 1.5e-3
    X = X + np.random.default_rng(1).normal(0, 5e-5, X.shape)  # not a symmetric state
    return TV, SV, SF, tri, bary, X


def test_contact_hessian_matches_the_gradient_and_its_projection_is_psd():
    """The exact barrier Hessian is the derivative of its gradient (a finite difference of
    the gradient along a random direction); projected per pair it is positive
    semidefinite and differs from it; Gauss-Newton is the PSD form ``sum_p k b'' g g^T``,
    zero along a rigid translation of everything."""
    TV, SV, SF, tri, bary, X = _pressed_slabs()
    fmap = np.arange(3 * len(TV))  # every dof free
    V = np.random.default_rng(2).normal(0, 1, X.shape)
    c = cm.Contact(TV, SV, SF, tri, bary, dhat=3e-3, stiffness=1e3)
    Y = c.positions(X, c.part_positions())
    P = c.pairs(Y)
    eps = 1e-8
    gp = c.energy(c.positions(X + eps * V, c.part_positions()), P, need_hess=False)[1]
    gm = c.energy(c.positions(X - eps * V, c.part_positions()), P, need_hess=False)[1]
    fd = ((gp - gm) / (2 * eps)).ravel()
    K = {h: c.energy(Y, P, free_map=fmap, hessian=h)[2] for h in ("exact", "projected", "gauss_newton")}
    assert c.last_active > 100
    assert np.linalg.norm(K["exact"] @ V.ravel() - fd) <= 1e-6 * np.linalg.norm(fd)
    for h in ("projected", "gauss_newton"):
        w = np.linalg.eigvalsh(K[h].toarray())
        assert w.min() >= -1e-9 * w.max() and w.max() > 0
        # the rotation of a moving triangle is indefinite: neither is the exact one
        assert np.linalg.norm(K[h] @ V.ravel() - fd) > 1e-2 * np.linalg.norm(fd)
    t = np.tile([0.3, -0.2, 0.5], len(TV))
    assert abs(t @ (K["gauss_newton"] @ t)) <= 1e-9 * abs(K["gauss_newton"]).max() * (t @ t)
    with pytest.raises(Exception, match="unknown hessian"):
        c.energy(Y, P, free_map=fmap, hessian="newton")


def test_point_triangle_distance_hessian_matches_finite_differences():
    """In every region of the closest point (face, edge, vertex) the distance's Hessian
    against a central second difference of the distance itself."""
    rng = np.random.default_rng(0)
    A, B, C = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    regions = set()
    for P in ([0.2, 0.3, 0.5], [0.6, 0.6, 0.4], [-0.3, 0.4, 0.3], [0.5, -0.3, 0.2],
              [-0.3, -0.2, 0.5], [1.4, 0.1, 0.2], [0.1, 1.5, -0.3]):
        x0 = np.concatenate([P, A, B, C]) + rng.normal(0, 0.01, 12)

        def dist(x):
            return point_triangle_closest(x[None, :3], x[None, 3:6], x[None, 6:9], x[None, 9:12])

        d0, W = dist(x0)
        regions.add(int((W > 0).sum()))
        H = cm.point_triangle_distance_hessian(x0[None, :3], x0[None, 3:6], x0[None, 6:9], x0[None, 9:12],
                                               W, d0)[0]
        eps, I = 1e-5, np.eye(12)
        fd = np.array([[(dist(x0 + eps * (I[i] + I[j]))[0] - dist(x0 + eps * (I[i] - I[j]))[0]
                         - dist(x0 - eps * (I[i] - I[j]))[0] + dist(x0 - eps * (I[i] + I[j]))[0])[0]
                        / (4 * eps * eps) for j in range(12)] for i in range(12)])
        np.testing.assert_allclose(H, fd, atol=1e-5 * np.abs(fd).max())
    assert regions == {1, 2, 3}


def test_impact_time_of_a_point_through_a_triangle():
    A, B, C = np.array([[0, 0, 0.0]]), np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]])
    Z = np.zeros((1, 3))
    t = cm.impact_times(np.array([[0.2, 0.2, 1.0]]), np.array([[0, 0, -4.0]]), A, Z, B, Z, C, Z)
    assert t[0] == pytest.approx(0.25, abs=1e-12)
    # passing beside the triangle: no impact
    t = cm.impact_times(np.array([[2.0, 2.0, 1.0]]), np.array([[0, 0, -4.0]]), A, Z, B, Z, C, Z)
    assert np.isinf(t[0])
    # the triangle moving onto a resting point
    t = cm.impact_times(np.array([[0.2, 0.2, 0.0]]), Z, A + [0, 0, 1.0], np.array([[0, 0, -2.0]]),
                        B + [0, 0, 1.0], np.array([[0, 0, -2.0]]), C + [0, 0, 1.0], np.array([[0, 0, -2.0]]))
    assert t[0] == pytest.approx(0.5, abs=1e-12)


def _skin_crossings(X, TV, SV, SF, tri, bary):
    """Skin edges through a skin triangle they do not touch, in the state ``X`` (a strict
    crossing test: the fine skin's triangles of one coarse face stay exactly coplanar, where
    a tolerance-based triangle test may see overlaps)."""
    from anatomorph.tasks.geometry import edges, segment_triangle_pairs

    Y = SV + np.einsum("sj,sjk->sk", bary, X[tri] - TV[tri])
    E = edges(SF)
    si, ti = segment_triangle_pairs(Y, SF, Y[E[:, 0]], Y[E[:, 1]])
    touch = (E[si][:, :, None] == SF[ti][:, None, :]).any((1, 2))
    return int((~touch).sum())


def test_slabs_cross_without_contact_and_keep_a_gap_with_it():
    TV, TT, SV, SF, tri, bary, bottom, top = _slabs(gap=2e-3)
    assert _skin_crossings(TV, TV, SV, SF, tri, bary) == 0
    free_res = _push(TV, TT, bottom, top, None)
    assert _skin_crossings(free_res.X, TV, SV, SF, tri, bary) > 0  # they pass through each other
    c = cm.Contact(TV, SV, SF, tri, bary, dhat=1e-3, stiffness=1e3)
    res = _push(TV, TT, bottom, top, c)
    assert res.report["converged"], res.report["rel_residual"]
    assert res.report["n_inverted"] == 0
    assert _skin_crossings(res.X, TV, SV, SF, tri, bary) == 0
    rc = res.report["contact"]
    assert rc["enabled"] and rc["final_active"] > 0 and rc["final_min_distance_m"] > 0
    # the push went through: the top face is ~5 mm down, the gap was 2 mm
    assert res.X[top, 1].mean() < TV[top, 1].mean() - 4e-3


def test_contact_changes_nothing_at_rest_and_without_load():
    TV, TT, SV, SF, tri, bary, bottom, top = _slabs(gap=0.2e-3)  # closer than dhat at rest
    c = cm.Contact(TV, SV, SF, tri, bary, dhat=1e-3, stiffness=1e3)
    Y = c.positions(TV, c.part_positions())
    E, g, _, _ = c.energy(Y, c.pairs(Y), need_hess=False)
    assert E == 0.0 and not g.any()
    res = core.solve(TV, TT, fixed_nodes=bottom, contact=c)
    assert np.array_equal(res.X, TV)


def test_rigid_part_stops_the_skin():
    """A slab pushed onto a fixed rigid plate (a part) passes through it without contact
    and stays above it with contact."""
    TV, TT = block(3, 1, 3, size=(0.04, 0.01, 0.04))
    TV = TV + [0, 3e-3, 0]
    F = _boundary(TT)
    used = np.unique(F)
    remap = -np.ones(len(TV), np.int64)
    remap[used] = np.arange(len(used))
    tri = np.repeat(used[:, None], 3, axis=1)
    bary = np.tile([1.0, 0.0, 0.0], (len(used), 1))
    # the plate: two big triangles at y = 0 (distances are unsigned: no orientation needed)
    PV = np.array([[-0.05, 0, -0.05], [0.09, 0, -0.05], [0.09, 0, 0.09], [-0.05, 0, 0.09]])
    PF = np.array([[0, 2, 1], [0, 3, 2]])
    c = cm.Contact(TV, TV[used], remap[F], tri, bary, parts=[(PV, PF, False)], dhat=1e-3, stiffness=1e3)
    top = np.flatnonzero(np.isclose(TV[:, 1], TV[:, 1].max()))
    p0 = np.array([-1.0, TV[:, 1].max(), 0.02])

    def push(contact):
        return core.solve(TV, TT, fixed_nodes=np.zeros(0, np.int64), jaw_nodes=top, jaw_point=p0,
                          jaw_axis=[0, 0, 1.0], jaw_deg=0.5, max_step_deg=0.2, contact=contact)

    assert push(None).X[:, 1].min() < -1e-3  # through the plate
    res = push(c)
    assert res.report["converged"] and res.report["n_inverted"] == 0
    assert res.X[:, 1].min() > 0
    assert res.X[top, 1].mean() < TV[top, 1].mean() - 7e-3


def test_edge_impact_time_of_an_edge_through_an_edge():
    """An edge along x moving down through an edge along z at height 0: they meet at a
    quarter of the motion; passing beside it, or parallel above it, they do not."""
    A0, B0 = np.array([[-1.0, 1.0, 0]]), np.array([[1.0, 1.0, 0]])
    C0, E0 = np.array([[0.0, 0, -1]]), np.array([[0.0, 0, 1]])
    Z, down = np.zeros((1, 3)), np.array([[0, -4.0, 0]])
    t = cm.edge_impact_times(A0, down, B0, down, C0, Z, E0, Z)
    assert t[0] == pytest.approx(0.25, abs=1e-12)
    t = cm.edge_impact_times(A0 + [0, 0, 3.0], down, B0 + [0, 0, 3.0], down, C0, Z, E0, Z)
    assert np.isinf(t[0])
    # the other edge moving up onto the resting one
    t = cm.edge_impact_times(A0, Z, B0, Z, C0, -down, E0, -down)
    assert t[0] == pytest.approx(0.25, abs=1e-12)


def test_max_step_stops_an_edge_through_edge_crossing_that_no_point_test_sees():
    """Two thin triangle strips at right angles (a skin of four triangles, no tets moved:
    the motion is given directly): the upper strip moves down through the lower one; no
    vertex passes through a triangle (each strip's corners stay outside the other's
    triangles), only edges cross edges, and max_step caps the motion before they meet."""
    V, F, tri, bary = _strips(1.0)  # the upper strip along x, the lower along z
    c = cm.Contact(V, V, F, tri, bary, dhat=1e-3, stiffness=1e3)
    D = np.zeros_like(V)
    D[:4, 1] = -2.0
    P = c.pairs(V, D)
    Ft = c.F[P.t]
    toi = cm.impact_times(V[P.p], D[P.p], V[Ft[:, 0]], D[Ft[:, 0]], V[Ft[:, 1]], D[Ft[:, 1]], V[Ft[:, 2]],
                          D[Ft[:, 2]]) if len(P) else np.full(1, np.inf)
    assert np.isinf(toi).all()  # no point passes through a triangle
    a = c.max_step(V, D)
    assert a == pytest.approx(c.toi_frac * 0.5, abs=1e-9)  # the strips' edges meet half-way


def _strips(gap):
    """Two thin strips of two triangles each, at right angles, ``gap`` apart along y (a
    skin bound one to one to its own nodes)."""
    w = 0.05
    V = np.array([[-1.0, gap, -w], [1.0, gap, -w], [1.0, gap, w], [-1.0, gap, w],
                  [-w, 0, -1.0], [w, 0, -1.0], [w, 0, 1.0], [-w, 0, 1.0]])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])
    return V, F, np.repeat(np.arange(8)[:, None], 3, axis=1), np.tile([1.0, 0, 0], (8, 1))


def test_edge_pairs_energy_and_gradient_match_finite_differences():
    """The strips moved from 0.05 apart (rest) to 0.004: their crossing edges come within
    the edges' activation distance (0.1 dhat = 0.01); the barrier is positive, its
    gradient pushes the upper strip up and matches central differences."""
    V, F, tri, bary = _strips(0.05)
    c = cm.Contact(V, V, F, tri, bary, dhat=0.1, stiffness=1.0)
    X = V.copy()
    X[:4, 1] = 0.004
    X += 1e-4 * np.random.default_rng(1).standard_normal(X.shape)
    Y = c.positions(X, c.part_positions())
    P = c.pairs(Y)
    assert len(P.ea) > 0
    d = c.distances(Y, P)[0]
    assert (d[len(P.p):] < P.eh).any()  # edge pairs active
    E, g, _, _ = c.energy(Y, P, need_hess=False)
    assert np.isfinite(E) and E > 0
    assert g[:4, 1].sum() < 0  # the energy falls as the upper strip rises
    rng = np.random.default_rng(2)
    for _ in range(3):
        _check_gradient(c, X, P, g, rng.standard_normal(X.shape), eps=1e-7, atol=1e-9)


def test_contact_solve_is_deterministic():
    """The slabs pushed together with contact twice, from fresh contact objects: the same
    bytes."""
    TV, TT, SV, SF, tri, bary, bottom, top = _slabs(gap=2e-3)
    out = []
    for _ in range(2):
        c = cm.Contact(TV, SV, SF, tri, bary, dhat=1e-3, stiffness=1e3)
        out.append(_push(TV, TT, bottom, top, c, deg=0.15, tol=1e-3).X)
    assert out[0].tobytes() == out[1].tobytes()


def _sheet(spacing, n=6):
    """A flat square grid of skin (one sheet, normals +y) of ``n x n`` cells, bound to
    itself (each vertex to three copies of one node)."""
    g = np.arange(n + 1) * spacing
    X, Z = np.meshgrid(g, g, indexing="ij")
    V = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    k = lambda i, j: i * (n + 1) + j  # noqa: E731
    F = []
    for i in range(n):
        for j in range(n):
            F += [[k(i, j), k(i, j + 1), k(i + 1, j)], [k(i + 1, j), k(i, j + 1), k(i + 1, j + 1)]]
    F = np.array(F)
    tri = np.repeat(np.arange(len(V))[:, None], 3, 1)
    bary = np.tile([1.0, 0.0, 0.0], (len(V), 1))
    return V, F, tri, bary


def test_neighbours_closer_than_dhat_at_rest_are_kept_as_a_fold():
    """A skin vertex and a triangle of its 2-ring on one flat sheet share a normal, and
    are left out as neighbours, unless they are closer at rest than the activation
    distance: where the mesh is that fine (the corners of the lid fissure) the sheet can
    be squashed and fold over itself, which only such a pair sees."""
    for spacing, kept in ((0.4e-3, True), (4e-3, False)):
        V, F, tri, bary = _sheet(spacing)
        c = cm.Contact(V, V, F, tri, bary, dhat=1e-3, stiffness=1e3)
        # vertex (3, 3) and the triangle across its neighbour (3, 4): no shared vertex
        p = 3 * 7 + 3
        t = next(i for i, f in enumerate(F) if p not in f and 3 * 7 + 4 in f and 3 * 7 + 5 in f)
        assert c._is_pt_fold(np.array([p]), np.array([t]))[0] == kept
        L = c._near(V, c.dhat + c.margin)
        assert bool(((L.p == p) & (L.t == t)).any()) == kept
        if kept:  # its barrier is zero at rest: the activation distance is below the rest distance
            d_rest = point_triangle_closest(V[[p]], *(V[F[t]][None, i] for i in range(3)))[0][0]
            assert L.h[(L.p == p) & (L.t == t)][0] <= 0.5 * d_rest + 1e-15
    # the same sheet's fine pairs at rest: zero energy
    V, F, tri, bary = _sheet(0.4e-3)
    c = cm.Contact(V, V, F, tri, bary, dhat=1e-3, stiffness=1e3)
    E, g, _, _ = c.energy(V, c.pairs(V), need_hess=False)
    assert E == 0.0 and not g.any()


def test_edge_candidates_are_every_pair_of_balls_within_the_gap():
    """The size-classed k-d tree queries find exactly the skin edge pairs a brute-force
    test of every pair finds (balls within the gap, no shared vertex, not one sheet's
    near neighbours unless a fold), each once, sorted."""
    TV, TT, SV, SF, tri, bary, bottom, top = _slabs(gap=0.5e-3)
    c = cm.Contact(TV, SV, SF, tri, bary, dhat=1e-3, stiffness=1e3)
    E = c.skin_edges
    rng = np.random.default_rng(3)
    ce = 0.5 * (SV[E[:, 0]] + SV[E[:, 1]])
    re = 0.5 * np.linalg.norm(SV[E[:, 0]] - SV[E[:, 1]], axis=1) * rng.uniform(0.5, 3.0, len(E))
    gap = 0.8e-3
    a, b = c._edge_candidates(ce, re, gap)
    assert (a < b).all() and np.array_equal(np.lexsort((b, a)), np.arange(len(a)))
    ia, ib = np.triu_indices(len(E), 1)
    near = np.linalg.norm(ce[ia] - ce[ib], axis=1) <= re[ia] + re[ib] + gap
    ia, ib = ia[near], ib[near]
    share = (E[ia][:, :, None] == E[ib][:, None, :]).any((1, 2))
    ns = c.n_skin
    hop2 = np.zeros(len(ia), bool)
    for i in range(2):
        for j in range(2):
            hop2 |= cm._in_sorted(c._hop2, E[ia, i] * ns + E[ib, j])
    keep = ~share & ~(hop2 & ~c._is_fold(ia, ib))
    assert np.array_equal(a, ia[keep]) and np.array_equal(b, ib[keep])
    assert len(a) > 100
