"""The remesh's sliver repair (minimum dihedral >= 5 deg guaranteed): slivers whose
four nodes are all on the boundary -- which the node-smoothing pass (boundary fixed) and
the closing peel cannot fix -- are repaired by edge removal / flips and by sliding boundary
nodes along their surface; the boundary stays a closed manifold on the input surface and
the skin binding valid. The remesh retries fTetWild and then fails loudly."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks import geometry, tetmesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.remesh import core as rc
from anatomorph.tasks.target.remesh import repair as rp
from tests.remesh.shapes import sphere, tet_block


def _closed_manifold(TT):
    BF, _, _ = tetmesh.boundary_faces(TT)
    E = np.sort(BF[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, c = np.unique(E, axis=0, return_counts=True)
    return bool((c == 2).all())


def _slab():
    """4 x 4 x 1 cells of Kuhn tets (every node on the boundary), the top's inner nodes
    slid within the top plane by up to 0.6 cells (fixed seed): slivers and inverted tets
    with four boundary nodes; the closed box surface."""
    import trimesh

    TV, TT = tet_block(4, 0.04)
    TT = TT[TV[TT].mean(1)[:, 2] < -0.01]
    used = np.unique(TT)
    remap = np.full(len(TV), -1)
    remap[used] = np.arange(len(used))
    TV, TT = TV[used], remap[TT]
    lo, hi = TV.min(0), TV.max(0)
    box = trimesh.creation.box(bounds=[lo, hi])
    top = np.flatnonzero((np.abs(TV[:, 2] - hi[2]) < 1e-12) & (np.abs(TV[:, :2]) < 0.019).all(1))
    X = TV.copy()
    X[top, :2] += np.random.default_rng(0).uniform(-0.6, 0.6, (len(top), 2)) * 0.01
    return X, TT, (np.asarray(box.vertices), np.asarray(box.faces, np.int64)), float(np.prod(hi - lo))


def test_edge_removal_fans_keep_orientation_and_volume():
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    P = rng.uniform(size=(50, 3))
    T, _ = tetmesh.orient_tets(P, Delaunay(P).simplices.astype(np.int64))
    M = rp._Mesh(P, T)
    E = np.unique(np.sort(T[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), 1), axis=0)
    n_valid = 0
    for a, b in E:
        tets, ring, closed = rp._ring(M, int(a), int(b))
        assert len(ring) == len(tets) + (0 if closed else 1)
        if not closed:
            continue
        v0 = tetmesh.tet_volumes(P, T[tets]).sum()
        for new, _ in rp.edge_removal_candidates(int(a), int(b), ring):
            v = tetmesh.tet_volumes(P, new)
            assert not (v < 0).all()          # the orientation rule is consistent
            if (v > 0).all():                 # a valid fan fills the edge's star exactly
                n_valid += 1
                assert v.sum() == pytest.approx(v0, rel=1e-10)
    assert n_valid > 100


def test_all_boundary_node_slivers_are_repaired_on_the_surface():
    X, TT, box, vol = _slab()
    BF, _, _ = tetmesh.boundary_faces(TT)
    bnd = np.zeros(len(X), bool)
    bnd[BF.ravel()] = True
    assert bnd.all()                                  # no free node anywhere
    s0 = rp.tet_score(X, TT)
    assert (s0 < 0).sum() >= 2 and (s0 < 5).sum() >= 4
    # what the remesh did before: smoothing with the boundary fixed, then the peel
    Y, _ = rc.improve_quality(X, TT, bnd)
    keep = rc.peel_bad(Y, TT, rp.tet_score(Y, TT) < 5.0)
    assert (rp.tet_score(Y, TT[keep]) < 5.0).any()
    # the repair, with bindings: the slab is the "skin" (two far bones unused)
    far = [sphere(0.01, 1, (1.0, 0.0, 0.0)), sphere(0.01, 1, (-1.0, 0.0, 0.0))]
    surfs = [box] + far
    X1, TT1, info, _ = rc._rebuild(X, TT, surfs, 1e-6)
    assert (info.bface_label == tetmesh.LABEL_SKIN).all()
    Xo = X1 + 0.5                                       # some "opened" positions
    X2, TT2, info2, Xo2, rep = rc._repair(X1, TT1, info, Xo, surfs, 1e-6, 5.0, False, 1e-6)
    s2 = rp.tet_score(X2, TT2)
    assert s2.min() >= 5.0 and rep["after"]["n_below"] == 0 and rep["before"]["n_below"] >= 4
    assert (tetmesh.tet_volumes(X2, TT2) > 0).all()
    assert tetmesh.tet_volumes(X2, TT2).sum() == pytest.approx(vol, rel=1e-9)   # same domain
    assert _closed_manifold(TT2) and len(X2) == len(X)
    d, _, _ = geometry.closest_points(*box, X2)
    assert d.max() < 1e-12                                 # boundary nodes on the surface
    # the rebuilt boundary and skin binding match the new mesh
    BF2, _, _ = tetmesh.boundary_faces(TT2)
    assert {tuple(sorted(f)) for f in BF2.tolist()} == {tuple(sorted(f)) for f in info2.bface.tolist()}
    bound = np.einsum("ki,kij->kj", info2.skin_bary, box[0][box[1][info2.skin_face]])
    assert np.abs(bound - X2[info2.skin_nodes]).max() < 1e-12
    assert len(info2.skin_nodes) == len(X2)
    assert np.allclose(Xo2 - X2, 0.5)                       # opened positions moved alike


def test_repair_of_delaunay_slivers():
    # Delaunay of an icosphere's vertices + jittered interior points: slivers
    from scipy.spatial import Delaunay

    SV, SF = sphere(0.05, 2)
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(*[np.linspace(-0.02, 0.02, 4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    P = np.vstack([SV, g + rng.uniform(-0.003, 0.003, g.shape)])
    T, _ = tetmesh.orient_tets(P, Delaunay(P).simplices.astype(np.int64))
    assert (rp.tet_score(P, T) < 5).sum() >= 8
    X, T2, rep = rp.repair_slivers(P, T, surfaces=[(SV, SF)],
                                   face_label=lambda B: np.ones(len(B), np.int64), surface_tol=1e-3)
    assert rp.tet_score(X, T2).min() >= 5.0 and rep["after"]["n_below"] == 0
    assert _closed_manifold(T2)
    d, _, _ = geometry.closest_points(SV, SF, X[np.unique(tetmesh.boundary_faces(T2)[0])])
    assert d.max() < 1e-12


def _fake_result(X, TT):
    q = tetmesh.quality(X, TT)
    return rc.RemeshResult(TV=X, TT=TT, info=None, cell_data={}, TV_open=X, skin_open=X,
                           jaw_open=X, report={"quality": q, "seconds": {"total": 0.0}})


def test_remesh_retries_fTetWild_then_fails_loudly(monkeypatch):
    X, TT, _, _ = _slab()                     # slivers under 5 deg
    G, GT = tet_block(2)                      # good tets
    calls = []

    def once(TV, TT_, **kw):
        calls.append(kw["edge_length_m"])
        return _fake_result(G, GT) if len(calls) == 3 else _fake_result(X, TT)

    monkeypatch.setattr(rc, "_remesh_once", once)
    r = rc.remesh(None, None, edge_length_m=0.01, retries=2)
    assert calls == pytest.approx([0.01, 0.0103, 0.0106])
    assert r.report["quality_ok"] and [a["ok"] for a in r.report["attempts"]] == [False, False, True]
    calls.clear()
    with pytest.raises(MeshError, match="still under 5 deg"):
        rc.remesh(None, None, edge_length_m=0.01, retries=1)
    assert len(calls) == 2
    calls.clear()
    r = rc.remesh(None, None, edge_length_m=0.01, retries=1, strict=False)
    assert not r.report["quality_ok"] and len(calls) == 2


def test_facing_partners_are_the_other_lid():
    """Across a closed slit (1 mm), the skin facing the lower lid's vertices is the upper
    lid's (the remesh lifts both, not only the side :func:`fusion_risk` flagged)."""
    from tests.remesh.shapes import slit_model

    M = slit_model(gap=1e-3)
    SV, SF = M["skin"]
    risk = rc.fusion_risk(SV, SF, 3e-3)
    lower = np.flatnonzero(risk & (SV[:, 1] < 0) & (np.abs(SV[:, 1]) < 1e-3))
    assert len(lower) > 10
    p = rc.facing_partners(SV, SF, lower, 3e-3)
    assert p.sum() >= len(lower) // 2
    assert np.allclose(SV[p, 1], 5e-4)                    # all on the upper lid's face
    slit_x = SV[lower, 0].min() - 1e-9
    assert (SV[p, 0] >= slit_x - 0.008).all()
    assert not rc.facing_partners(SV, SF, lower, 0.5e-3).any()   # the gap is wider
