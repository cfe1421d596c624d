"""The cached ``curves`` step on the coarse template skin as a target (scaled and moved:
a target frame that is not canonical), and a user-edited curves artifact."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.featurecurves import core
from anatomorph.tasks.errors import InputError

pytestmark = [pytest.mark.sources, pytest.mark.slow]


@pytest.fixture(scope="module")
def run(coarse_template):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.target.curves.task import curves
    from anatomorph.tasks.template.curves.task import template_curves
    store, tpl = coarse_template
    V, F, _ = store.load_mesh(tpl["skin"])
    Lt = {k: np.asarray(v["position"]) for k, v in store.load_json(tpl["landmarks"])["landmarks"].items()}
    T = np.eye(4)
    T[:3, :3] *= 1000.0          # target in millimetres, shifted
    T[:3, 3] = [5.0, -20.0, 3.0]
    Ti = np.linalg.inv(T)
    Vt = V @ T[:3, :3].T + T[:3, 3]
    mesh = store.put_mesh(Vt, F)
    ori = store.put_json({"T_target_to_canonical": Ti.tolist(), "T_canonical_to_target": T.tolist()})
    lm = store.put_json({"canonical": {k: v.tolist() for k, v in Lt.items()},
                         "confidence": {k: 1.0 for k in Lt}})
    with run_context(store, "curves-test", mode="direct"):
        tc = template_curves(skin=tpl["skin"], landmarks=tpl["landmarks"], parts=tpl["parts"],
                             mirror=tpl["mirror"])
        out = curves(mesh=mesh, orientation=ori, landmarks=lm, template_curves=tc["curves"],
                     template_image=tc["image"], image_system=tc["image_system"])
    return store, tc, out, Vt, F, T, dict(mesh=mesh, orientation=ori, landmarks=lm,
                                          template_curves=tc["curves"], template_image=tc["image"],
                                          image_system=tc["image_system"])


def test_step_outputs(run):
    store, tc, out, Vt, F, T, _ = run
    C = store.load_json(out["curves"])["curves"]
    ref = store.load_json(tc["curves"])["curves"]
    assert set(C) == set(core.CURVE_NAMES)
    rep = store.load_json(out["report"])
    assert not rep["warnings"] and set(rep["curves"]) == set(C)
    for k, c in C.items():
        P = np.asarray(c["points"])
        assert np.abs(P - (np.asarray(ref[k]["canonical"]) * 1000.0 + T[:3, 3])).max() < 1e-6, k
        assert rep["curves"][k]["length"] > 1.0 and rep["curves"][k]["source"] == c["source"]
    tr = store.load_json(out["transfer"])
    assert set(tr) == {"moved_uv", "target_corr"} and tr["moved_uv"]


def test_preview_step_draws_from_the_artifacts(run):
    """curves_preview: both pictures from the curves step's artifacts (no curve computation
    in it); a picture of a head, not an empty canvas."""
    import io

    from PIL import Image

    from anatomorph.tasks.previews.curves import curves_preview
    from anatomorph.tasks.steps import run_context
    store, tc, out, Vt, F, T, inputs = run
    with run_context(store, "curves-test", mode="direct"):
        pv = curves_preview(mesh=inputs["mesh"], orientation=inputs["orientation"], landmarks=inputs["landmarks"],
                            curves=out["curves"], template_curves=tc["curves"], template_image=tc["image"],
                            transfer=out["transfer"])
    for key in ("preview", "preview_2d"):
        im = np.asarray(Image.open(io.BytesIO(store.get_bytes(pv[key]))).convert("L"), np.float64)
        assert im.shape[0] > 400 and im.shape[1] > 600, key
        assert im.std() > 10, key  # drawn, not blank


def test_edited_curves(run):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.target.curves.task import curves
    store, tc, out, Vt, F, T, inputs = run
    cj = store.load_json(out["curves"])
    # a user moves a point a little (off its face) and deletes a curve: accepted, re-snapped
    edit = {"curves": {k: dict(v) for k, v in cj["curves"].items() if k != "nose_right"}}
    P = np.asarray(edit["curves"]["nose_left"]["points"])
    P[3] += [0.0, 0.3, 0.0]
    edit["curves"]["nose_left"]["points"] = P.tolist()
    with run_context(store, "curves-test", mode="direct"):
        o2 = curves(edited=store.put_json(edit), **inputs)
    C2 = store.load_json(o2["curves"])["curves"]
    assert "nose_right" not in C2
    _, Cp = core.closest_points(Vt, F, np.asarray(C2["nose_left"]["points"]))
    assert np.abs(Cp - np.asarray(C2["nose_left"]["points"])).max() < 1e-6
    for bad, msg in ((("jaw_left", "face", 5, 10 ** 7), r"curve 'jaw_left' point 5: face id"),
                     (("jaw_left", "points", 2, [0.0, 0.0, 900.0]), r"curve 'jaw_left' point 2: .* from the mesh")):
        e = {"curves": {k: dict(v) for k, v in cj["curves"].items()}}
        name, key, i, val = bad
        lst = list(e["curves"][name][key])
        lst[i] = val
        e["curves"][name][key] = lst
        with run_context(store, "curves-test", mode="direct"):
            with pytest.raises(InputError, match=msg):
                curves(edited=store.put_json(e), **inputs)
    e = {"curves": {"my_curve": cj["curves"]["jaw_left"]}}
    with run_context(store, "curves-test", mode="direct"):
        with pytest.raises(InputError, match="curve 'my_curve': unknown"):
            curves(edited=store.put_json(e), **inputs)
