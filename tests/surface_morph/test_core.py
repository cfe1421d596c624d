"""Surface morph core (§8, §8.1): analytic oracles on tiny meshes made in code."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla
import trimesh

from anatomorph.tasks import geometry
from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson.surface import SurfaceSystem, build_surface_system, solve
from anatomorph.tasks.target.surface_morph import core


def grid(n, jitter=0.0, seed=0):
    """Planar triangulated square [-1, 1]^2 (z = 0), ``n`` cells a side; with ``jitter``
    the interior points are moved at random and re-triangulated (Delaunay, so every
    interior dual length is >= 0)."""
    x = np.linspace(-1, 1, n + 1)
    X, Y = np.meshgrid(x, x, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    if jitter:
        rng = np.random.default_rng(seed)
        inner = (np.abs(V[:, 0]) < 1 - 1e-9) & (np.abs(V[:, 1]) < 1 - 1e-9)
        V[inner, :2] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) * (2.0 / n)
    if jitter:
        from scipy.spatial import Delaunay
        F = np.asarray(Delaunay(V[:, :2]).simplices, np.int64)
        e1, e2 = V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]
        flip = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < 0
        F[flip] = F[flip][:, ::-1]
        return V, F
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return V, F


def boundary(V):
    return np.flatnonzero((np.abs(V[:, 0]) > 1 - 1e-9) | (np.abs(V[:, 1]) > 1 - 1e-9))


def curve_on(V, F, P):
    """(face, bary) of points P lying on the mesh."""
    _, f, B, _ = core.closest_points(P, V, F)
    return {"face": f, "bary": B}


def circle(r, k, c=(0.05, -0.03)):
    t = np.linspace(0, 2 * np.pi, k, endpoint=False) + 0.1
    return np.stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t), np.zeros(k)], 1)


def test_linear_displacement_reproduced_exactly():
    V, F = grid(12, jitter=0.3)
    cons = core.curve_constraints(V, F, {"loop": {**curve_on(V, F, circle(0.55, 40)), "closed": True}})
    assert len(cons.crossings.edges) > 20
    M = np.array([[0.2, -0.1, 0.0], [0.05, 0.3, 0.0], [0.4, -0.7, 0.0]])
    b = np.array([0.1, -0.2, 0.3])
    u = lambda P: P @ M.T + b  # noqa: E731
    bd = boundary(V)
    sys_ = build_surface_system(V, F, crossings=cons.crossings, dirichlet_vertices=bd)
    U = solve(sys_, u(cons.crossings.point), u(V[sys_.dvert]))
    assert np.abs(U - u(V)).max() < 1e-10
    # through the arc-length matching: a similarity target curve is matched exactly
    R = np.array([[np.cos(0.3), -np.sin(0.3), 0], [np.sin(0.3), np.cos(0.3), 0], [0, 0, 1]]) * 1.2
    X = np.einsum("pi,pij->pj", np.asarray(curve_on(V, F, circle(0.55, 40))["bary"]),
                  V[F[curve_on(V, F, circle(0.55, 40))["face"]]])
    gc, _ = core.constraint_values(V, cons, {"loop": X @ R.T + b})
    lin = lambda P: P @ (R - np.eye(3)).T + b  # noqa: E731
    assert np.abs(gc - lin(cons.crossings.point)).max() < 1e-10


def test_crossing_dirichlet_is_second_order():
    u = lambda P: P[:, 0] ** 2 - P[:, 1] ** 2 + 0.5 * np.exp(P[:, 0]) * np.sin(P[:, 1])  # noqa: E731
    errs = []
    for n in (16, 32):
        V, F = grid(n)
        cons = core.curve_constraints(V, F, {"loop": {**curve_on(V, F, circle(0.61, 200)), "closed": True}})
        sys_ = build_surface_system(V, F, crossings=cons.crossings, dirichlet_vertices=boundary(V))
        U = solve(sys_, u(cons.crossings.point), u(V[sys_.dvert]))
        inside = np.linalg.norm(V[:, :2] - [0.05, -0.03], axis=1) < 0.61
        errs.append(np.abs(U - u(V))[inside].max())
    ratio = errs[0] / errs[1]
    assert errs[1] < 1e-3
    assert 3.0 < ratio < 6.0, (errs, ratio)


def test_snap_onto_itself_is_identity():
    m = trimesh.creation.icosphere(subdivisions=3)
    V = np.asarray(m.vertices) * [1.0, 0.8, 0.6]
    F = np.asarray(m.faces, np.int64)
    r = core.snap(V, F, np.ones(len(V), bool), V, F)
    assert r.snapped.all()
    assert np.abs(r.V - V).max() < 1e-12


def test_cached_factorization_equals_spsolve():
    m = trimesh.creation.icosphere(subdivisions=3)
    V = np.asarray(m.vertices, np.float64)
    F = np.asarray(m.faces, np.int64)
    t = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    ring = np.stack([0.3 * np.ones_like(t), 0.95 * np.cos(t), 0.95 * np.sin(t)], 1)
    ring /= np.linalg.norm(ring, axis=1, keepdims=True)
    cons = core.curve_constraints(V, F, {"ring": {**curve_on(V, F, ring), "closed": True}})
    system = core.template_system(V, F, cons)
    restored = SurfaceSystem.from_arrays(system.to_arrays())   # what the NPZ artifact holds
    rng = np.random.default_rng(3)
    gc = rng.normal(size=(len(cons.crossings.edges), 3))
    U = solve(restored, gc)
    rhs = system.Bc @ gc
    ref = np.zeros_like(U)
    ref[system.free] = sla.spsolve(system.solver.A.tocsc(), rhs)
    assert np.abs(U - ref).max() < 1e-9 * np.abs(ref).max()


def test_inverted_patch_is_repaired():
    m = trimesh.creation.icosphere(subdivisions=3)
    V = np.asarray(m.vertices, np.float64)
    F = np.asarray(m.faces, np.int64)
    normal_fn = lambda P: P / np.linalg.norm(P, axis=1, keepdims=True)  # noqa: E731
    X = V.copy()
    # fold a patch: push one vertex far across its one-ring (on the sphere)
    i = int(np.argmax(V[:, 0]))
    nb = np.unique(F[(F == i).any(1)])
    j = nb[nb != i][0]
    X[i] = V[i] + 2.5 * (V[j] - V[i])
    X[i] /= np.linalg.norm(X[i])
    assert core.inverted_faces(X, F, normal_fn).sum() > 0
    resnap = lambda Y, region: np.where(region[:, None], Y / np.linalg.norm(Y, axis=1, keepdims=True), Y)  # noqa: E731
    Y, counts = core.repair_inversions(X, F, np.ones(len(V), bool), normal_fn, resnap)
    assert counts[0] > 0 and counts[-1] == 0
    assert core.inverted_faces(Y, F, normal_fn).sum() == 0
    assert np.abs(np.linalg.norm(Y, axis=1) - 1).max() < 1e-9


def test_prior_normal_separates_creases_from_folds():
    """A triangle facing away from the level-set normal but along its template normal (a
    crease the grid cannot resolve) is not inverted with the prior; a folded one is."""
    m = trimesh.creation.icosphere(subdivisions=2)
    V = np.asarray(m.vertices, np.float64)
    F = np.asarray(m.faces, np.int64)
    prior = core.face_normals(V, F)
    # a level set whose normal is wrong on the +x cap (as in an unresolved crease)
    def normal_fn(P):
        N = P / np.linalg.norm(P, axis=1, keepdims=True)
        N[P[:, 0] > 0.8] *= -1.0
        return N
    cap = (V[F].mean(1)[:, 0] > 0.8)
    assert cap.sum() > 0
    assert core.inverted_faces(V, F, normal_fn).sum() == cap.sum()
    assert core.inverted_faces(V, F, normal_fn, prior=prior).sum() == 0
    Fl = F.copy()
    Fl[cap] = Fl[cap][:, ::-1]                   # really inverted there
    Fl[~cap & (V[F].mean(1)[:, 0] < -0.8)] = Fl[~cap & (V[F].mean(1)[:, 0] < -0.8)][:, ::-1]
    back = (V[F].mean(1)[:, 0] < -0.8)
    got = core.inverted_faces(V, Fl, normal_fn, prior=prior)
    assert got[back].all() and not got[~back].any()   # the cap flipped twice: level set and prior disagree


def test_front_only_target_completes_to_whole_head():
    """Ellipsoid template, deformed half-ellipsoid target (x > -0.1): the front snaps,
    the back follows the second Poisson solve close to the true whole shape."""
    m = trimesh.creation.icosphere(subdivisions=3)
    ax_t = np.array([1.0, 0.8, 0.7])
    V = np.asarray(m.vertices) * ax_t
    F = np.asarray(m.faces, np.int64)
    S = np.array([1.1, 0.9, 1.05])                  # template -> target: axis scaling
    mt = trimesh.creation.icosphere(subdivisions=4)
    Vfull = np.asarray(mt.vertices) * ax_t * S
    keep = (Vfull[mt.faces][:, :, 0] > -0.1).all(1)
    Fk = np.asarray(mt.faces)[keep]
    used = np.unique(Fk)
    remap = -np.ones(len(Vfull), np.int64); remap[used] = np.arange(len(used))
    Vt, Ft = Vfull[used], remap[Fk]
    curves, tgt = {}, {}
    for k, x0 in enumerate((0.2, 0.6)):
        t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        r = np.sqrt(1 - x0 ** 2)
        P = np.stack([x0 * np.ones_like(t), 0.8 * r * np.cos(t), 0.7 * r * np.sin(t)], 1)
        P /= np.linalg.norm(P / ax_t, axis=1, keepdims=True)  # onto the ellipsoid
        c = curve_on(V, F, P)
        X = np.einsum("pi,pij->pj", c["bary"], V[F[c["face"]]])
        curves[f"ring{k}"] = {**c, "closed": True}
        tgt[f"ring{k}"] = X * S
    cons = core.curve_constraints(V, F, curves)
    system = core.template_system(V, F, cons)
    ax_g = ax_t * S
    normal_fn = lambda P: (lambda g: g / np.linalg.norm(g, axis=1, keepdims=True))(P / ax_g ** 2)  # noqa: E731
    r = core.morph_surface(V, F, system, cons, tgt, Vt, Ft, outer=np.ones(len(V), bool),
                           normal_fn=normal_fn, max_dist=0.2)
    assert np.isfinite(r.V).all()
    back = V[:, 0] < -0.3
    assert r.snapped[V[:, 0] > 0.2].all() and not r.snapped[back].any()
    assert r.distance[r.snapped].max() < 1e-9
    # the back (no data: a smooth harmonic continuation of the snapped front) takes the
    # front's cross-section: its y and z (squeezed 0.9, stretched 1.05) follow the true
    # whole ellipsoid. Its depth x cannot (nothing there says how far back it reaches: the
    # back pole moves 0.02, not the true 0.1), so x is not held to the truth. Worst y-z
    # error: no morph gives 0.074, the morph 0.034; bound at 0.05, about 1.5x the morph's
    # and 2/3 of no morph's, so a morph that leaves the back where it was fails.
    true_back = V[back] * S
    assert np.linalg.norm((r.V[back] - true_back)[:, 1:], axis=1).max() < 0.05
    # and the seam is continuous
    assert r.inverted_final == 0
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), 1)
    seam = E[r.snapped[E[:, 0]] != r.snapped[E[:, 1]]]
    U = r.V - V
    assert len(seam) and np.linalg.norm(U[seam[:, 0]] - U[seam[:, 1]], axis=1).max() < 0.05


def test_missing_target_curve_names_it():
    V, F = grid(6)
    cons = core.curve_constraints(V, F, {"loop": {**curve_on(V, F, circle(0.5, 20)), "closed": True}})
    with pytest.raises(MeshError, match="loop"):
        core.constraint_values(V, cons, {"other": np.zeros((3, 3))})


def test_ear_box_from_side_extreme_high_curvature():
    m = trimesh.creation.icosphere(subdivisions=4)
    V = np.asarray(m.vertices) * 0.09
    F = np.asarray(m.faces, np.int64)
    k = np.full(len(V), 20.0)
    ear = (V[:, 2] < -0.07) & (np.abs(V[:, 1]) < 0.03) & (np.abs(V[:, 0]) < 0.02)
    k[ear] = 500.0
    lms = {"side_extreme_left": np.array([0.0, 0.0, -0.09]), "side_extreme_right": np.array([0.0, 0.0, 0.09]),
           "chin": np.array([0.08, -0.05, 0.0])}
    boxes = core.ear_boxes(V, F, k, lms, min_region=5)
    assert set(boxes) == {"left"}
    lo, hi = boxes["left"]
    assert core.in_boxes(V[ear], boxes).all()
    assert hi[2] < -0.05



def _bust_with_ears():
    """A head (sphere r 0.09 m) with two high-curvature ear patches at z = +-0.09, on wide
    shoulders (a flat ellipsoid, 0.30 m across, below and behind it) that stick out
    sideways beyond the ears: the least/greatest Z above the chin is a shoulder tip."""
    head = trimesh.creation.icosphere(subdivisions=4)
    Vh = np.asarray(head.vertices) * 0.09
    sh = trimesh.creation.icosphere(subdivisions=4)
    Vs = np.asarray(sh.vertices) * [0.06, 0.03, 0.15] + [-0.12, -0.06, 0.0]
    V = np.vstack([Vh, Vs])
    F = np.vstack([np.asarray(head.faces), np.asarray(sh.faces) + len(Vh)]).astype(np.int64)
    k = np.full(len(V), 20.0)
    ears = {s: (np.arange(len(V)) < len(Vh)) & (sgn * V[:, 2] > 0.07) & (np.abs(V[:, 1]) < 0.03)
            & (np.abs(V[:, 0]) < 0.02) for s, sgn in (("left", -1.0), ("right", 1.0))}
    for m in ears.values():
        k[m] = 500.0
    # the shoulder rims are sharp too (a cut)
    k[len(Vh):][np.abs(Vs[:, 2]) > 0.13] = 500.0
    lms = {"chin": np.array([0.08, -0.08, 0.0]), "head_top": np.array([0.0, 0.09, 0.0])}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        lms[f"side_extreme_{side}"] = V[np.argmin(V[:, 2]) if sgn < 0 else np.argmax(V[:, 2])]
    return V, F, k, lms, ears


def test_ear_boxes_ignore_side_extremes_off_the_head():
    V, F, k, lms, ears = _bust_with_ears()
    assert abs(lms["side_extreme_left"][2]) > 0.14          # the landmark is a shoulder tip
    ext = core.head_side_extremes(V, lms)
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        assert sgn * ext[side][2] == pytest.approx(0.09, abs=1e-3)   # the head's extreme
    boxes = core.ear_boxes(V, F, k, lms, min_region=5)
    assert set(boxes) == {"left", "right"}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        lo, hi = boxes[side]
        assert core.in_boxes(V[ears[side]], {side: boxes[side]}).all()
        assert hi[2] - lo[2] < 0.05                            # an ear, not a shoulder
        assert (sgn * np.array([lo[2], hi[2]]) > 0.05).all()
        assert lo[0] > -0.06                                   # not reaching back to the shoulders


def test_head_side_extremes_keep_landmarks_on_the_head():
    V, F, k, lms, ears = _bust_with_ears()
    edited = dict(lms, side_extreme_left=np.array([0.01, 0.005, -0.088]))
    ext = core.head_side_extremes(V, edited)
    assert np.array_equal(ext["left"], edited["side_extreme_left"])
    without = {kk: v for kk, v in lms.items() if kk not in ("chin", "head_top")}
    assert np.array_equal(core.head_side_extremes(V, without)["left"], lms["side_extreme_left"])

def _folded_grid():
    """Planar grid (+z up) with one interior vertex pushed across its one-ring: the faces
    around it fold over (face normal -z)."""
    V, F = grid(10)
    i = int(np.argmin(np.linalg.norm(V[:, :2] - [0.1, 0.1], axis=1)))
    X = V.copy()
    X[i, 0] += 1.6 * (2.0 / 10)
    return V, F, X, i


def _proj_area(X, F, n):
    return 0.5 * np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]) @ n


def test_untangle_region_unfolds_a_fold():
    V, F, X, i = _folded_grid()
    up = lambda P: np.tile([0.0, 0.0, 1.0], (len(P), 1))  # noqa: E731
    bad = core.inverted_faces(X, F, up)
    assert bad.sum() >= 2
    A = core.adjacency(F, len(V))
    seed = np.zeros(len(V), bool)
    seed[F[bad].ravel()] = True
    region = core.grow(seed, A, 1) & ~np.isin(np.arange(len(V)), boundary(V))
    Y = core.untangle_region(V, X, F, region, lambda C, fids: up(C))
    assert core.inverted_faces(Y, F, up).sum() == 0
    # every triangle touching the region faces +z by the margin (a quarter of its
    # template area, up to the optimiser's tolerance); nothing outside the region moved
    touch = region[F].any(1)
    a0 = _proj_area(V, F, np.array([0.0, 0.0, 1.0]))
    assert (_proj_area(Y, F, np.array([0.0, 0.0, 1.0]))[touch] > 0.2 * a0[touch]).all()
    assert np.array_equal(Y[~region], X[~region])


def test_untangle_region_follows_the_prior_where_the_reference_flips():
    """Inside a crease the target's reference normal flips sign (here: -z on a disc, as
    when the closest target face is on the opposite lip); the test flags a triangle only
    against both the reference and its template normal, so the untangling pulls the fold
    back along the template normal there instead of chasing the flipping reference."""
    V, F, X, i = _folded_grid()
    prior = core.face_normals(V, F)                       # +z
    c = V[i, :2]

    def ref(P):
        N = np.tile([0.0, 0.0, 1.0], (len(P), 1))
        N[np.linalg.norm(P[:, :2] - c, axis=1) < 0.15] *= -1.0
        return N

    bad = core.inverted_faces(X, F, ref, prior=prior)
    assert bad.sum() >= 1
    A = core.adjacency(F, len(V))
    seed = np.zeros(len(V), bool)
    seed[F[bad].ravel()] = True
    region = core.grow(seed, A, 1) & ~np.isin(np.arange(len(V)), boundary(V))
    Y = core.untangle_region(V, X, F, region, lambda C, fids: ref(C), prior=prior)
    assert core.inverted_faces(Y, F, ref, prior=prior).sum() == 0
    touch = region[F].any(1)
    assert (np.einsum("ij,ij->i", core.face_normals(Y, F)[touch], prior[touch]) > 0).all()


def _thin_slab(gap=2e-4, size=0.02, n=24):
    """A closed slab ``size`` x ``size`` x ``gap`` (metres) with ``n`` x ``n`` vertices per
    big face: the template's closed lips or lids in miniature (two sheets ``gap`` apart)."""
    box = trimesh.creation.box(extents=(size, size, gap))
    V, F = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=size / n)
    m = trimesh.Trimesh(V, F, process=True)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def test_self_intersections_are_separated_by_smoothing_in_space():
    V, F = _thin_slab()
    assert not geometry.self_intersecting_faces(V, F).any()
    # the top sheet dips through the bottom one in the middle (both "snapped" onto one
    # target surface with a displacement that differs across the 0.2 mm gap)
    r = np.linalg.norm(V[:, :2], axis=1)
    X = V.copy()
    top = V[:, 2] > 0
    X[top, 2] -= 5e-4 * np.exp(-(r[top] / 3e-3) ** 2)
    before = geometry.self_intersecting_faces(X, F)
    assert before.sum() > 20
    Y, counts = core.separate_self_intersections(V, X, F)
    assert counts[0] == before.sum() and counts[-1] == 0
    assert not geometry.self_intersecting_faces(Y, F).any()
    # away from the crossing (beyond the smoothed rings and the kernel) nothing moved
    far = r > 9e-3
    np.testing.assert_array_equal(Y[far], X[far])
    # both sheets moved together: the gap is kept where they crossed
    mid = r < 1e-3
    assert np.all(Y[mid & top, 2] > Y[mid & ~top, 2].max())
    # a skin that does not cross itself comes back unchanged; so does a translated one
    W = V + np.array([0.01, -0.02, 0.03])
    Z, c = core.separate_self_intersections(V, W, F)
    assert c == [0]
    np.testing.assert_array_equal(Z, W)


def test_envelope_faces_leave_out_an_enclosed_cavity():
    # a ball of radius 0.1 with a cavity of radius 0.03 inside it (the cavity's wall faces
    # into the cavity, as a scan's mouth bag faces its air); the level set is the
    # shrink-wrapped ball's signed distance, negative inside, cavity included
    outer = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    cav = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    V = np.vstack([outer.vertices, cav.vertices])
    F = np.vstack([outer.faces, cav.faces[:, ::-1] + len(outer.vertices)])

    def phi(P):
        return np.linalg.norm(P, axis=1) - 0.1

    keep = core.envelope_faces(V, F, phi, 0.003)
    assert keep[:len(outer.faces)].all() and not keep[len(outer.faces):].any()
    # a face turned inward on the outer ball (its normal into the solid) is not either
    F2 = F.copy()
    F2[0] = F2[0, ::-1]
    assert not core.envelope_faces(V, F2, phi, 0.003)[0]
