"""The two cached steps end to end on a tiny ellipsoid "head" (direct mode, session store)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.steps import run_context
from anatomorph.tasks.store import Store
from anatomorph.tasks.levelset import shrinkwrap_levelset
from anatomorph.tasks.target.surface_morph import core
from anatomorph.tasks.target.surface_morph.task import surface_morph
from anatomorph.tasks.template.surface_system.task import template_surface_system


def _ellipsoid(sub, axes):
    m = trimesh.creation.icosphere(subdivisions=sub)
    return np.asarray(m.vertices) * axes, np.asarray(m.faces, np.int64)


@pytest.mark.parametrize("inner", [False, True])
def test_steps_morph_an_ellipsoid_in_a_scaled_rotated_frame(inner):
    # inner: the target also has an enclosed shell 10-15 mm inside, facing into its own
    # space (a scan's mouth bag); with envelope_mm it is left out of the snap
    ax = np.array([0.10, 0.12, 0.08])
    V, F = _ellipsoid(3, ax)
    S = np.array([1.08, 0.95, 1.1])
    Vt_c, Ft = _ellipsoid(4, ax * S)                 # target, canonical
    n_inner = 0
    if inner:
        Vi, Fi = _ellipsoid(2, ax * S * 0.85)
        n_inner = len(Fi)
        Ft = np.vstack([Ft, Fi[:, ::-1] + len(Vt_c)])
        Vt_c = np.vstack([Vt_c, Vi])
    th = 0.4
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    T = np.eye(4); T[:3, :3] = 1000.0 * R; T[:3, 3] = [5.0, -3.0, 2.0]   # metres -> mm
    Vt = Vt_c @ T[:3, :3].T + T[:3, 3]
    ls = shrinkwrap_levelset(Vt, Ft, resolution=48)
    tpl_c, tgt_c = {}, {}
    for k, y0 in enumerate((-0.5, 0.0, 0.5)):
        t = np.linspace(0, 2 * np.pi, 40, endpoint=False)
        r = np.sqrt(1 - y0 ** 2)
        P = np.stack([r * np.cos(t), y0 * np.ones_like(t), r * np.sin(t)], 1) * ax
        _, f, B, C = core.closest_points(P, V, F)
        tpl_c[f"ring{k}"] = {"face": f.tolist(), "bary": B.tolist(), "canonical": C.tolist(),
                             "closed": True}
        tgt_c[f"ring{k}"] = {"canonical": (C * S).tolist()}
    store = Store()
    lms = {"canonical": {"chin": [0.08, -0.1, 0.0], "side_extreme_left": [0, 0, -0.088],
                         "side_extreme_right": [0, 0, 0.088]}}
    with run_context(store, "sm-test", mode="direct"):
        skin = store.put_mesh(V, F, is_cap=np.zeros(len(V), np.int32),
                              hm08_vid=np.full(len(V), -1, np.int32))
        sysref = template_surface_system(skin=skin, curves=store.put_json({"curves": tpl_c}),
                                         outer_resolution=40)["system"]
        out = surface_morph(
            template_skin=skin, template_curves=store.put_json({"curves": tpl_c}), system=sysref,
            mesh=store.put_mesh(Vt, Ft),
            orientation=store.put_json({"T_target_to_canonical": np.linalg.inv(T).tolist(),
                                        "T_canonical_to_target": T.tolist()}),
            levelset=store.put_arrays(origin=ls.origin, spacing=np.float64(ls.spacing), phi=ls.phi),
            landmarks=store.put_json(lms),
            curvature=store.put_arrays(abs_sum=np.full(len(Vt), 20.0)),
            curves=store.put_json({"curves": tgt_c}), envelope_mm=3.0 if inner else 0.0)
    Vs, Fs, fs = store.load_mesh(out["skin"])
    Vo, Fo, fo = store.load_mesh(out["surface"])
    rep = store.load_json(out["report"])
    assert np.array_equal(Fs, F) and np.array_equal(Fo, F) and len(Vs) == len(V)
    assert np.allclose(Vo, Vs @ T[:3, :3].T + T[:3, 3])
    assert np.allclose(fo["distance"], 1000.0 * fs["distance"])
    assert rep["distance_mm_canonical"]["outer_skin"]["mean"] < 0.05
    assert rep["inverted_triangles"]["final"] == 0
    assert rep["ear_boxes"] == {}
    assert rep["target_faces_off_envelope"] == n_inner
    outer = store.load_arrays(out["outer"])["outer"]
    assert outer.shape == (len(V),) and outer.any()
    from anatomorph.tasks.previews.surface import surface_preview
    with run_context(store, "sm-test", mode="direct"):
        png = store.get_bytes(surface_preview(skin=out["skin"], outer=out["outer"])["preview"])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
