"""The local remesh strategy (tasks/target/remesh/local.py) on a tiny box "head" made in
code (tests/remesh/shapes.py ``slit_model``: Kuhn tets, a cranium and a jaw block, a
closed mouth slit): a few spoiled tets are repaired and every other tet is kept bit for
bit; a result that misses a guarantee, or flesh beyond the skin, falls back to the
whole-head path, and the report says so."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks import tetmesh
from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.remesh import core as rc
from anatomorph.tasks.target.remesh import local
from tests.remesh.shapes import slit_model, tet_block


def _kw(M, **over):
    kw = dict(skin=M["skin"], cranium=M["cranium"], jaw=M["jaw"],
              cranium_nodes=M["cranium_nodes"], jaw_nodes=M["jaw_nodes"],
              lid_region=np.ones(len(M["skin"][0]), bool), edge_length_m=0.008,
              epsilon_rel=1e-3, min_dihedral_deg=5.0)
    kw.update(over)
    return kw


def _spoiled(M):
    """The model's tets with one interior node (the one farthest from the boundary)
    pushed almost onto the plane of a neighbour face: a few of its tets are slivers or
    inverted, every other tet untouched. Returns ``(TV, spoiled node, its tets)``."""
    TV, TT = M["TV"].copy(), M["TT"]
    BF, _, _ = tetmesh.boundary_faces(TT)
    bn = np.unique(BF.ravel())
    d = np.linalg.norm(TV[:, None] - TV[bn][None], axis=2).min(1)
    v = int(np.argmax(d))
    t = np.flatnonzero((TT == v).any(1))
    f = [x for x in TT[t[0]] if x != v]
    c = TV[f].mean(0)
    TV[v] = c + 0.02 * (TV[v] - c)
    return TV, v, t


def test_local_repairs_the_spoiled_tets_and_keeps_the_rest_bit_for_bit():
    M = slit_model()
    TV, v, t = _spoiled(M)
    assert tetmesh.quality(TV, M["TT"])["n_below_5deg"] > 0
    cell = {"muscle_id": np.arange(len(M["TT"]))[:, None] % 7,
            "fibre": np.tile([[1.0, 0.0, 0.0]], (len(M["TT"]), 1))}
    r = rc.remesh(TV, M["TT"], strategy="local", cell_data=cell, **_kw(M))
    s = r.report["strategy"]
    assert s["ran"] == "local" and s["fallback_reason"] is None and s["local_checks"]["ok"]
    q = tetmesh.quality(r.TV, r.TT)
    assert q["n_inverted"] == 0 and q["min_dihedral_deg"]["min"] >= 5.0
    # the tets away from the spoiled node (the smoothing moves the nodes of the spoiled
    # tets' neighbours: two rings): same nodes, same order, same data
    near = np.zeros(len(TV), bool)
    near[v] = True
    for _ in range(2):
        near[M["TT"][near[M["TT"]].any(1)].ravel()] = True
    keep = ~near[M["TT"]].any(1)
    assert keep.sum() > 0.8 * len(keep)
    old = TV[M["TT"][keep]].reshape(int(keep.sum()), -1)
    new = r.TV[r.TT].reshape(len(r.TT), -1)
    lookup = {row.tobytes(): i for i, row in enumerate(new)}
    hit = [lookup.get(row.tobytes()) for row in old]
    assert None not in hit
    hit = np.array(hit)
    assert np.array_equal(r.cell_data["muscle_id"][hit], cell["muscle_id"][keep])
    assert np.array_equal(r.cell_data["fibre"][hit], cell["fibre"][keep])
    # bindings and labels of the result are valid
    ch = local.guarantees(r.TV, r.TT, r.info, min_dihedral_deg=5.0, cell_data=r.cell_data)
    assert ch["ok"], ch["failed"]
    assert set(np.unique(r.info.bface_label)) <= {1, 2, 3}
    # deterministic: the same inputs give the same bytes
    r2 = rc.remesh(TV, M["TT"], strategy="local", cell_data=cell, **_kw(M))
    assert r2.TV.tobytes() == r.TV.tobytes() and r2.TT.tobytes() == r.TT.tobytes()


def _fake_whole(calls):
    G, GT = tet_block(2)

    def whole(TV, TT, **kw):
        calls.append(kw)
        return rc.RemeshResult(TV=G, TT=GT, info=None, cell_data={}, TV_open=G, skin_open=G,
                               jaw_open=G, report={"quality": tetmesh.quality(G, GT)})
    return whole


def _block_model():
    """A cube of Kuhn tets, its boundary the skin, two small bones far outside."""
    TV, TT = tet_block(2)
    BF, _, _ = tetmesh.boundary_faces(TT)
    G, GT = tet_block(1, 0.01)
    GF, _, _ = tetmesh.boundary_faces(GT)
    return dict(TV=TV, TT=TT, skin=(TV, BF), cranium=(G + 0.1, GF), jaw=(G - 0.1, GF),
                cranium_nodes=np.zeros(0, np.int64), jaw_nodes=np.zeros(0, np.int64))


def test_local_falls_back_to_the_whole_path_when_it_misses_a_guarantee(monkeypatch):
    M = _block_model()
    calls = []
    monkeypatch.setattr(rc, "_remesh_whole", _fake_whole(calls))
    # Kuhn tets have 45 deg minimum dihedral angles: a 50 deg floor cannot be met locally
    kw = _kw(M, min_dihedral_deg=50.0, lid_region=None)
    r = rc.remesh(M["TV"], M["TT"], strategy="local", max_repair_frac=1.0, **kw)
    s = r.report["strategy"]
    assert len(calls) == 1 and s["requested"] == "local" and s["ran"] == "whole"
    assert "under 50 deg" in s["fallback_reason"] and not s["local_checks"]["ok"]
    # ... and with most of the flesh to repair the local repair is not even tried
    r = rc.remesh(M["TV"], M["TT"], strategy="local", **kw)
    assert "not tried" in r.report["strategy"]["fallback_reason"] and len(calls) == 2


def test_local_falls_back_with_flesh_beyond_the_skin(monkeypatch):
    M = slit_model()
    calls = []
    monkeypatch.setattr(rc, "_remesh_whole", _fake_whole(calls))
    G, GT = tet_block(2)
    BF, _, _ = tetmesh.boundary_faces(GT)
    r = rc.remesh(M["TV"], M["TT"], strategy="local", extra=(G + 0.03, BF), **_kw(M))
    s = r.report["strategy"]
    assert len(calls) == 1 and s["ran"] == "whole" and "ears" in s["fallback_reason"]


def test_whole_is_the_default_and_an_unknown_strategy_fails(monkeypatch):
    calls = []
    monkeypatch.setattr(rc, "_remesh_whole", _fake_whole(calls))
    M = slit_model()
    r = rc.remesh(M["TV"], M["TT"], **_kw(M))
    assert r.report["strategy"]["ran"] == "whole" and r.report["strategy"]["fallback_reason"] is None
    with pytest.raises(MeshError, match="strategy"):
        rc.remesh(M["TV"], M["TT"], strategy="nearby", **_kw(M))


def test_local_unbridges_a_slit_spanned_by_the_morphed_tets():
    # tets through the slit's cells too: flesh joins the two "lips" across the slit
    M = slit_model()
    from tests.remesh.shapes import grid_tets, slit_grid
    h, n, gap = 0.008, (8, 8, 6), 1e-3
    nx, ny, nz = n
    xs, ys, zs = slit_grid(gap, h, n)
    occ = np.ones((nx, len(ys) - 1, nz), bool)
    occ[2:nx - 3, ny // 2 + 2:ny // 2 + 4, 2:nz - 2] = False
    occ[3:nx - 2, ny // 2 - 3:ny // 2 - 1, 2:nz - 2] = False
    TV, TT = grid_tets(occ, xs, ys, zs)
    from anatomorph.tasks.target.remesh.lids import gap_probes, gap_state
    probes = gap_probes(*M["skin"], np.ones(len(M["skin"][0]), bool))
    assert gap_state(TV, TT, *probes)[1].sum() > 0          # bridged before
    BF, _, _ = tetmesh.boundary_faces(TT)
    lab, _ = tetmesh.label_faces(TV, BF, [M["skin"], M["cranium"], M["jaw"]], tol=1e-4)
    r = rc.remesh(TV, TT, strategy="local",
                  **_kw(M, cranium_nodes=np.unique(BF[lab == 2]), jaw_nodes=np.unique(BF[lab == 3])))
    s = r.report["strategy"]
    assert s["ran"] == "local", s["fallback_reason"]
    assert gap_state(r.TV, r.TT, *probes)[1].sum() == 0      # no gap bridged after
    assert r.report["gaps"]["bridged_morphed"] > 0 and r.report["gaps"]["bridged"] == 0
