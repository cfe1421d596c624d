"""The fit of the whole chain up to the surface morph on a generated HM08 head, against
the head's ground truth: ``anatomorph run --until surface_morph`` (coarse template) on
the session's test head (tests/flows/conftest.py: centimetres, turned 30 degrees, offset),
measured with the head's own geometry and HM08 vertex ids, not with the step's report.

Every figure is also measured for "no morph": the template skin put onto the head by the
head's exact similarity (the best a rigid placement can do). Each bound is the morph's
measured figure times a margin, and far below the no-morph figure, so a morph that stops
fitting, or an upstream step (frame, landmarks, curves) that goes astray, fails.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

#: the template landmarks at fixed template vertices, on the face
FACE = ("nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip", "chin", "eye_inner_left",
        "eye_inner_right", "eye_outer_left", "eye_outer_right", "mouth_corner_left", "mouth_corner_right",
        "alar_left", "alar_right")


@pytest.fixture(scope="module")
def fit(tmp_path_factory, hm08_head, head_ply, prefect_server):
    """(morphed skin in the target frame, template skin fields, outer mask, ear-box mask,
    template landmark vertex ids, template faces, published folder)."""
    from anatomorph.flows import api
    from anatomorph.flows.build_template import profile_params, template_params, template_steps
    from anatomorph.tasks.steps import resolving
    from anatomorph.tasks.store import Store, decode_ply

    res = api.build_model(head_ply, tmp_path_factory.mktemp("fit"), template="coarse", until="surface_morph")
    store = Store()
    with resolving(store, "surface-fit-test"):  # the template the run used (cache hits only)
        T = template_steps(template_params(profile_params("coarse", {})), surface_only=True)
    V, F, fields = store.load_mesh(T["skin"])
    outer = store.load_arrays(T["surface_system"])["outer"].astype(bool)
    lvid = {k: int(v["vid"]) for k, v in store.load_json(T["landmarks"])["landmarks"].items()}
    Vs, Fs, fl = decode_ply((res.folder / "surface.ply").read_bytes())
    assert np.array_equal(Fs, F) and len(Vs) == len(V)
    return dict(V=V, F=F, hm08_vid=fields["hm08_vid"], outer=outer, box=fl["in_ear_box"].astype(bool),
                lvid=lvid, morph=Vs, report=res.report["surface_morph"], folder=res.folder)


def _placed(fit, head):
    """The template skin placed by the head's exact similarity (no morph)."""
    T = head.T_canonical_to_target
    return fit["V"] @ T[:3, :3].T + T[:3, 3]


def _mm(head) -> float:
    """Millimetres per target unit."""
    return {"m": 1000.0, "cm": 10.0, "mm": 1.0}[head.spec.unit]


@pytest.mark.slow
@pytest.mark.sources
def test_morphed_skin_lies_on_the_head(fit, hm08_head):
    """Skin -> head: every outer template vertex outside the ear boxes (which are not
    snapped), distance to the generated head's surface. Measured: morph mean 0.103 mm,
    95th percentile 0.55 mm; no morph 5.29 / 15.3 mm. Bounds 0.3 / 1.5 mm (about 3x)."""
    from anatomorph.tasks.geometry import closest_points

    h, m = hm08_head, fit["outer"] & ~fit["box"]
    assert m.sum() > 0.5 * fit["outer"].sum()
    for X, lim in ((fit["morph"], (0.3, 1.5)), (_placed(fit, h), None)):
        d = closest_points(h.V, h.F, X[m])[0] * _mm(h)
        got = (d.mean(), np.percentile(d, 95))
        if lim:
            assert got[0] < lim[0] and got[1] < lim[1], got
        else:  # the bounds are not met without the morph
            assert got[0] > 10 * 0.3 and got[1] > 5 * 1.5, got
    assert fit["report"]["inverted_triangles"]["final"] == 0


@pytest.mark.slow
@pytest.mark.sources
def test_morphed_skin_covers_the_face(fit, hm08_head):
    """Head -> skin over the visible face: the head's skin vertices within 30 mm of a
    ground-truth face landmark and at most 2 mm inside the scan's shrink-wrap (not the
    insides of the mouth bag and eye pockets the HM08 mesh keeps), distance to the
    morphed outer skin. Measured: morph mean 0.33 mm, 95th percentile 1.63 mm; no morph
    3.98 / 8.70 mm. Bounds 1.0 / 4.0 mm (about 3x and 2.5x)."""
    from anatomorph.tasks.geometry import closest_points
    from anatomorph.tasks.store import decode_npz
    from anatomorph.tasks.levelset import LevelSet, sample_phi

    h, F, outer = hm08_head, fit["F"], fit["outer"]
    P = h.V[: h.n_skin]
    L = np.array([h.landmarks[k] for k in FACE])
    la = decode_npz((fit["folder"] / "levelset.npz").read_bytes())  # target frame and units
    ls = LevelSet(origin=np.asarray(la["origin"], np.float64),
                  spacing=float(np.asarray(la["spacing"]).reshape(-1)[0]), phi=np.asarray(la["phi"]))
    face = (cKDTree(L).query(P)[0] * _mm(h) <= 30.0) & (sample_phi(ls, P) * _mm(h) > -2.0)
    assert face.sum() > 1000
    Fo = F[outer[F].all(1)]
    d = closest_points(fit["morph"], Fo, P[face])[0] * _mm(h)
    assert d.mean() < 1.0 and np.percentile(d, 95) < 4.0, (d.mean(), np.percentile(d, 95))
    d0 = closest_points(_placed(fit, h), Fo, P[face])[0] * _mm(h)
    assert d0.mean() > 3 * 1.0 and np.percentile(d0, 95) > 2 * 4.0


@pytest.mark.slow
@pytest.mark.sources
def test_morphed_skin_corresponds_to_the_head(fit, hm08_head):
    """Correspondence, not just distance: a template vertex that is an HM08 vertex against
    the generated head's vertex with that HM08 id (outer skin outside the ear boxes), and
    the template's fixed face landmarks against the head's ground truth. Measured: vertex
    median 2.35 mm, 95th percentile 10.0 mm (no morph 10.8 / 17.6); landmark median 1.11
    mm, worst 2.48 mm (no morph 12.6 / 19.5). Bounds: vertex median 3.5 mm and 95th
    percentile 13 mm (1.5x and 1.3x: the template's HM08 vertices slide along the surface
    by design, between the curves), landmarks median 2 mm and worst 5 mm (about 2x)."""
    h = hm08_head
    hm = fit["hm08_vid"]
    of_id = np.full(max(hm.max(), h.hm08_vid.max()) + 1, -1)
    of_id[h.hm08_vid[: h.n_skin]] = np.arange(h.n_skin)
    sel = np.flatnonzero((hm >= 0) & fit["outer"] & ~fit["box"])
    hv = of_id[hm[sel]]
    sel, hv = sel[hv >= 0], hv[hv >= 0]
    assert len(sel) > 2000
    ve = np.linalg.norm(fit["morph"][sel] - h.V[hv], axis=1) * _mm(h)
    assert np.median(ve) < 3.5 and np.percentile(ve, 95) < 13.0, (np.median(ve), np.percentile(ve, 95))
    names = [k for k in FACE if fit["lvid"].get(k, -1) >= 0]
    assert len(names) == len(FACE)
    le = {k: float(np.linalg.norm(fit["morph"][fit["lvid"][k]] - h.landmarks[k]) * _mm(h)) for k in names}
    assert np.median(list(le.values())) < 2.0 and max(le.values()) < 5.0, le
    placed = _placed(fit, h)
    ve0 = np.linalg.norm(placed[sel] - h.V[hv], axis=1) * _mm(h)
    le0 = [np.linalg.norm(placed[fit["lvid"][k]] - h.landmarks[k]) * _mm(h) for k in names]
    assert np.median(ve0) > 2 * 3.5 and np.median(le0) > 4 * 2.0
