"""The cached steps on the small synthetic head (no template sources needed): artifact
formats, affine exactness through the store, a cache hit on the second run."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import run_context
from anatomorph.tasks.store import Store
from anatomorph.tasks.template.muscles import core as mcore
from anatomorph.tasks.target.volume_morph.task import volume_morph
from anatomorph.tasks.template.grid_system.task import template_grid_system

from tests.volume_morph.test_core import A3, B3, muscles, setup  # noqa: F401 (fixture)


def test_steps_on_synthetic_head(tmp_path, setup):  # noqa: F811
    s = setup
    store = Store(tmp_path / "cache")
    f = lambda X: X @ A3.T + B3  # noqa: E731
    ms = []
    for i, (L, deg, per, _kn) in enumerate(muscles()):
        m = mcore.Muscle(name=f"m{i}", side="midline", shape="sphincter" if per else "sheet",
                         lattice=L, degree=deg, periodic_u=per, table=f"m{i}")
        ms.append(m.to_json())
    sn, sf, sb = s["binding"]
    refs = dict(
        skin=store.put_mesh(s["V"], s["F"]),
        tets_npz=store.put_arrays(TV=s["TV"], TT=s["TT"], skin_nodes=sn, skin_face=sf, skin_bary=sb),
        cranium=store.put_mesh(s["BV"], s["BF"]), jaw=store.put_mesh(s["JV"], s["JF"]),
        joint=store.put_json({"condyle_left": [0.0, -0.04, -0.05], "condyle_right": [0.0, -0.04, 0.05],
                              "axis": [0, 0, 1], "range_deg": [0, 30]}),
        parts=store.put_arrays(eye_l_V=s["eye"], eye_l_F=np.zeros((1, 3), np.int64)),
        muscles=store.put_json({"frame": "canonical, metres", "muscles": ms}),
        morphed_skin=store.put_mesh(s["V"] + f(s["V"]), s["F"]))
    with run_context(store, "t", mode="direct") as rc:
        sysref = template_grid_system(skin=refs["skin"], spacing_mm=20.0, exterior_mm=60.0)
        out = volume_morph(system=sysref["system"], **refs)
        again = volume_morph(system=sysref["system"], **refs)
    assert again == out and rc.events[-1].status == "reused"
    T = store.load_arrays(out["tets_npz"])
    assert np.abs(T["TV"] - (s["TV"] + f(s["TV"]))).max() < 1e-10
    assert np.array_equal(T["TV_template"], s["TV"])
    J = store.load_json(out["joint"])
    assert np.allclose(J["condyle_right"], np.array([0.0, -0.04, 0.05]) + f(np.array([0.0, -0.04, 0.05])))
    assert abs(np.linalg.norm(J["axis"]) - 1) < 1e-12 and J["range_deg"] == [0, 30]
    P = store.load_arrays(out["parts"])
    assert np.abs(P["eye_l_V"] - (s["eye"] + f(s["eye"]))).max() < 1e-10
    assert "eye_l_F" in P
    M = store.load_json(out["muscles"])
    for m0, m1 in zip(ms, M["muscles"]):
        L0, L1 = np.asarray(m0["control_points"]), np.asarray(m1["control_points"])
        assert L1.shape == L0.shape and np.abs(L1 - (L0 + f(L0))).max() < 1e-10
        assert {k: v for k, v in m1.items() if k != "control_points"} == \
            {k: v for k, v in m0.items() if k != "control_points"}
    surf = store.load_arrays(out["muscle_surfaces"])
    assert set(surf) == {"m0_V", "m0_F", "m1_V", "m1_F"}
    rep = store.load_json(out["report"])
    assert rep["tets_after"]["n_inverted"] == 0 and rep["grid"]["method"] == "splu"
    CV, CF, _ = store.load_mesh(out["cranium"])
    assert np.array_equal(CF, s["BF"]) and np.abs(CV - (s["BV"] + f(s["BV"]))).max() < 1e-10
