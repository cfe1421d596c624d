"""The remesh takes the ear/horn region with the flesh (§9.1): one contiguous flesh mesh
that reaches into the ear, whose ear surface is labelled apart from the skin, and whose
skin nodes are still bound to the morphed skin's own triangles."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.target.remesh import core as rc
from anatomorph.tasks import geometry, tetmesh
from anatomorph.tasks.template.tets import core as tc
from tests.remesh.shapes import ellipsoid, sphere


@pytest.mark.slow  # two fTetWild runs (the flesh, then its remesh), as the other remesh tests
def test_remesh_with_an_ear_is_one_flesh_mesh():
    from scipy.sparse.csgraph import connected_components

    from anatomorph.tasks.target.ears_horns import core as ec

    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    CV, CF = sphere(0.04, 2, (0.0, 0.04, 0.0))
    JV, JF = sphere(0.03, 2, (0.03, -0.06, 0.0))
    TV, TT, info = tc.flesh_tets((SV, SF), [(CV, CF), (JV, JF)], edge_length_rel=0.08,
                                 epsilon_rel=2e-3, num_opt_iter=10)
    # the ear: what a sphere on the side adds beyond the skin, as ear_region makes it
    h = 0.004
    origin = np.array([-0.04, -0.04, 0.04])
    P = ec.grid_points(origin, h, (21, 21, 21))
    ear = np.linalg.norm(P - np.array([0.0, 0.0, 0.095]), axis=-1) < 0.022
    inside = (geometry.winding_number(SV, SF, P.reshape(-1, 3)) > 0.5).reshape(ear.shape)
    m = ec.flood_fill(ear | inside, inside, np.ones_like(ear))
    from scipy import ndimage
    m = m | (ndimage.binary_dilation(m) & inside)
    EV, EF = ec.region_surface(m, origin, h)
    r = rc.remesh(TV, TT, skin=(SV, SF), cranium=(CV, CF), jaw=(JV, JF), extra=(EV, EF),
                  edge_length_m=0.012, epsilon_rel=2e-3, num_opt_iter=10, open_mode="never")
    q = tetmesh.quality(r.TV, r.TT)
    assert q["n_inverted"] == 0 and q["min_dihedral_deg"]["min"] >= 5.0
    assert r.TV[:, 2].max() > 0.1                       # the flesh reaches into the ear
    lab = r.info.bface_label
    assert (lab == rc.LABEL_EARS).sum() > 0
    ear_faces = r.info.bface[lab == rc.LABEL_EARS]
    assert r.TV[ear_faces].mean(1)[:, 2].min() > 0.05   # only out there
    assert (r.info.skin_face < len(SF)).all() and r.info.skin_dist.max() < 0.004
    # one connected mesh
    n = len(r.TV)
    import scipy.sparse as sp
    e = r.TT[:, [0, 1, 1, 2, 2, 3]].reshape(-1, 2)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    assert connected_components(A, directed=False)[0] == 1
    assert r.report["ears_horns"]["boundary_faces"] == int((lab == rc.LABEL_EARS).sum())
