"""Volume morph (§8 end) on a small synthetic head: an ellipsoid skin with a dent (a
cavity outside the skin's volume, like an eye pocket) and a smaller inner "bone"."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as sla
import trimesh
from scipy.spatial import Delaunay

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.poisson import grid3d
from anatomorph.tasks.template.muscles import bspline
from anatomorph.tasks.target.volume_morph import core

AX = np.array([0.10, 0.12, 0.09])
A3 = np.array([[0.03, -0.02, 0.05], [0.10, 0.01, -0.03], [0.02, 0.04, 0.07]])
B3 = np.array([0.004, -0.02, 0.03])
H = 0.02


def ellipsoid(sub, axes):
    m = trimesh.creation.icosphere(subdivisions=sub)
    return np.asarray(m.vertices) * axes, np.asarray(m.faces, np.int64)


def dented_skin():
    """Ellipsoid pushed in by 25 mm around +X: a pocket outside the skin's volume."""
    V, F = ellipsoid(3, AX)
    d = np.linalg.norm(V / AX - [1, 0, 0], axis=1)
    V = V - (0.025 * np.exp(-(d / 0.45) ** 2))[:, None] * [1, 0, 0]
    return V, F


@pytest.fixture(scope="module")
def setup():
    V, F = dented_skin()
    BV, BF = ellipsoid(2, 0.45 * AX)
    rng = np.random.default_rng(0)
    Q = (rng.random((1500, 3)) * 2 - 1) * AX
    P = np.vstack([Q[core.side_of(V, F, Q) & ~core.side_of(BV, BF, Q)], V * 0.97, BV * 1.05])
    tet = Delaunay(P)
    TT = tet.simplices.astype(np.int64)
    c = P[TT].mean(1)
    TT = TT[core.side_of(V, F, c) & ~core.side_of(BV, BF, c)]
    a, b, cc, d = (P[TT[:, i]] for i in range(4))
    neg = np.einsum("ij,ij->i", b - a, np.cross(cc - a, d - a)) < 0
    TT[neg] = TT[neg][:, [1, 0, 2, 3]]
    S = core.build_system(V, F, spacing=H, exterior_cells=3)
    # skin binding of the near-skin nodes (as template_tets gives it): nearest triangle
    sn = np.arange(len(P) - len(BV) - len(V), len(P) - len(BV))
    m = trimesh.Trimesh(V, F, process=False)
    cp, _, tri = trimesh.proximity.closest_point(m, P[sn])
    bary = trimesh.triangles.points_to_barycentric(m.triangles[tri], cp)
    # an "eye" in the pocket (outside the skin's volume) and a jaw-like small bone
    eye = ellipsoid(1, np.full(3, 0.012))[0] + [0.095, 0.0, 0.0]
    JV, JF = ellipsoid(1, [0.02, 0.015, 0.02])
    JV = JV + [0.02, -0.05, 0.0]
    return dict(V=V, F=F, BV=BV, BF=BF, TV=P, TT=TT, S=S, eye=eye, JV=JV, JF=JF,
                binding=(sn, tri, bary))


def muscles():
    """One clamped and one periodic (sphincter-like) solid inside the flesh."""
    u, v, w = np.meshgrid(np.linspace(0, 1, 6), np.linspace(0, 1, 4), np.linspace(0, 1, 2),
                          indexing="ij")
    L1 = np.stack([0.02 + 0.04 * u, -0.01 + 0.02 * v + 0.005 * u ** 2, 0.06 + 0.006 * w], -1)
    deg1 = (3, 2, 1)
    kn1 = [bspline.clamped_knots(n, p) for n, p in zip(L1.shape[:3], deg1)]
    t = np.arange(8) / 8 * 2 * np.pi
    r = 0.025 + 0.004 * np.linspace(0, 1, 3)[None, :, None] + 0 * t[:, None, None]
    z = np.linspace(-0.004, 0.004, 2)[None, None, :] + 0 * r
    r = r + 0 * z
    L2 = np.stack([0.01 + 0 * r + z * 0.3, -0.02 + r * np.sin(t)[:, None, None],
                   r * np.cos(t)[:, None, None] + z], -1)
    deg2 = (3, 2, 1)
    kn2 = [bspline.periodic_knots(8, 3), bspline.clamped_knots(3, 2), bspline.clamped_knots(2, 1)]
    return [(L1, deg1, False, kn1), (L2, deg2, True, kn2)]


def run(setup, Vn, snap_skin=False):
    s = setup
    return core.morph(s["S"], s["V"], s["F"], Vn, TV=s["TV"], TT=s["TT"],
                      cranium=(s["BV"], s["BF"]), jaw=(s["JV"], s["JF"]),
                      parts={"eye": s["eye"]}, points={"cond": np.array([0.0, -0.04, 0.05])},
                      muscles=muscles(), skin_binding=s["binding"], snap_skin=snap_skin)


def test_synthetic_setup_has_cavity_points(setup):
    s = setup
    assert not core.side_of(s["V"], s["F"], s["eye"]).any()      # the eye is outside the skin
    assert s["S"].n_exterior > 0 and s["S"].n_dropped == 0


@pytest.mark.parametrize("kind,snap", [("constant", False), ("linear", False), ("linear", True)])
def test_affine_skin_displacement_moves_everything_exactly(setup, kind, snap):
    s = setup
    A = np.zeros((3, 3)) if kind == "constant" else A3
    f = lambda X: X @ A.T + B3  # noqa: E731
    r = run(setup, s["V"] + f(s["V"]), snap_skin=snap)
    scale = np.abs(f(s["V"])).max()
    for name, P0, P1 in (("tets", s["TV"], r.TV), ("cranium", s["BV"], r.cranium),
                         ("jaw", s["JV"], r.jaw), ("eye", s["eye"], r.parts["eye"]),
                         ("cond", np.array([[0.0, -0.04, 0.05]]), r.points["cond"])):
        err = np.abs(P1 - (P0 + f(P0))).max() / scale
        assert err < 1e-9, (name, err)
    for (L0, *_), L1 in zip(muscles(), r.muscles):
        assert np.abs(L1 - (L0 + f(L0))).max() / scale < 1e-9
    assert r.report["points_outside_band"]["eye"] == 0
    assert r.report["tets_after"]["n_inverted"] == 0
    # the skin-bound nodes' offset from the morphed skin is their template offset, moved
    # by the affine map (the nodes sit 3 % inside the skin): finite, and reported
    assert r.report["skin_nodes_off_morphed_skin_m"]["max"] < 0.01


def test_bspline_refit_without_deformation(setup):
    for L, deg, per, kn in muscles():
        L1, rms = core.morph_lattice(L, deg, per, kn, lambda P: P)
        assert np.abs(L1 - L).max() < 1e-6 * np.abs(L).max()
        assert rms < 1e-9


def test_smooth_bump_is_continuous_and_bounded(setup):
    s = setup
    bump = 0.01 * np.exp(-np.sum(((s["V"] - [0, 0.12, 0]) / 0.06) ** 2, 1))[:, None] * [0, 1, 0]
    r = run(setup, s["V"] + bump)
    D = r.TV - s["TV"]
    # maximum principle (up to the linear extrapolation in the cells cut by the skin)
    tol = 0.01 * bump[:, 1].max()
    assert D[:, 1].max() <= bump[:, 1].max() + tol and D[:, 1].min() >= -tol
    assert np.abs(D[:, [0, 2]]).max() < tol
    assert np.isfinite(r.cranium).all() and np.isfinite(r.parts["eye"]).all()


def test_cached_solve_matches_direct(setup):
    s = setup
    U = np.random.default_rng(1).normal(size=(len(s["V"]), 3)) * 1e-3
    from anatomorph.tasks.store import decode_npz, encode_npz
    # restored through the store's NPZ encoding: no refactorization
    S2 = grid3d.GridSystem.from_arrays(decode_npz(encode_npz(s["S"].to_arrays())))
    assert S2.solver._lu is None
    f1 = grid3d.solve(S2, U)
    S = s["S"]
    rhs = S.R @ U + S.Br @ (S.ring_X @ (S.fit @ U))
    direct = sla.spsolve(S.solver.A.tocsc(), rhs)
    assert np.abs(f1[: S.n_inside] - direct).max() < 1e-10 * np.abs(direct).max()
    assert np.abs(grid3d.solve(S, U) - f1).max() < 1e-12


def test_bad_morphed_skin_raises(setup):
    s = setup
    with pytest.raises(MeshError):
        run(setup, s["V"][:-1])
