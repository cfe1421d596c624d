"""template_muscles: B-spline oracles, lattice/mesh helpers, then the real template muscles."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.template.muscles import bspline, core

TABLE = json.loads((Path(__file__).resolve().parents[2] / "templates" / "muscles.json").read_text())


def _affine_lattice(shape, A, b):
    nu, nv, nw = shape
    G = np.stack(np.meshgrid(*(np.linspace(0, 1, n) for n in shape), indexing="ij"), -1)
    return G @ A.T + b


# ------------------------------------------------------------------ B-spline oracles
def test_partition_of_unity_and_linear_precision():
    rng = np.random.default_rng(0)
    for n, p in ((4, 3), (7, 3), (5, 2), (2, 1), (9, 3)):
        k = bspline.clamped_knots(n, p)
        t = np.concatenate([[0, 1], rng.random(50)])
        N = bspline.basis(k, n, t)
        assert np.allclose(N.sum(1), 1, atol=1e-14) and (N >= -1e-15).all()
        # Greville abscissae reproduce t exactly (linear precision)
        g = np.array([k[i + 1:i + p + 1].mean() for i in range(n)]) if p else np.linspace(0, 1, n)
        assert np.allclose(N @ g, t, atol=1e-13)


def test_affine_lattice_reproduced_exactly():
    """A lattice built from Greville abscissae of an affine map evaluates to that map."""
    rng = np.random.default_rng(1)
    A, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    shape, deg = (7, 4, 2), (3, 2, 1)
    K = [bspline.clamped_knots(n, p) for n, p in zip(shape, deg)]
    gre = [np.array([k[i + 1:i + p + 1].mean() for i in range(n)]) for k, n, p in zip(K, shape, deg)]
    G = np.stack(np.meshgrid(*gre, indexing="ij"), -1)
    L = G @ A.T + b
    u, v, w = rng.random((3, 200))
    X = core.evaluate(L, K, u, v, w)
    assert np.abs(X - (np.stack([u, v, w], 1) @ A.T + b)).max() < 1e-12
    # and the derivative along u is A[:, 0]
    D = bspline.derivative(L, K, u, v, w, axis=0)
    assert np.allclose(D, A[:, 0], atol=1e-11)


def test_cubic_bezier_known_values():
    """4 control points, degree 3, clamped: a Bezier curve; B(1/2) = (P0 + 3P1 + 3P2 + P3)/8."""
    P = np.array([[0, 0, 0], [1, 2, 0], [3, 2, 0], [4, 0, 0]], float)
    k = bspline.clamped_knots(4, 3)
    N = bspline.basis(k, 4, [0.0, 0.5, 1.0, 0.25])
    X = N @ P
    assert np.allclose(X[0], P[0]) and np.allclose(X[2], P[3])
    assert np.allclose(X[1], (P[0] + 3 * P[1] + 3 * P[2] + P[3]) / 8)
    t = 0.25
    ref = (1 - t) ** 3 * P[0] + 3 * t * (1 - t) ** 2 * P[1] + 3 * t * t * (1 - t) * P[2] + t ** 3 * P[3]
    assert np.allclose(X[3], ref)
    # derivative at 0 is 3 (P1 - P0)
    assert np.allclose(bspline.basis_deriv(k, 4, [0.0]) @ P, 3 * (P[1] - P[0]))


def test_periodic_closed_and_smooth():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(8, 3))
    k = bspline.periodic_knots(8, 3)
    Pw = bspline.wrap(P, 3)
    N0, N1 = bspline.basis(k, 11, [0.0]), bspline.basis(k, 11, [1.0])
    assert np.allclose(N0 @ Pw, N1 @ Pw)
    D0, D1 = bspline.basis_deriv(k, 11, [0.0]), bspline.basis_deriv(k, 11, [1.0])
    assert np.allclose(D0 @ Pw, D1 @ Pw)


def test_bad_knots():
    with pytest.raises(MeshError):
        bspline.clamped_knots(3, 3)
    with pytest.raises(MeshError):
        core.evaluate(np.zeros((4, 4, 3)), [np.zeros(8)] * 3, 0, 0, 0)


def _straight_muscle(periodic=False):
    L = _affine_lattice((6, 4, 2), np.diag([0.05, 0.01, 0.003]), np.zeros(3))
    return core.Muscle("m", "midline", "linear", L, (3, 2, 1), periodic, "m")


def test_fibre_direction_straight_is_u():
    m = _straight_muscle()
    rng = np.random.default_rng(3)
    u, v, w = rng.random((3, 100))
    d = core.fibre_direction(m.open_lattice(), m.knots, u, v, w)
    assert np.allclose(d, [1, 0, 0], atol=1e-12)


def test_surface_mesh_closed_and_inside():
    import trimesh

    m = _straight_muscle()
    V, F = core.surface_mesh(m, (10, 5, 3))
    t = trimesh.Trimesh(V, F, process=False)
    t.merge_vertices()
    assert t.is_watertight and t.volume > 0
    assert np.isclose(t.volume, 0.05 * 0.01 * 0.003, rtol=1e-6)
    P = core.sample_points(m, 200)
    assert core.inside(m, P * 0.98 + 0.01 * np.array([0.05, 0.01, 0.003])).all()
    assert not core.inside(m, np.array([[0.2, 0, 0]])).any()
    # a periodic ring gives a closed tube
    th = 2 * np.pi * np.arange(8) / 8
    ring = np.zeros((8, 3, 2, 3))
    for j, r in enumerate((0.9, 1.0, 1.1)):
        for k, z in enumerate((-0.05, 0.05)):
            ring[:, j, k] = np.stack([r * np.cos(th), r * np.sin(th), np.full(8, z)], 1)
    mr = core.Muscle("r", "midline", "sphincter", ring, (3, 2, 1), True, "r")
    V, F = core.surface_mesh(mr, (24, 4, 2))
    t = trimesh.Trimesh(V, F, process=False)
    t.merge_vertices()
    assert t.is_watertight and t.volume > 0


def test_midline_symmetrize_exact():
    rng = np.random.default_rng(4)
    for axis in ("u", "v"):
        L = core._symmetrize_midline(rng.normal(size=(5, 5, 2, 3)), axis)
        M = (L[::-1] if axis == "u" else L[:, ::-1]) * [1, 1, -1]
        assert np.array_equal(M, L)


# ------------------------------------------------------------------ table
def test_table_names_and_count():
    names = []
    for d in TABLE["muscles"]:
        names += [d["name"] + "_left", d["name"] + "_right"] if d["paired"] else [d["name"]]
        for k in ("origin", "insertion", "shape", "length_mm", "width_mm", "thickness_mm",
                  "fibre", "source"):
            assert k in d, (d["name"], k)
        assert d["source"] in TABLE["sources"]
        for e in (d["origin"], d["insertion"]):
            if "bone_landmark" in e:
                assert e["bone_landmark"] in TABLE["bone_landmarks"]
    assert 38 <= len(names) <= 44 and len(set(names)) == len(names)
    must = ("frontalis", "corrugator_supercilii", "procerus", "orbicularis_oculi_orbital",
            "levator_palpebrae_superioris", "levator_labii_superioris",
            "levator_labii_superioris_alaeque_nasi", "zygomaticus_major", "zygomaticus_minor",
            "levator_anguli_oris", "risorius", "buccinator", "orbicularis_oris_upper",
            "orbicularis_oris_lower", "depressor_anguli_oris", "depressor_labii_inferioris",
            "mentalis", "nasalis", "platysma", "masseter", "temporalis")
    tn = {d["name"] for d in TABLE["muscles"]}
    assert set(must) <= tn


# ------------------------------------------------------------------ real template (coarse)
def _inputs(coarse_template):
    """Skin, landmarks and bones of the session's coarse template build."""
    st, outs = coarse_template
    from anatomorph.tasks.template.muscles.task import anatomical_points

    V, F, fields = st.load_mesh(outs["skin"])
    lms = st.load_json(outs["landmarks"])["landmarks"]
    CV, CF, _ = st.load_mesh(outs["cranium"])
    JV, JF, _ = st.load_mesh(outs["jaw"])
    pts = {k: v["position"] for k, v in lms.items()}
    pts.update(anatomical_points(V, fields["hm08_vid"]))
    return V, F, pts, (CV, CF), (JV, JF)


@pytest.fixture(scope="module")
def built(coarse_template):
    from anatomorph.tasks.template.muscles.task import build

    V, F, lms, cr, jw = _inputs(coarse_template)
    ms, bl, report = build(TABLE, V, F, cr, jw, lms, n_samples=1000, res=(16, 5, 3))
    return dict(V=V, F=F, cr=cr, jw=jw, ms=ms, bl=bl, report=report)


@pytest.mark.sources
@pytest.mark.slow
def test_real_count_and_mirror(built):
    ms = built["ms"]
    names = [m.name for m in ms]
    assert 38 <= len(ms) <= 44 and len(set(names)) == len(names)
    by = {m.name: m for m in ms}
    for m in ms:
        if m.side == "left":
            o = by[m.name[:-5] + "_right"]
            assert np.abs(o.lattice - m.lattice * [1, 1, -1]).max() <= 1e-12
            assert m.lattice[..., 2].mean() < 0  # built on the subject's left
    assert core.symmetry_error(ms) <= 1e-12
    for nm in ("procerus", "orbicularis_oris_upper", "orbicularis_oris_lower"):
        assert by[nm].side == "midline"


@pytest.mark.sources
@pytest.mark.slow
def test_real_inside_flesh(built):
    rep = built["report"]
    exc = {k: v["min_inside"] for k, v in rep["inside_exceptions"].items()}
    for m in built["ms"]:
        need = exc.get(m.table, 0.99)
        got = rep["inside_flesh"][m.name]
        assert got["samples"] >= need, f"{m.name}: {got['samples']:.3f} of samples in the flesh"
        assert got["surface"] >= need - 0.02, f"{m.name}: {got['surface']:.3f} of surface vertices"


@pytest.mark.sources
@pytest.mark.slow
def test_real_inside_head_volume(built):
    """Every muscle lies inside the head volume (the volume the outer skin encloses, the
    mouth bag and eye pockets included): >= 99 % of its samples; <= 1 % in the bone, or
    what the table's inside exception allows for an origin attached there (nasalis: 3.8 %
    on the coarse template's 4 mm bone grid). The eye pockets are inside the head but not
    flesh, which is why levator palpebrae has an in-flesh exception and not this one."""
    from anatomorph.tasks.template.bones.core import outer_faces

    V, F = built["V"], built["F"]
    o = outer_faces(V, F)
    rep = built["report"]
    exc = {k: v["min_inside"] for k, v in rep["inside_exceptions"].items()}
    low = {}
    for m in built["ms"]:
        head = (core._wn(V, F[o], core.sample_points(m, 1000, seed=0)) > 0.5).mean()
        # in the skin and in a bone: the report's two in-skin fractions (same samples)
        got = rep["inside_flesh"][m.name]
        bone = got["samples_in_skin"] - got["samples"]
        if head < 0.99 or bone > max(0.01, 1.0 - exc.get(m.table, 1.0)):
            low[m.name] = (round(float(head), 4), round(float(bone), 4))
    assert not low, low


@pytest.mark.sources
@pytest.mark.slow
def test_real_fibres_run_origin_to_insertion(built):
    by = {m.name: m for m in built["ms"]}
    m = by["zygomaticus_major_left"]
    d = core.fibre_direction(m.open_lattice(), m.knots, 0.5, 0.5, 0.5)
    assert d[1] < 0 and d[0] > 0  # down and forward, towards the mouth corner
    f = by["frontalis_left"]
    assert core.fibre_direction(f.open_lattice(), f.knots, 0.5, 0.5, 0.5)[1] < -0.5  # vertical
