"""Remesh (§9) on synthetic shapes: a distorted ellipsoid "head" with two inner "bones"
comes back with 0 inverted tets, min dihedral >= 5 deg and its skin nodes on the skin;
a closed slit "mouth" stays open through the remesh when the jaw is opened first."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks import geometry, tetmesh

from anatomorph.tasks.target.remesh import core as rc
from anatomorph.tasks.template.tets import core as tc
from tests.remesh.shapes import ellipsoid, slit_model, sphere


def _warp(X):
    return X + 0.01 * np.sin(np.asarray(X) * 25.0)


@pytest.fixture(scope="module")
def head():
    SV, SF = ellipsoid((0.1, 0.12, 0.08), 3)
    CV, CF = sphere(0.04, 2, (0.0, 0.04, 0.0))
    JV, JF = sphere(0.03, 2, (0.03, -0.06, 0.0))
    TV, TT, info = tc.flesh_tets((SV, SF), [(CV, CF), (JV, JF)], edge_length_rel=0.08,
                                 epsilon_rel=2e-3, num_opt_iter=10)
    return dict(skin=(SV, SF), cranium=(CV, CF), jaw=(JV, JF), TV=TV, TT=TT, info=info)


def test_springs_rest_is_equilibrium():
    # a fixed tet mesh (the fTetWild fixtures differ from run to run)
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.01
    TV = g + rng.uniform(-0.002, 0.002, g.shape)
    TT = Delaunay(TV).simplices.astype(np.int64)
    S = rc.springs(TV, TT)
    fixed = np.zeros(len(TV), bool)
    fixed[:10] = True
    X, _ = rc.relax(S, TV, fixed, iters=5)
    assert np.abs(X - TV).max() < 1e-9


@pytest.mark.slow
@pytest.mark.parametrize("open_deg", [0.0, 5.0])
def test_remesh_quality_and_surface(head, open_deg):
    TV = _warp(head["TV"])
    TV[head["TT"][0, 0]] = TV[head["TT"][0, 1:]].mean(0) * 1.0   # degenerate one tet
    assert tetmesh.quality(TV, head["TT"])["n_below_5deg"] > 0
    SV, SF = head["skin"]
    SVw = _warp(SV)
    lab = head["info"].bface_label
    bf = head["info"].bface
    r = rc.remesh(TV, head["TT"], skin=(SVw, SF), cranium=(_warp(head["cranium"][0]), head["cranium"][1]),
                  jaw=(_warp(head["jaw"][0]), head["jaw"][1]),
                  cranium_nodes=np.unique(bf[lab == 2]), jaw_nodes=np.unique(bf[lab == 3]),
                  joint=(np.array([0.0, -0.03, 0.0]), np.array([0.0, 0.0, 1.0])), open_deg=open_deg,
                  open_mode="always",
                  cell_data={"tet": np.arange(len(head["TT"]))}, edge_length_m=0.02, num_opt_iter=10)
    q = r.report["quality"]
    assert q["n_inverted"] == 0 and q["min_dihedral_deg"]["min"] >= 5.0
    # skin nodes exactly on the (closed) skin; the skin within the envelope of the new boundary
    d, _, _ = geometry.closest_points(SVw, SF, r.TV[r.info.skin_nodes])
    # known defect: fTetWild's output varies between runs, and in some runs one
    # or two skin nodes end up to ~0.1 mm off the skin after closing; all others are exact
    assert (d < 1e-9).mean() >= 0.995 and d.max() < 2e-4, (int((d >= 1e-9).sum()), float(d.max()))
    BF, _, _ = tetmesh.boundary_faces(r.TT)
    d2, _, _ = geometry.closest_points(r.TV, BF, SVw)
    diag = float(np.linalg.norm(SVw.max(0) - SVw.min(0)))
    assert d2.max() < 3 * 2e-3 * diag
    assert abs(tetmesh.tet_volumes(r.TV, r.TT).sum() / tetmesh.tet_volumes(TV, head["TT"]).sum() - 1) < 0.03
    # carried cell data: the old tet (in the opened old mesh) containing each new centroid
    t = r.cell_data["tet"]
    assert t.shape == (len(r.TT),) and t.min() >= 0
    if open_deg:
        assert r.report["opened"] and r.report["open_max_displacement_m"] > 1e-3
    # no flesh tet has its centroid inside a bone (checked with a signed distance, not the
    # winding number the step uses)
    import igl

    C = r.TV[r.TT].mean(1)
    for BV, BF_ in ((_warp(head["cranium"][0]), head["cranium"][1]), (_warp(head["jaw"][0]), head["jaw"][1])):
        sd = igl.signed_distance(C, np.ascontiguousarray(BV), np.ascontiguousarray(BF_, np.int64))[0]
        assert (sd > 0).all(), int((sd <= 0).sum())
    assert r.report["tets_in_bone"] == 0


def test_in_bone_matches_the_sphere():
    """Analytic: a tet's centroid is inside a sphere bone iff it is closer to the centre
    than the radius (away from the faceted surface)."""
    from tests.remesh.shapes import tet_block

    TV, TT = tet_block(6, 0.06)
    BV, BF = sphere(0.018, 4, (0.003, -0.002, 0.001))
    C = TV[TT].mean(1)
    r = np.linalg.norm(C - np.array([0.003, -0.002, 0.001]), axis=1)
    got = rc.in_bone(TV, TT, [(BV, BF)])
    clear = np.abs(r - 0.018) > 5e-4
    assert got[clear].tolist() == (r[clear] < 0.018).tolist()
    assert got.sum() > 0 and (~got).sum() > 0
    assert not rc.in_bone(TV, TT, [(BV + 1.0, BF)]).any()


@pytest.mark.slow
def test_closed_mouth_stays_open():
    """The slit (1 mm gap) is thinner than the fTetWild envelope (1.5 mm): meshed as it is,
    it fuses; opened by 8 degrees first, the remeshed and re-closed flesh keeps it open."""
    M = slit_model(gap=1e-3)
    kw = dict(open_mode="always", skin=M["skin"], cranium=M["cranium"], jaw=M["jaw"], cranium_nodes=M["cranium_nodes"],
              jaw_nodes=M["jaw_nodes"], joint=M["joint"], edge_length_m=0.008, epsilon_rel=0.015,
              num_opt_iter=5)
    _, _, ins0 = rc.locate_bary(M["TV"], M["TT"], M["slit"])
    assert ins0.sum() == 0                                   # the input slit is open
    fused = rc.remesh(M["TV"], M["TT"], open_deg=0.0, **kw)
    opened = rc.remesh(M["TV"], M["TT"], open_deg=8.0, **kw)
    _, _, ins_f = rc.locate_bary(fused.TV, fused.TT, M["slit"])
    _, _, ins_o = rc.locate_bary(opened.TV, opened.TT, M["slit"])
    n = len(M["slit"])
    assert ins_f.sum() > n // 2            # meshing the closed mouth fuses most of it
    assert ins_o.sum() <= n // 4           # opened first: the gap survives (but near the
    assert ins_f.sum() > 2 * ins_o.sum()   # hinge, at the slit's end, where it opens least)
    # the gap itself, measured on the new closed mesh: the slit samples' distance to the
    # new flesh boundary (half the gap where the lips are apart)
    BF, _, _ = tetmesh.boundary_faces(opened.TT)
    d, _, _ = geometry.closest_points(opened.TV, BF, M["slit"][~ins_o])
    # (fTetWild's mesh varies from run to run even with one thread; one CI run measured
    # 0.463 mm, so the bound is 10 %)
    assert np.median(d) == pytest.approx(M["gap"] / 2, rel=0.1)
    q = opened.report["quality"]
    assert q["n_inverted"] == 0 and q["min_dihedral_deg"]["min"] >= 5.0


def test_fusion_risk_finds_closed_lips():
    M = slit_model(gap=1e-3)
    SV, SF = M["skin"]
    r = rc.fusion_risk(SV, SF, 2e-3)
    lips = (np.abs(SV[:, 1]) < 1e-3) & (SV[:, 0] > -1e-6)
    assert r.any() and r[~lips].sum() == 0 and r[lips].sum() > 0
    assert not rc.fusion_risk(SV, SF, 0.5e-3).any()
    assert not rc.fusion_risk(*ellipsoid(), 5e-3).any()


def test_peel_bad_keeps_manifold():
    from tests.remesh.shapes import tet_block
    TV, TT = tet_block(3, 0.03)
    bad = np.zeros(len(TT), bool)
    bad[:40] = True
    keep = rc.peel_bad(TV, TT, bad)
    assert (~keep).sum() > 0 and keep[40:].all()
    BF, _, _ = tetmesh.boundary_faces(TT[keep])
    E = np.sort(np.vstack([BF[:, [0, 1]], BF[:, [1, 2]], BF[:, [2, 0]]]), axis=1)
    _, cnt = np.unique(E, axis=0, return_counts=True)
    assert (cnt == 2).all()                    # every boundary edge in exactly two faces


@pytest.mark.slow
def test_remesh_step_through_store(tmp_path, head):
    """The cached step: NPZ layout of template_tets plus carried muscle data (fibres
    deformed by the morph), VTU that meshio reads, a cache hit on the second call."""
    import meshio

    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.remesh.task import remesh

    store = Store(tmp_path / "cache")
    TV0, TT = head["TV"], head["TT"]
    A = np.diag([1.1, 0.95, 1.0])
    TV = TV0 @ A.T
    nT = len(TT)
    fib = np.zeros((nT, 2, 3))
    fib[:, 0] = [1.0, 0.0, 0.0]
    mid = np.stack([np.zeros(nT, np.int64), -np.ones(nT, np.int64)], 1)
    refs = dict(
        tets_npz=store.put_arrays(TV=TV, TV_template=TV0, TT=TT, bface=head["info"].bface,
                                  bface_label=head["info"].bface_label),
        morphed_skin=store.put_mesh(head["skin"][0] @ A.T, head["skin"][1]),
        cranium=store.put_mesh(head["cranium"][0] @ A.T, head["cranium"][1]),
        jaw=store.put_mesh(head["jaw"][0] @ A.T, head["jaw"][1]),
        joint=store.put_json({"condyle_left": [0.0, -0.03, -0.05], "condyle_right": [0.0, -0.03, 0.05]}),
        embed=store.put_arrays(muscle_id=mid, weight=np.ones((nT, 2)), fibre=fib))
    with run_context(store, "t", mode="direct") as rc_:
        out = remesh(**refs, edge_length_mm=20.0, num_opt_iter=10)
        again = remesh(**refs, edge_length_mm=20.0, num_opt_iter=10)
    assert again == out and rc_.events[-1].status == "reused"
    R = store.load_arrays(out["tets_npz"])
    for k in ("TV", "TT", "bface", "bface_label", "skin_nodes", "skin_face", "skin_bary",
              "bone_nodes", "bone_id", "muscle_id", "weight", "fibre"):
        assert k in R, k
    assert (R["muscle_id"][:, 0] == 0).all()
    assert np.abs(R["fibre"][:, 0] - [1.0, 0.0, 0.0]).max() < 1e-12   # (1.1 x, ...) normalised
    rep = store.load_json(out["report"])
    assert rep["quality"]["n_inverted"] == 0 and not rep["opened"]    # an ellipsoid: no lips
    p = tmp_path / "t.vtu"
    p.write_bytes(store.get_bytes(out["tets"]))
    m = meshio.read(p)
    assert len(m.cells_dict["tetra"]) == len(R["TT"])


def _lid_kw(M):
    return dict(open_mode="auto", skin=M["skin"], cranium=M["cranium"], jaw=M["jaw"],
                cranium_nodes=M["cranium_nodes"], jaw_nodes=M["jaw_nodes"], joint=M["joint"],
                edge_length_m=0.008, epsilon_rel=0.015, num_opt_iter=5, open_deg=0.0)


def test_lid_push_moves_the_lids_apart():
    """The eyelid constraints on the slit: the upper lid (facing down) moves up, the lower
    one down, by ``delta`` in the middle of the region and less towards its ends."""
    M = slit_model(gap=1e-3)
    SV, SF = M["skin"]
    zmax = SV[:, 2].max()
    lift = rc.fusion_risk(SV, SF, 3e-3) & (np.abs(SV[:, 2]) < 0.5 * zmax)
    nodes, U, D = rc.lid_push(M["TV"], M["TT"], SV, SF, lift, 1.5e-3, taper=3.0,
                              exclude_nodes=M["cranium_nodes"])
    assert lift.sum() > 10 and len(nodes) >= lift.sum() and not np.isin(nodes, M["cranium_nodes"]).any()
    assert (D[~lift] == 0).all()
    up, lo = lift & (SV[:, 1] > 0), lift & (SV[:, 1] < 0)
    assert (D[up, 1] >= 0).all() and (D[lo, 1] <= 0).all()
    assert np.abs(D[lift]).max() == pytest.approx(1.5e-3, rel=1e-6)
    mid = lift & (np.abs(SV[:, 2]) < 1e-9) & (np.abs(SV[:, 0] - 0.016) < 1e-9)
    assert mid.sum() == 2 and np.allclose(np.abs(D[mid, 1]), 1.5e-3)
    # along the up axis, extended over a region: each lid moves as a whole, the upper
    # one up, the lower one down, zero on the region's border
    region = np.abs(SV[:, 2]) < 0.9 * zmax
    nodes, U, D = rc.lid_push(M["TV"], M["TT"], SV, SF, lift, 1.5e-3, region=region,
                              axis=(0.0, 2.0, 0.0), exclude_nodes=M["cranium_nodes"])
    N = rc.vertex_normals(SV, SF)
    ax = lift & (np.abs(N[:, 1]) > 0.3)
    assert np.allclose(D[ax & up], [0.0, 1.5e-3, 0.0]) and np.allclose(D[ax & lo], [0.0, -1.5e-3, 0.0])
    assert (D[~region] == 0).all() and np.abs(D[region & ~ax]).max() <= 1.5e-3 + 1e-12
    assert len(nodes) and np.abs(U).max() <= 1.5e-3 + 1e-12


def test_lid_push_fold_check_skips_slivers():
    """Analytic: a flat sheet (normal +y) of a 0.1 mm sliver ACB and a large triangle ABD.
    Pushing C down by 1 mm turns the sliver by 84 deg: with ``fold_min_altitude=0`` that
    counts as a fold and the push is halved until the sliver turns by less than 60 deg
    (tan 60 deg = 4 d / 0.4 mm: d = 1/8 mm); by default (altitude 0.1 mm < 0.3 x 1 mm) it
    does not count and C moves the full 1 mm. Pushing D (altitude 4 mm) down by 8 mm
    turns ABD by 63 deg, a fold either way: halved once, to 4 mm (45 deg)."""
    SV = np.array([[0.0, 0.0, 0.0], [4e-3, 0.0, 0.0], [2e-3, 0.0, 1e-4], [2e-3, 0.0, -4e-3]])
    SF = np.array([[0, 2, 1], [0, 1, 3]])
    TT = np.array([[0, 1, 2, 3]])
    assert (rc.vertex_normals(SV, SF)[:, 1] > 0.99).all()
    lift = np.array([False, False, True, False])
    _, _, D = rc.lid_push(SV, TT, SV, SF, lift, 1e-3, axis=(0.0, 1.0, 0.0))
    assert D[2] == pytest.approx([0.0, -1e-3, 0.0]) and (D[[0, 1, 3]] == 0).all()
    _, _, D = rc.lid_push(SV, TT, SV, SF, lift, 1e-3, axis=(0.0, 1.0, 0.0), fold_min_altitude=0.0)
    assert D[2] == pytest.approx([0.0, -1e-3 / 8, 0.0])
    lift = np.array([False, False, False, True])
    for fma in (0.0, 0.3):
        _, _, D = rc.lid_push(SV, TT, SV, SF, lift, 8e-3, axis=(0.0, 1.0, 0.0), fold_min_altitude=fma)
        assert D[3] == pytest.approx([0.0, -4e-3, 0.0])


@pytest.mark.slow
def test_closed_eyelids_stay_open():
    """An eyelid-like slit (1 mm gap, thinner than the 1.5 mm fTetWild envelope, no jaw
    opening): meshed as it is, it fuses; with the lids in the middle half of the slit
    lifted apart first (1.5 mm per side, the springs carrying it off towards the slit's
    closed ends, like an eye's corners), the remeshed and re-closed flesh keeps the gap
    open there (measured: the mid-plane samples stay half the gap from the new boundary).
    fTetWild's output varies from run to run even with one thread: over ~40 runs min
    dihedral 4.96-10.6 deg, so the quality bound here is 4 deg (the tests/remesh quality
    test and the model checks keep 5)."""
    M = slit_model(gap=1e-3)
    SV = M["skin"][0]
    zmax = SV[:, 2].max()
    fused = rc.remesh(M["TV"], M["TT"], **_lid_kw(M))
    lifted = rc.remesh(M["TV"], M["TT"], lid_region=np.abs(SV[:, 2]) < 0.5 * zmax,
                       lid_open_rel=1.0, lid_axis=(0.0, 1.0, 0.0), **_lid_kw(M))
    rep = lifted.report
    assert not fused.report["opened"] and rep["opened"] and rep["lid_lifted_vertices"] > 10
    assert rep["lid_risk_vertices_opened"] == 0 and rep["lid_open_m"] == pytest.approx(1.5e-3, rel=0.05)
    _, _, ins_f = rc.locate_bary(fused.TV, fused.TT, M["slit"])
    _, _, ins_l = rc.locate_bary(lifted.TV, lifted.TT, M["slit"])
    n = len(M["slit"])
    mid = np.abs(M["slit"][:, 2]) < 0.35 * zmax          # the lifted part of the slit
    assert ins_f.sum() > n // 2 and ins_f[mid].sum() > mid.sum() // 2   # fuses as it is
    assert ins_l[mid].sum() == 0 and ins_l.sum() <= n // 4             # lifted: open
    # the gap on the new closed mesh: the mid-plane samples are half the gap from it
    BF, _, _ = tetmesh.boundary_faces(lifted.TT)
    d, _, _ = geometry.closest_points(lifted.TV, BF, M["slit"][mid])
    assert d.min() > 0.25 * M["gap"] and np.median(d) == pytest.approx(M["gap"] / 2, rel=0.05)
    q = rep["quality"]
    assert q["n_inverted"] == 0 and q["min_dihedral_deg"]["min"] >= 4.0
    # the gap peel: the slit's probes (both faces of the lifted part) are all open at the
    # end (over 8 runs: 0-5 bridged after closing, 0 after the peel, every time)
    g = rep["gaps"]
    assert g["probes"] >= 10 and g["bridged"] == 0 and fused.report["gaps"] is None


def test_gap_tets_find_the_tet_that_bridges_a_slit():
    """Analytic: the slit model's own tets leave its 1 mm slit empty, so none of the gap
    probes (skin facing skin across the slit, both faces) is covered; one extra tet,
    based on the slit's floor around a probe's start and with its apex just above the
    facing ceiling, bridges that probe's gap and the reverse one and is the only tet
    :func:`gap_tets` flags."""
    M = slit_model(gap=1e-3)
    SV, SF = M["skin"]
    A, B = rc.gap_probes(SV, SF, np.ones(len(SV), bool))
    assert len(A) >= 10
    g = np.linalg.norm(B - A, axis=1)
    assert (g >= M["gap"] * (1 - 1e-9)).all() and (g < 1.1 * M["gap"]).all()   # across the slit
    cov, bri = rc.gap_state(M["TV"], M["TT"], A, B)
    assert not cov.any() and not bri.any()
    assert not rc.gap_tets(M["TV"], M["TT"], A, B).any()
    # a floor probe straight across (away from the slit's ends), nearest the middle
    straight = (np.abs(g - M["gap"]) < 1e-9) & (A[:, 1] < 0)
    k = int(np.argmin(np.where(straight, np.abs(A[:, 2]) + np.abs(A[:, 0] - A[straight, 0].mean()), np.inf)))
    a, b = A[k], B[k]
    ang = np.deg2rad([0.0, 120.0, 240.0])
    base = a + 2e-3 * np.stack([np.cos(ang), np.zeros(3), np.sin(ang)], 1)
    TV = np.vstack([M["TV"], base, b + (0.0, 0.5e-3, 0.0)])
    n = len(M["TV"])
    tet = np.array([n, n + 1, n + 2, n + 3])
    if tetmesh.tet_volumes(TV, tet[None])[0] < 0:
        tet = tet[[0, 2, 1, 3]]
    TT = np.vstack([M["TT"], tet])
    cov, bri = rc.gap_state(TV, TT, A, B)
    hit = np.flatnonzero(bri)
    assert len(hit) == 2 and cov[hit].all() and cov.sum() == 2
    assert {tuple(np.round(A[i], 9)) for i in hit} == {tuple(np.round(a, 9)), tuple(np.round(b, 9))}
    assert np.flatnonzero(rc.gap_tets(TV, TT, A, B)).tolist() == [len(TT) - 1]


def test_tets_containing_matches_brute_force():
    """Exact point-in-tet on the slit model's Kuhn tets against every (point, tet) pair
    by barycentric coordinates, including points in the slit (in no tet) and outside."""
    M = slit_model(gap=1e-3)
    TV, TT = M["TV"], M["TT"]
    rng = np.random.default_rng(0)
    lo, hi = TV.min(0) - 2e-3, TV.max(0) + 2e-3
    P = np.vstack([rng.uniform(lo, hi, size=(300, 3)), M["slit"]])
    ins, has = rc.tets_containing(TV, TT, P)
    A = TV[TT]
    D = np.stack([A[:, 1] - A[:, 0], A[:, 2] - A[:, 0], A[:, 3] - A[:, 0]], -1)
    lam = np.einsum("tij,ptj->pti", np.linalg.inv(D), P[:, None, :] - A[None, :, 0])
    b = np.concatenate([1 - lam.sum(-1, keepdims=True), lam], -1).min(-1) > 1e-9
    assert (ins == b.any(1)).all() and (has == b.any(0)).all()
    assert 0 < ins.sum() < len(P) and not ins[300:].any()     # the slit is empty


def test_split_pinched_nodes():
    """Two tets sharing only node 0 (a pinch): node 0 is split, the second tet gets the
    copy; two tets sharing a face, or an edge ring closed through faces, stay as they are."""
    TT = np.array([[0, 1, 2, 3], [0, 4, 5, 6]])
    T2, src = rc.split_pinched_nodes(TT)
    assert src.tolist() == [0] and T2.tolist() == [[0, 1, 2, 3], [7, 4, 5, 6]]
    T2, src = rc.split_pinched_nodes(np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))
    assert len(src) == 0
    # sharing only an edge (0, 1): both nodes pinched, each split once
    T2, src = rc.split_pinched_nodes(np.array([[0, 1, 2, 3], [0, 1, 4, 5]]))
    assert sorted(src.tolist()) == [0, 1] and T2[0].tolist() == [0, 1, 2, 3]
    assert set(T2[1].tolist()) == {6, 7, 4, 5}
    # only the nodes asked about
    T2, src = rc.split_pinched_nodes(TT, nodes=[1, 2])
    assert len(src) == 0 and (T2 == TT).all()
    # components join through faces only, the largest is 0: the pinched tet is its own
    T3 = np.array([[0, 5, 6, 7], [0, 1, 2, 3], [0, 1, 2, 4]])
    assert rc.tet_components(T3).tolist() == [1, 0, 0]
    T4, src = rc.split_pinched_nodes(T3)
    assert src.tolist() == [0] and rc.tet_components(T4).tolist() == [1, 0, 0]
    assert T4[1:].tolist() == [[0, 1, 2, 3], [0, 1, 2, 4]] and T4[0].tolist() == [8, 5, 6, 7]


def test_eyelid_region_around_the_eyes():
    from anatomorph.tasks.target.remesh.task import eyelid_region

    SV, _ = ellipsoid((0.1, 0.12, 0.08), 3)
    eye, _ = sphere(0.012, 2, (0.09, 0.03, 0.03))
    m = eyelid_region(SV, [eye], 0.008)
    d = np.linalg.norm(SV - (0.09, 0.03, 0.03), axis=1)
    assert m.any() and (d[m] < 0.02 + 1e-9).all() and not m[d > 0.0201].any()
    assert not eyelid_region(SV, [np.zeros((0, 3))], 0.008).any()


def test_mouth_region_is_the_slit_in_front_of_the_incisors():
    from anatomorph.tasks.target.remesh.task import mouth_region

    U = np.array([[0.08, -0.040, 0.0], [0.06, -0.038, 0.02]])     # upper incisors' front at x 80 mm
    L = np.array([[0.078, -0.050, 0.0], [0.06, -0.052, -0.02]])   # lower: y0 = -45 mm
    SV = np.array([[0.09, -0.045, 0.0],     # the lips' slit: in
                   [0.09, -0.045, 0.025],   # towards a corner: in
                   [0.09, -0.045, 0.035],   # beyond 30 mm from the midline: out
                   [0.09, -0.030, 0.0],     # 15 mm above: out (the nose)
                   [0.07, -0.045, 0.0]])    # behind the incisors: out (mouth bag)
    assert mouth_region(SV, (U, L)).tolist() == [True, True, False, False, False]
    assert not mouth_region(SV, (U[:0], L)).any()
    # the remesh step's default reaches 12 mm behind the incisors' front (the mouth
    # corners): the vertex 10 mm behind is in, the others as before
    from anatomorph.tasks.target.remesh.task import LIPS_BEHIND_MM

    assert mouth_region(SV, (U, L), behind_m=LIPS_BEHIND_MM * 1e-3).tolist() == [True, True, False, False, True]
    assert not mouth_region(SV[4:], (U, L), behind_m=9e-3).any()


def test_lips_contact_region_is_the_template_lips_between_the_corners():
    from anatomorph.tasks.target.remesh.task import lips_contact_region, template_landmark_positions

    # template landmarks: corners at (80, -46, +-25) mm, upper lip y -42, lower lip y -50
    V0 = np.array([[0.090, -0.046, 0.0],     # between the lips: in
                   [0.085, -0.053, 0.015],   # 3 mm under the lower lip, 10 mm from a corner: in
                   [0.085, -0.046, 0.023],   # 2 mm from a corner (the commissure): out
                   [0.090, -0.0545, 0.0],    # 4.5 mm under the lower lip: out
                   [0.090, -0.0375, 0.0],    # 4.5 mm above the upper lip: out
                   [0.070, -0.046, 0.0],     # 10 mm behind the corners: in
                   [0.066, -0.046, 0.0],     # 14 mm behind them (the mouth bag): out
                   [0.080, -0.046, 0.025],   # the corners and lips themselves (vertices)
                   [0.080, -0.046, -0.025],
                   [0.092, -0.042, 0.0],
                   [0.091, -0.050, 0.0]])
    js = {"mouth_corner_left": {"vid": 8, "position": [0, 0, 0]},
          "mouth_corner_right": {"vid": 7, "position": [0, 0, 0]},
          "upper_lip": {"vid": 9, "position": [0, 0, 0]},
          "lower_lip": {"vid": -1, "position": [0.091, -0.050, 0.0]}}   # not a vertex
    lm = template_landmark_positions(V0, js)
    assert np.allclose(lm["mouth_corner_left"], V0[8]) and np.allclose(lm["lower_lip"], V0[10])
    m = lips_contact_region(V0, lm)
    assert m.tolist() == [True, True, False, False, False, True, False, False, False, True, True]
