"""Template curves on the coarse template: every curve, on the outer skin, ordered as
defined, left/right mirror images."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.featurecurves import core

pytestmark = [pytest.mark.sources, pytest.mark.slow]


@pytest.fixture(scope="module")
def tpl_curves(coarse_template):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.template.curves.task import template_curves
    store, tpl = coarse_template
    with run_context(store, "template-coarse", mode="direct"):
        out = template_curves(skin=tpl["skin"], landmarks=tpl["landmarks"], parts=tpl["parts"],
                              mirror=tpl["mirror"])
    V, F, _ = store.load_mesh(tpl["skin"])
    L = {k: np.asarray(v["position"]) for k, v in store.load_json(tpl["landmarks"])["landmarks"].items()}
    return store, out, V, F, L


def test_all_curves_on_outer_skin(tpl_curves):
    store, out, V, F, L = tpl_curves
    C = store.load_json(out["curves"])["curves"]
    assert set(C) == set(core.CURVE_NAMES)
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    # outer skin: visible from outside -- every point is within the convex-ish outer shell,
    # i.e. not in the mouth bag (behind the lips) nor the eye pockets (behind the lids)
    for k, c in C.items():
        P = np.asarray(c["canonical"])
        assert len(P) >= 2
        _, Cp = core.closest_points(V, F, P)
        assert np.linalg.norm(Cp - P, axis=1).max() < 1e-6, k
        Pb = np.einsum("kj,kjd->kd", np.asarray(c["bary"]), V[F[np.asarray(c["face"])]])
        assert np.linalg.norm(Pb - P, axis=1).max() < 1e-6 * size, k
        if k.startswith(("mouth_", "eye_", "nose_")):
            # seen from the camera at (1, 0, 0): nothing of the skin in front of the point
            caster = core.RayCaster(V, F)
            fc, hit = core.cast_uv(caster, core.project(P))
            gap = np.linalg.norm(hit - P, axis=1)
            # the mouth curves end where the lip turns into the slit at the corner
            assert gap[:-1].max() < 1e-3 and gap[-1] < 3e-3, k


def test_ordered_as_defined(tpl_curves):
    store, out, V, F, L = tpl_curves
    C = {k: np.asarray(v["canonical"]) for k, v in store.load_json(out["curves"])["curves"].items()}
    ends = {"profile_forehead": ("head_top", "nose_bridge"), "profile_nose": ("nose_bridge", "nose_tip"),
            "profile_columella": ("nose_tip", "subnasale"), "profile_upper_lip": ("subnasale", "upper_lip"),
            "profile_lower_lip": ("lower_lip", "chin"), "profile_neck": ("chin", "neck_start")}
    for k, (a, b) in ends.items():
        assert np.linalg.norm(C[k][0] - L[a]) < 2e-3 and np.linalg.norm(C[k][-1] - L[b]) < 2e-3, k
    for side, sgn in (("left", -1), ("right", 1)):
        for base in ("top_head", "jaw", "mouth_upper", "mouth_lower", "nose"):
            P = C[f"{base}_{side}"]
            assert abs(P[0, 2]) < 1e-9 and sgn * P[-1, 2] > 0.01, (base, side)   # midline outward
        for lid in ("upper", "lower"):
            P = C[f"eye_{lid}_{side}"]
            assert np.allclose(P[0], L[f"eye_inner_{side}"]) and np.allclose(P[-1], L[f"eye_outer_{side}"])
            mid = P[len(P) // 2, 1]
            assert (mid > P[0, 1]) if lid == "upper" else (mid < P[0, 1])


def test_left_right_mirror(tpl_curves):
    store, out, V, F, L = tpl_curves
    C = {k: np.asarray(v["canonical"]) for k, v in store.load_json(out["curves"])["curves"].items()}
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    for k in C:
        if k.endswith("_left"):
            r = C[k.replace("_left", "_right")]
            assert C[k].shape == r.shape
            assert np.abs(C[k] * [1, 1, -1] - r).max() < 1e-6 * size, k


def test_image_system_and_identity_transfer(tpl_curves):
    """The template transferred onto itself gives back its own curves."""
    from anatomorph.tasks.poisson.image2d import ImageSystem
    store, out, V, F, L = tpl_curves
    C = store.load_json(out["curves"])["curves"]
    image = store.load_json(out["image"])
    system = core.image_system_from_arrays(store.load_arrays(out["image_system"]))
    got, rep, warn, _ = core.detect_curves(V, F, L, C, image, system)
    assert not warn
    for k in core.CURVE_NAMES:
        assert np.abs(np.asarray(got[k]["canonical"]) - np.asarray(C[k]["canonical"])).max() < 1e-6, k
