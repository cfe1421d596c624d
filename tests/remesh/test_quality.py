"""The remesh's final quality pass (goal: minimum dihedral >= 5 deg): interior nodes
pushed into slivers are moved back, the boundary nodes stay exactly."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.target.remesh import core as rc
from anatomorph.tasks import tetmesh
from tests.remesh.shapes import tet_block


def test_improve_quality_fixes_slivers_with_the_boundary_fixed():
    TV, TT = tet_block(4)
    BF, _, _ = tetmesh.boundary_faces(TT)
    fixed = np.zeros(len(TV), bool)
    fixed[np.unique(BF.ravel())] = True
    interior = np.flatnonzero(~fixed)
    rng = np.random.default_rng(3)
    X = TV.copy()
    h = 0.01
    # the interior nodes jittered by up to 0.45 cells: slivers
    for v in interior:
        X[v] += rng.uniform(-0.45, 0.45, 3) * h
    s0 = rc._tet_score(X, TT)
    assert (s0 < 5.0).sum() >= 3          # slivers and a few inverted ones (score -1)
    Y, rep = rc.improve_quality(X, TT, fixed, min_dihedral_deg=5.0)
    s1 = rc._tet_score(Y, TT)
    assert np.array_equal(Y[fixed], X[fixed])
    assert rep["before"]["n_below"] == int((s0 < 5.0).sum())
    assert s1.min() >= 5.0 and rep["after"]["n_below"] == 0 and rep["after"]["min_deg"] == s1.min()
    assert (tetmesh.tet_volumes(Y, TT) > 0).all()


def test_improve_quality_leaves_a_good_mesh_alone():
    TV, TT = tet_block(2)
    Y, rep = rc.improve_quality(TV, TT, np.zeros(len(TV), bool))
    assert np.array_equal(Y, TV) and rep["moves"] == 0 and rep["passes"] == 0
