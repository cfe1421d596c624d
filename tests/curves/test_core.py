"""Feature curves (§7): analytic oracles on tiny shapes, validation errors, one HM08 head."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import make_icosphere
from anatomorph.tasks.featurecurves import core
from anatomorph.tasks.errors import MeshError


def _sphere(r=0.1, sub=4):
    return make_icosphere(sub, r)


def test_plane_section_sphere_is_circle():
    V, F = _sphere()
    R = np.linalg.norm(V, axis=1).mean()
    chains = core.plane_section(V, F, [0.0, 0.03, 0.0], [0.0, 1.0, 0.0])
    assert len(chains) == 1 and chains[0].closed
    P = chains[0].P
    assert np.allclose(P[:, 1], 0.03, atol=1e-12)
    rad = np.linalg.norm(P[:, [0, 2]], axis=1)
    # polyhedral sphere: the section radius is within the facet sag of the true circle
    assert np.abs(rad - np.sqrt(R ** 2 - 0.03 ** 2)).max() < 2e-3 * R * 10
    assert abs(chains[0].length - 2 * np.pi * np.sqrt(R ** 2 - 0.03 ** 2)) < 0.01 * chains[0].length
    # every segment lies in the face it names
    Q = 0.5 * (P[:-1] + P[1:])
    W = core.barycentric(V, F, chains[0].seg_face, Q)
    Pb = np.einsum("kj,kjd->kd", W, V[F[chains[0].seg_face]])
    assert np.abs(Pb - Q).max() < 1e-12


def test_section_vertex_on_plane_and_miss():
    V, F = _sphere(sub=2)
    assert core.plane_section(V, F, [0, 0, 0.5], [0, 0, 1.0]) == []
    ch = core.plane_section(V, F, [0, 0, 0], [0, 0, 1.0])  # vertices lie exactly on Z = 0
    assert len(ch) == 1 and ch[0].closed


def test_arc_length_resample_and_subchain():
    P = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 0], [0, 0, 0]], float)
    ch = core.Chain(P, np.arange(4), closed=True)
    assert ch.length == pytest.approx(6.0)
    Q, fc = core.resample(ch, 7)
    assert np.allclose(np.linalg.norm(np.diff(Q, axis=0), axis=1).sum(), 6.0)
    assert np.allclose(Q[1], [1, 0, 0]) and np.allclose(Q[3], [1, 2, 0]) and fc[2] == 1
    sub = core.sub_chain(ch, 5.5, 0.5, True)            # wraps round the start
    assert sub.length == pytest.approx(1.0)
    assert np.allclose(sub.P[0], [0, 0.5, 0]) and np.allclose(sub.P[-1], [0.5, 0, 0])
    back = core.sub_chain(ch, 0.5, 5.5, False)
    assert np.allclose(back.P[::-1], sub.P)
    assert core.locate(ch, [1.2, 1.0, 0]) == pytest.approx(2.0)
    # normalised arc length correspondence of two differently sampled polylines
    A = core.arc_resample_points(np.array([[0, 0], [1, 0], [3, 0]], float), 5)
    assert np.allclose(A[:, 0], [0, 0.75, 1.5, 2.25, 3.0])


def test_midline_split_on_ellipsoid_is_mirror_symmetric():
    V, F = _sphere(1.0, 3)
    V = V * [0.08, 0.12, 0.09]
    ch = core.nearest_chain(core.plane_section(V, F, [0, 0, 0], [1.0, 0, 0]), [0, 0.12, 0])
    left, right = core.split_midline(ch, np.array([0, 0.12, 0]), lambda p: p[1] - 0.02,
                                     lambda p: p[1] - 0.02)
    assert left is not None and right is not None
    assert np.all(left.P[:, 2] <= 1e-12) and np.all(right.P[:, 2] >= -1e-12)
    assert left.P[-1, 2] < -0.05 and right.P[-1, 2] > 0.05
    a, _ = core.resample(left, 20)
    b, _ = core.resample(right, 20)
    assert np.abs(a * [1, 1, -1] - b).max() < 0.003   # the icosphere is only nearly symmetric
    assert left.P[-1, 1] == pytest.approx(0.02) and right.P[-1, 1] == pytest.approx(0.02)
    assert left.P[0, 1] > 0.11 and abs(left.length - right.length) < 0.01 * left.length


def test_rays_hit_sphere():
    V, F = _sphere(0.1, 4)
    caster = core.RayCaster(V, F)
    rng = np.random.default_rng(0)
    uv = rng.uniform(-0.09, 0.09, (200, 2))
    face, P = core.cast_uv(caster, uv)
    # analytic: ray from (1,0,0) along d hits the sphere |x| = r when the discriminant >= 0
    d = core.ray_dirs(uv)
    C = np.array([1.0, 0, 0])
    b = d @ C
    hits = b ** 2 - (1 - 0.1 ** 2) >= 0
    inner = b ** 2 - (1 - 0.097 ** 2) > 0   # clearly inside the polyhedral silhouette
    assert (face[inner] >= 0).all() and (face[~hits] < 0).all()
    r = np.linalg.norm(P[face >= 0], axis=1)
    assert np.all(r <= 0.1 + 1e-9) and np.all(r > 0.098)
    assert np.all(P[face >= 0, 0] > 0)      # the first hit is the near side
    assert np.allclose(core.project(P[face >= 0]), uv[face >= 0], atol=1e-12)


def test_image_transfer_translation():
    """A rigid image translation of every correspondence curve moves the hard curve by
    the same translation (the harmonic field of constant data is that constant)."""
    from anatomorph.tasks.poisson import image2d
    t = np.linspace(0, 2 * np.pi, 41)
    ring = np.stack([0.05 * np.cos(t), 0.05 * np.sin(t)], 1)
    line = np.stack([np.linspace(-0.02, 0.02, 9), np.zeros(9)], 1)
    corr = {"ring": ring, "line": line}
    origin, h, shape = core.image_grid(corr.values(), spacing=0.002, margin=0.01)
    sysm = image2d.build_image_system([ring, line], origin=origin, spacing=h, shape=shape)
    V, F = _sphere(0.1, 4)
    caster = core.RayCaster(V, F)
    hard = {"eye": np.stack([np.linspace(-0.015, 0.015, 7), np.full(7, 0.01)], 1)}
    shift = np.array([0.004, -0.003])
    res, warn = core.transfer_hard_curves(sysm, corr, {k: v + shift for k, v in corr.items()}, hard, caster)
    assert not warn
    P, fc, frac, uv2 = res["eye"]
    assert frac == 1.0 and np.allclose(uv2, hard["eye"] + shift, atol=1e-9)
    assert np.allclose(np.linalg.norm(P, axis=1), 0.1, atol=2e-3)


def test_validate_curves_errors_and_reprojection():
    V, F = _sphere(0.1, 3)
    fi, C = core.closest_points(V, F, np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]]))
    good = {"curves": {"nose_left": {"points": C.tolist(), "face": fi.tolist(),
                                     "bary": core.barycentric(V, F, fi, C).tolist(), "source": "user"}}}
    out = core.validate_curves(V, F, good, core.CURVE_NAMES)
    assert out["curves"]["nose_left"]["face"] == fi.tolist()
    moved = {"curves": {"nose_left": {"points": (C * 1.001).tolist(), "face": fi.tolist(),
                                      "bary": good["curves"]["nose_left"]["bary"]}}}
    out = core.validate_curves(V, F, moved, core.CURVE_NAMES)
    assert len(out["curves"]["nose_left"]["face"]) == 3
    with pytest.raises(MeshError, match="curve 'bogus'.*unknown"):
        core.validate_curves(V, F, {"curves": {"bogus": good["curves"]["nose_left"]}}, core.CURVE_NAMES)
    bad = {"curves": {"nose_left": dict(good["curves"]["nose_left"], face=[0, 10 ** 6, 1])}}
    with pytest.raises(MeshError, match="curve 'nose_left' point 1: face id"):
        core.validate_curves(V, F, bad, core.CURVE_NAMES)
    far = {"curves": {"nose_left": {"points": [[0.1, 0, 0], [0.0, 0.1, 0], [0.5, 0, 0]]}}}
    with pytest.raises(MeshError, match="curve 'nose_left' point 2: .* from the mesh"):
        core.validate_curves(V, F, far, core.CURVE_NAMES)
    with pytest.raises(MeshError, match="at least 2 points"):
        core.validate_curves(V, F, {"curves": {"nose_left": {"points": [[0.1, 0, 0]]}}}, core.CURVE_NAMES)


@pytest.mark.sources
@pytest.mark.slow
def test_hm08_head_curves_follow_template(coarse_template):
    """A generated HM08 head (exact topology): its curves are found, and its eye and nose
    curves lie near the template curve points mapped through the shared HM08 vertices."""
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks.template.curves.task import template_curves

    from anatomorph.tasks.steps import run_context
    store, tpl = coarse_template
    with run_context(store, "template-coarse", mode="direct"):
        tc = template_curves(skin=tpl["skin"], landmarks=tpl["landmarks"], parts=tpl["parts"],
                             mirror=tpl["mirror"])
    from anatomorph.tasks.poisson.image2d import ImageSystem
    tcur = store.load_json(tc["curves"])["curves"]
    image = store.load_json(tc["image"])
    system = core.image_system_from_arrays(store.load_arrays(tc["image_system"]))
    data = load_head_data(acquire("anny", "cache/sources"))
    h = make_head(data, random_spec(7, remesh=False, pose="random", modifiers=data.modifiers))
    A, t = h.T_canonical_to_target[:3, :3], h.T_canonical_to_target[:3, 3]
    Vc = np.linalg.solve(A, (h.V - t).T).T
    L = {k: np.linalg.solve(A, p - t) for k, p in h.landmarks.items()}
    c = clean_mesh(Vc, h.F)
    curves, report, warn, _ = core.detect_curves(c.V, c.F, L, tcur, image, system)
    assert not warn, warn
    assert set(curves) == set(core.CURVE_NAMES)
    for k, cv in curves.items():
        P = np.asarray(cv["canonical"])
        _, Cp = core.closest_points(c.V, c.F, P)
        assert np.linalg.norm(Cp - P, axis=1).max() < 1e-6, k
    # the transferred eyelids stay near the eye corners' height band and between them
    for side in ("left", "right"):
        zi, zo = L[f"eye_inner_{side}"][2], L[f"eye_outer_{side}"][2]
        for lid in ("upper", "lower"):
            P = np.asarray(curves[f"eye_{lid}_{side}"]["canonical"])
            assert np.linalg.norm(P[0] - L[f"eye_inner_{side}"]) < 0.004
            assert np.linalg.norm(P[-1] - L[f"eye_outer_{side}"]) < 0.004
            assert np.all(np.abs(P[:, 1] - L[f"eye_inner_{side}"][1]) < 0.012)


def test_top_head_plane_follows_the_head_length():
    """The top-of-head plane sits a fixed fraction of the way from the back of the head to
    the eye corners: the same plane as the fixed offset on a template-long head, further
    back on a longer head, and never more than TOP_HEAD_MAX_SHIFT from the fixed offset (a
    face-only scan's filled back lies close behind the face)."""
    import numpy as np

    from anatomorph.tasks.featurecurves import core as cc

    L = {"eye_outer_left": np.array([0.07, 0.03, -0.045]), "eye_outer_right": np.array([0.07, 0.03, 0.045]),
         "eye_inner_left": np.array([0.08, 0.03, -0.015]), "eye_inner_right": np.array([0.08, 0.03, 0.015])}
    x_eye = 0.07 - cc.TOP_HEAD_BEHIND_EYES

    def head(back):
        y = np.linspace(-0.1, 0.12, 23)
        return np.c_[np.full(23, back), y, np.zeros(23)], np.c_[np.full(23, 0.1), y, np.zeros(23)]

    tpl_back = 0.07 - cc.TOP_HEAD_BEHIND_EYES / (1 - cc.TOP_HEAD_FRACTION)
    V = np.vstack(head(tpl_back))
    assert abs(cc._top_head_x(V, L) - x_eye) < 1e-9
    V = np.vstack(head(tpl_back - 0.02))           # 2 cm longer
    x = cc._top_head_x(V, L)
    assert abs(x - (x_eye - 0.02 * (1 - cc.TOP_HEAD_FRACTION))) < 1e-9 and x < x_eye
    V = np.vstack(head(0.0))                       # a face-only scan closed 7 cm behind the eyes
    assert abs(cc._top_head_x(V, L) - (x_eye + cc.TOP_HEAD_MAX_SHIFT)) < 1e-12


def test_lower_face_width_and_jaw_drop_on_a_cylinder():
    """A vertical cylinder of radius R: the lower-face width is 2 R; the jaw origin drops
    by JAW_WIDTH_DROP x (2 R - the template's width), clipped by the chin-mouth height;
    no reference width, no drop."""
    import trimesh
    ref = 0.0906616  # the default template's lower-face width (m)
    R = 0.5 * ref + 0.005  # 1 cm wider than the template's lower face
    m = trimesh.creation.cylinder(radius=R, height=0.3, sections=90)
    V = np.asarray(m.vertices, np.float64)[:, [0, 2, 1]]  # axis along Y
    F = np.asarray(m.faces, np.int64)
    chin = np.array([R, -0.08, 0.0])
    w = core.lower_face_width(V, F, chin, -0.04)
    assert w == pytest.approx(2 * R, rel=0.01)
    d = core._jaw_width_drop(V, F, chin, -0.04, ref)
    assert d == pytest.approx(core.JAW_WIDTH_DROP * (w - ref), abs=1e-9)
    assert 0.006 < d < 0.009
    # clipped at half the mouth corners' height above the chin (here 5 mm)
    assert core._jaw_width_drop(V, F, chin, -0.07, ref) == pytest.approx(0.005)
    assert core._jaw_width_drop(V, F, chin, -0.04, None) == 0.0
    # a plane missing the mesh: no drop
    assert core.lower_face_width(V, F, np.array([R, 1.0, 0.0]), 1.2) is None
    assert core._jaw_width_drop(V, F, np.array([R, 1.0, 0.0]), 1.2, ref) == 0.0
