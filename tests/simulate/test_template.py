"""The simulation on the real template at coarse settings (the session's coarse skin and
bones, muscles, 16 mm tets as in tests/template_tets): presets move the face the right
way, converge, invert nothing, and a symmetric activation gives a symmetric face."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sources]


#: the muscles of the smile and brow_raise presets (all 41 take ~2 CPU-minutes)
TEST_MUSCLES = ("zygomaticus_major", "orbicularis_oculi_orbital", "risorius", "frontalis")


def _muscles(store, outs):
    """The template_muscles artifact format for the TEST_MUSCLES entries of the table."""
    from anatomorph.tasks.template.muscles import core as mc
    from anatomorph.tasks.template.muscles.task import _landmarks, anatomical_points, load_table

    V, F, fields = store.load_mesh(outs["skin"])
    cr, jw = store.load_mesh(outs["cranium"])[:2], store.load_mesh(outs["jaw"])[:2]
    lms = {**_landmarks(store.load_json(outs["landmarks"])), **anatomical_points(V, fields.get("hm08_vid"))}
    tab = load_table()
    tab = dict(tab, muscles=[m for m in tab["muscles"] if m["name"] in TEST_MUSCLES])
    layer = mc.skin_layer(V, F, [cr, jw])
    bl = mc.locate_bone_landmarks(tab, lms, cr, jw)
    ms = mc.build_muscles(tab, V, F, cr, jw, lms, bl, layer=layer)
    return store.put_json({"frame": "canonical, metres", "muscles": [m.to_json() for m in ms]})


def coarse_model(store):
    """The coarse template of tests/_session.py (``coarse_template``: the same calls, so
    they are cache hits there) plus joint, the TEST_MUSCLES, 16 mm tets and embedding:
    the simulation refs (tests/rig builds its rig on them)."""
    from anatomorph.flows.simulate import embedding
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.skin.task import template_skin
    from anatomorph.tasks.template.tets.task import template_tets

    with run_context(store, "template-coarse", mode="direct"):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny)
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo}, grid_mm=4.0)
        outs = {"skin": bones["skin"], "landmarks": skin["landmarks"], "mirror": skin["mirror"],
                "cranium": bones["cranium"], "jaw": bones["jaw"], "joint": bones["joint"]}
        tets = template_tets(skin=outs["skin"], cranium=outs["cranium"], jaw=outs["jaw"],
                             edge_length_mm=16.0, epsilon_rel=4e-3, num_opt_iter=10)
        refs = dict(outs, tets_npz=tets["tets_npz"], muscles=_muscles(store, outs))
        refs.update(embedding(refs))
    return refs


def build_coarse(store):
    """:func:`coarse_model` and four presets simulated on it."""
    from anatomorph.flows.simulate import simulate_steps
    from anatomorph.tasks.steps import run_context

    refs = coarse_model(store)
    with run_context(store, "template-coarse", mode="direct"):
        res = {p: simulate_steps(refs, p) for p in ("neutral", "smile", "brow_raise", "jaw_open")}
    return refs, res


@pytest.fixture(scope="module")
def sim(coarse_template):
    store, outs = coarse_template
    refs, res = build_coarse(store)
    V, F, _ = store.load_mesh(outs["skin"])
    lms = store.load_json(outs["landmarks"])["landmarks"]
    out = {p: (store.load_mesh(r["skin"])[0], store.load_json(r["report"])) for p, r in res.items()}
    return store, refs, V, F, lms, out, res


def test_embedding_report(sim):
    store, refs, *_ = sim
    rep = store.load_json(refs["embed_report"])
    assert len(rep["names"]) == 2 * len(TEST_MUSCLES)
    assert rep["tets_with_muscle"] > 0 and rep["muscles_without_tets"] == []
    for nm, st in rep["muscles"].items():
        assert st["inside_frac"] > 0.9, nm
    assert rep["skin_binding"]["max_dist_m"] < 5e-3


def test_all_converge_without_inversion(sim):
    *_, out, _ = sim
    for p, (_, rep) in out.items():
        assert rep["converged"] and rep["rel_residual"] <= 1e-6, p
        assert rep["n_inverted"] == 0 and rep["min_J"] > 0, p


def test_preview_is_drawn_from_the_stored_skin_and_report(sim):
    """Each preset's ``preview`` is the ``simulate_preview`` step's picture of the stored
    skin over the rest skin (the ``simulate`` step itself draws nothing)."""
    from anatomorph.tasks.previews.simulate import preview_png, preview_title

    store, refs, V, F, _, out, res = sim
    assert set(res["smile"]) == {"skin", "tets", "report", "preview"}
    Vs, Fs, _ = store.load_mesh(res["smile"]["skin"])
    want = preview_png(Vs, Fs, V, title=preview_title(out["smile"][1]))
    assert store.get_bytes(res["smile"]["preview"]) == want


def test_neutral_is_rest(sim):
    _, _, V, _, _, out, _ = sim
    np.testing.assert_array_equal(out["neutral"][0], V)
    assert out["neutral"][1]["newton_iterations"] == 0


def test_smile_moves_both_mouth_corners_up_and_back(sim):
    _, _, V, _, lms, out, _ = sim
    Vs = out["smile"][0]
    for side in ("left", "right"):
        i = lms[f"mouth_corner_{side}"]["vid"]
        d = Vs[i] - V[i]
        assert d[1] > 1e-3 and d[0] < -5e-4, (side, d)  # up (+Y) and back (-X), metres


def test_brow_raise_moves_brows_up(sim):
    _, _, V, _, lms, out, _ = sim
    Vb = out["brow_raise"][0]
    for side in ("left", "right"):
        e = 0.5 * (np.asarray(lms[f"eye_inner_{side}"]["position"]) + np.asarray(lms[f"eye_outer_{side}"]["position"]))
        brow = ((V[:, 1] > e[1] + 0.012) & (V[:, 1] < e[1] + 0.025) & (np.abs(V[:, 2] - e[2]) < 0.015)
                & (V[:, 0] > e[0] - 0.01))
        assert brow.sum() > 5
        dy = (Vb - V)[brow, 1]
        assert np.median(dy) > 1e-3, (side, np.median(dy))


def test_jaw_open_moves_jaw_nodes_exactly_with_the_joint(sim):
    from anatomorph.tasks.joint import jaw_positions, jaw_pivot, slide_offset
    import meshio

    store, refs, *_ , res = sim
    A = store.load_arrays(refs["tets_npz"])
    J = store.load_json(refs["joint"])
    m = meshio.read(store.path(res["jaw_open"]["tets"]))
    # the jaw's Dirichlet nodes (bone nodes of tets touching both bones are left free)
    jaw = np.flatnonzero(m.point_data["dirichlet"] == 2)
    all_jaw = A["bone_nodes"][A["bone_id"] == 1]
    assert set(jaw) <= set(all_jaw) and len(jaw) > 0.5 * len(all_jaw)
    rep = store.load_json(res["jaw_open"]["report"])
    np.testing.assert_allclose(m.points[jaw], jaw_positions(A["TV"][jaw], J, rep["jaw_deg"]), atol=1e-12)
    # past the slide's start the condyles have glided forward and down
    shift = slide_offset(J, rep["jaw_deg"])
    assert rep["jaw_deg"] > J["slide"]["start_deg"] and shift[0] > 0 and shift[1] < 0
    # the chin goes down and back; the cranium stays
    cr = np.flatnonzero(m.point_data["dirichlet"] == 1)
    np.testing.assert_array_equal(m.points[cr], A["TV"][cr])
    d = m.points[jaw] - A["TV"][jaw]
    front = A["TV"][jaw, 0] > np.percentile(A["TV"][jaw, 0], 90)
    assert (d[front, 1] < 0).all()
    # measured angle about the axis through the slid pivot, node by node: exactly the
    # preset's 15 degrees
    p0 = jaw_pivot(J)
    ax = np.asarray(J["axis"]) / np.linalg.norm(J["axis"])
    a0, a1 = A["TV"][jaw] - p0, m.points[jaw] - (p0 + shift)
    a0 -= np.outer(a0 @ ax, ax)
    a1 -= np.outer(a1 @ ax, ax)
    ang = np.degrees(np.arctan2(np.cross(a0, a1) @ ax, np.einsum("ij,ij->i", a0, a1)))
    np.testing.assert_allclose(ang, -15.0, atol=1e-9)  # -15 about +Z: chin down


def test_symmetric_activation_gives_symmetric_face(sim):
    """Skin vertex i against the mirror image of its exact mirror partner (the skin is
    exactly symmetric, and so are the tets: template_tets meshes the Z >= 0 half and
    mirrors it; the embedding and the skin binding are mirrored too). The goal is
    1e-3 of the head size; what is left is the solver's round-off (measured ~1e-14 on
    the default 7 mm template, bench/simulate.py)."""
    store, refs, V, _, _, out, _ = sim
    mir = store.load_arrays(refs["mirror"])["mirror"]
    A = store.load_arrays(refs["tets_npz"])
    assert "tmirror" in A and np.array_equal(A["TV"][A["tmirror"]], A["TV"] * [1, 1, -1])
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    err0 = np.linalg.norm(V - V[mir] * [1, 1, -1], axis=1).max()
    assert err0 < 1e-9 * size
    for p in ("smile", "brow_raise", "jaw_open"):
        Vd = out[p][0]
        err = np.linalg.norm(Vd - Vd[mir] * [1, 1, -1], axis=1).max()
        assert err < 1e-3 * size, (p, err / size)
        assert err < 1e-6 * size, (p, err / size)  # in fact: round-off of the solver
