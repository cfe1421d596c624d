"""Collision repair on synthetic shapes: a "bone" sphere poking out of an ellipsoid "skin"
and an "eye" sphere poking into it are separated by moving only the inner surface."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.target.collisions import core
from tests.remesh.shapes import ellipsoid, sphere


def _tri_intersections(V1, F1, V2, F2):
    """Pairs of intersecting triangles (exact libigl test on bounding-box candidates)."""
    import igl
    from scipy.spatial import cKDTree

    c1, c2 = V1[F1].mean(1), V2[F2].mean(1)
    r1 = np.linalg.norm(V1[F1] - c1[:, None], axis=2).max(1)
    r2 = np.linalg.norm(V2[F2] - c2[:, None], axis=2).max(1)
    tree = cKDTree(c2)
    n = 0
    for i, js in enumerate(tree.query_ball_point(c1, r1 + r2.max())):
        for j in js:
            a, b = V1[F1[i]][:, None], V2[F2[j]][:, None]
            if igl.tri_tri_intersection_test_3d(*(x.reshape(1, 3) for x in (a[0], a[1], a[2], b[0], b[1], b[2])))[0]:
                n += 1
    return n


def test_bone_pushed_inside():
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    BV, BF = sphere(0.04, 3, (0.0, 0.0, 0.055))   # pokes ~15 mm out through z = 0.08
    assert core.side_of(SV, SF, BV) == -1
    v0 = core.violations(SV, SF, BV, BF, -1)
    assert v0["vertices_across"] > 0 and _tri_intersections(SV, SF, BV, BF) > 0
    X, rep = core.separate(SV, SF, BV, BF, margin=1e-3)
    assert rep["after"]["samples_across"] == 0 and rep["after"]["vertices_within_margin"] == 0
    assert _tri_intersections(SV, SF, X, BF) == 0
    d, _, _ = core.signed_distance(SV, SF, X)
    assert d.max() <= -1e-3 * 0.99
    # vertices that were well inside did not move
    d0, _, _ = core.signed_distance(SV, SF, BV)
    # smoothing fades out (centroid and edge-midpoint samples move their vertices too)
    assert np.abs(X[d0 < -0.01] - BV[d0 < -0.01]).max() < 3e-4
    assert np.abs(X[d0 < -0.03] - BV[d0 < -0.03]).max() == 0.0
    assert rep["side"] == "inside" and rep["max_move_m"] < 0.02


def test_eye_pushed_outside_and_clean_pair_untouched():
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    EV, EF = sphere(0.02, 2, (0.112, 0.0, 0.0))    # mostly outside, dips 8 mm into the skin
    assert core.side_of(SV, SF, EV) == 1
    X, rep = core.separate(SV, SF, EV, EF, margin=5e-4)
    assert rep["before"]["vertices_across"] > 0 and rep["after"]["samples_across"] == 0
    assert _tri_intersections(SV, SF, X, EF) == 0
    CV, CF = sphere(0.03, 2)
    Y, rep2 = core.separate(SV, SF, CV, CF)
    assert np.array_equal(Y, CV) and rep2["moved_vertices"] == 0


def test_collisions_step(tmp_path):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.collisions.task import collisions

    store = Store(tmp_path / "cache")
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    BV, BF = sphere(0.04, 2, (0.0, 0.0, 0.055))
    EV, EF = sphere(0.02, 2, (0.112, 0.0, 0.0))
    refs = dict(morphed_skin=store.put_mesh(SV, SF), cranium=store.put_mesh(BV, BF),
                jaw=store.put_mesh(BV * 0.3, BF), parts=store.put_arrays(eye_l_V=EV, eye_l_F=EF))
    with run_context(store, "t", mode="direct"):
        out = collisions(**refs, margin_mm=1.0)
    rep = store.load_json(out["report"])
    assert rep["cranium"]["before"]["vertices_across"] > 0
    assert all(r["after"]["samples_across"] == 0 for r in rep.values())
    assert rep["eye_l"]["side"] == "outside" and rep["jaw"]["moved_vertices"] == 0
    P = store.load_arrays(out["parts"])
    assert P["eye_l_F"].shape == EF.shape and not np.array_equal(P["eye_l_V"], EV)


def test_part_across_thin_wall_is_dented_not_pushed_through():
    """A "tooth" (outside the skin) deep in the rim of a flesh wall thinner than its
    penetration (the upper incisors in the lip): its samples are closest to the wall's
    far face. The move towards that face used to push it through (12 samples still across
    after 20 passes, 5.6 mm moves); the part is dented along its own inward normal."""
    SV, SF = ellipsoid((0.03, 0.03, 0.004), 4)           # an 8 mm thick "lip"
    TV, TF = sphere(0.006, 2, (0.0, 0.032, 0.0035))
    assert _tri_intersections(SV, SF, TV, TF) > 0
    X, rep = core.separate(SV, SF, TV, TF, side=1, margin=5e-4)
    assert rep["before"]["samples_across"] > 50
    assert rep["after"]["samples_across"] == 0 and _tri_intersections(SV, SF, X, TF) == 0
    assert rep["max_move_m"] < 4e-3 and rep["iterations"] < 10


def test_teeth_prefit_moves_the_part_as_a_whole():
    """``prefit``: a part set 5 mm into the skin is moved out nearly rigidly (translation
    passes) instead of being dented."""
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    EV, EF = sphere(0.01, 2, (0.105, 0.0, 0.0))
    X0, rep0 = core.separate(SV, SF, EV, EF, side=1, margin=5e-4)
    X, rep = core.separate(SV, SF, EV, EF, side=1, margin=5e-4, prefit=10)
    for Y, r in ((X0, rep0), (X, rep)):
        assert r["before"]["samples_across"] > 100 and r["after"]["samples_across"] == 0
        assert _tri_intersections(SV, SF, Y, EF) == 0
    spread = lambda Y: np.linalg.norm((Y - EV) - (Y - EV).mean(0), axis=1).max()  # noqa: E731
    assert rep["prefit_passes"] >= 1 and spread(X) < 5e-4 < 3e-3 < spread(X0)


def test_skin_fold_through_a_coarse_part_between_its_samples():
    """A thin inward spike of the skin (a long-edged fold, like a capped nostril's fan)
    through a facet of a coarse bone: every sample of the bone (vertices, centroids, edge
    midpoints) is inside the skin, yet the surfaces intersect. The edge/triangle check
    must find and remove it; the samples alone cannot."""
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    SV = SV.copy()
    SV[int(np.argmax(SV[:, 2])), 2] = 0.03           # the top vertex pulled 5 cm inward
    BV, BF = sphere(0.055, 0, (0.008, 0.003, 0.0))   # an icosahedron, its top facet pierced
    assert core.violations(SV, SF, BV, BF, -1)["samples_across"] == 0
    assert _tri_intersections(SV, SF, BV, BF) > 0
    Y, rep0 = core.separate(SV, SF, BV, BF, side=-1, margin=5e-4, edge_check=False)
    assert rep0["after"]["edge_crossings"] > 0 and _tri_intersections(SV, SF, Y, BF) > 0
    X, rep = core.separate(SV, SF, BV, BF, side=-1, margin=5e-4)
    assert rep["before"]["edge_crossings"] > 0
    assert rep["after"]["edge_crossings"] == 0 and rep["after"]["samples_across"] == 0
    assert _tri_intersections(SV, SF, X, BF) == 0
    assert sum(len(c) for c in core.crossings(SV, SF, X, BF)) == 0


def test_crossings_agree_with_exact_triangle_tests():
    """The pruned edge/triangle test finds a crossing exactly when libigl's triangle-pair
    test does, on shifted pairs of spheres (touching, crossing, apart)."""
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    for dz, expect in ((0.0, False), (0.045, True), (0.07, True), (0.2, False)):
        BV, BF = sphere(0.04, 2, (0.0, 0.0, dz))
        n = sum(len(c) for c in core.crossings(SV, SF, BV, BF))
        assert (n > 0) == expect == (_tri_intersections(SV, SF, BV, BF) > 0), dz


def test_max_move_caps_every_vertex():
    """``max_move`` (the step uses it for the teeth, whose dents ran away where the passes
    did not converge): no vertex moves further, and what is left across is reported."""
    SV, SF = ellipsoid((0.03, 0.03, 0.004), 4)
    TV, TF = sphere(0.006, 2, (0.0, 0.032, 0.0035))
    X, rep = core.separate(SV, SF, TV, TF, side=1, margin=5e-4, max_move=1e-3)
    assert np.linalg.norm(X - TV, axis=1).max() <= 1e-3 * (1 + 1e-9)
    assert rep["max_move_m"] <= 1e-3 * (1 + 1e-9)
    assert rep["after"]["samples_across"] > 0     # 1 mm is not enough here: reported
    # not converged: the pass kept is never worse than the start
    assert rep["converged"] is False
    assert rep["after"]["samples_across"] <= rep["before"]["samples_across"]


def _spiked_bone():
    """An ellipsoid skin and a bone sphere with its top vertex pulled 1 cm out through
    the skin (a thin process of a part across a skin fold)."""
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    BV, BF = sphere(0.05, 2)
    BV = BV.copy()
    top = int(np.argmax(BV[:, 2]))
    BV[top, 2] = 0.09
    return SV, SF, BV, BF, top


def test_retract_fairs_a_spike_back_into_the_part():
    SV, SF, BV, BF, top = _spiked_bone()
    assert core.violations(SV, SF, BV, BF, -1)["vertices_across"] == 1
    assert _tri_intersections(SV, SF, BV, BF) > 0
    X, k, score = core.retract(SV, SF, BV, BF, -1, margin=5e-4, passes=10)
    assert score == (0, 0) and 1 <= k <= 3
    assert _tri_intersections(SV, SF, X, BF) == 0
    d, _, _ = core.signed_distance(SV, SF, X)
    assert d.max() < 0
    # only the spike and its neighbourhood moved; the spike now lies within the sphere's
    # radius (the mean of its neighbours), the rest of the sphere is untouched
    moved = np.flatnonzero(np.linalg.norm(X - BV, axis=1) > 0)
    assert top in moved and len(moved) <= 7
    assert np.linalg.norm(X[top]) <= 0.05
    far = np.linalg.norm(sphere(0.05, 2)[0] - (0.0, 0.0, 0.05), axis=1) > 0.02   # beyond its ring
    assert far.sum() > 150 and np.array_equal(X[far], BV[far])


def test_separate_retracts_what_its_passes_leave_across():
    """``retract_passes``: what the collision passes leave across the skin (here no pass
    at all, ``max_iter=0``) is faired into the part, and reported; without it the spike
    stays across."""
    SV, SF, BV, BF, top = _spiked_bone()
    X0, rep0 = core.separate(SV, SF, BV, BF, side=-1, margin=5e-4, max_iter=0)
    assert rep0["after"]["samples_across"] > 0 and rep0["retract_passes"] == 0
    X, rep = core.separate(SV, SF, BV, BF, side=-1, margin=5e-4, max_iter=0, retract_passes=10)
    assert rep["after"]["samples_across"] == 0 and rep["after"]["edge_crossings"] == 0
    assert rep["retract_passes"] >= 1 and rep["retracted_vertices"] >= 1
    assert _tri_intersections(SV, SF, X, BF) == 0


def test_remembered_sample_queries_equal_fresh_ones():
    """The per-surface sample query (distinct samples once, unmoved samples kept) gives the
    fresh per-call answers bit for bit, before and after some vertices move; and the
    shared :class:`core.Skin` leaves :func:`core.separate` unchanged."""
    from anatomorph.tasks import geometry

    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    BV, BF = sphere(0.04, 3, (0.0, 0.0, 0.055))
    q = core._SkinAtSamples(geometry.MeshTree(SV, SF), BF, len(BV))
    X = BV.copy()
    for step in range(3):
        Ps, d, C, fi, dist = q(X)
        P0 = core._samples(X, BF)
        d0, C0, fi0 = core.signed_distance(SV, SF, P0)
        assert np.array_equal(Ps, P0) and np.array_equal(d, d0) and np.array_equal(C, C0)
        assert np.array_equal(fi, fi0) and np.array_equal(dist, geometry.closest_points(SV, SF, P0)[0])
        X = X.copy()
        X[step * 7:(step + 1) * 40] -= 0.003
    # a shared skin carries nothing from one surface to the next
    EV, EF = sphere(0.015, 2, (0.0, 0.1, 0.0))
    skin = core.Skin(SV, SF)
    for V, F in ((EV, EF), (BV, BF)):
        a = core.separate(SV, SF, V, F, margin=1e-3)
        b = core.separate(SV, SF, V, F, margin=1e-3, skin=skin)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
