"""Cached ``template_muscles`` step: the ~41 facial muscles of
``templates/muscles.json`` as B-spline solids inside the template flesh."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from anatomorph.templates import template_file
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.template.muscles import core

TABLE_PATH = template_file("muscles.json")


def load_table(path=TABLE_PATH) -> dict:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def _landmarks(obj) -> dict:
    d = obj.get("landmarks", obj) if isinstance(obj, dict) else {}
    return core.landmark_points(d)


def build(table, skin_V, skin_F, cranium, jaw, landmarks, *, hm08_vid=None, n_samples=2000,
          res=(24, 6, 3)):
    """Muscles, surfaces, bone landmarks and report (shared by the step and the preview;
    the report's ``build_seconds`` / ``total_seconds`` are logged by the step, not stored);
    ``hm08_vid`` (the skin's field) adds the :data:`ANATOMICAL_HM08` points."""
    t0 = time.perf_counter()
    landmarks = {**core.landmark_points(landmarks), **anatomical_points(skin_V, hm08_vid)}
    layer = core.skin_layer(skin_V, skin_F, [cranium, jaw])
    bl = core.locate_bone_landmarks(table, landmarks, cranium, jaw)
    ms = core.build_muscles(table, skin_V, skin_F, cranium, jaw, landmarks, bl, layer=layer)
    t_build = time.perf_counter() - t0
    fr = core.inside_fractions(ms, skin_V, skin_F, [cranium, jaw], n=n_samples, res=res)
    exc = {d["name"]: d["inside_exception"] for d in table["muscles"] if "inside_exception" in d}
    size = float(np.linalg.norm(skin_V.max(0) - skin_V.min(0)))
    report = {
        "count": len(ms),
        "names": [m.name for m in ms],
        "symmetry_error_m": core.symmetry_error(ms),
        "symmetry_error_rel": core.symmetry_error(ms) / size,
        "inside_flesh": fr,
        "inside_exceptions": exc,
        "min_inside_samples": min(v["samples"] for v in fr.values()),
        "bone_landmarks": {k: v.tolist() for k, v in bl.items()},
        "build_seconds": round(t_build, 2),
        "total_seconds": round(time.perf_counter() - t0, 2),
    }
    return ms, bl, report


#: skin points the muscle table refers to besides the 18 landmarks, by HM08 vertex:
#: the sellion (deepest point between the eyes) and the alar creases (where the nose wings
#: meet the cheeks, at the nose tip's height) -- the landmarks nose_bridge and alar_* follow
#: the Multi-PIE-68 points (templates/hm08_landmarks.json), which lie elsewhere
ANATOMICAL_HM08 = {"sellion": 132, "alar_crease_left": 11753, "alar_crease_right": 5139}


def anatomical_points(V, hm08_vid) -> dict:
    """``{name: (3,)}`` of :data:`ANATOMICAL_HM08` on the template skin ``V`` (its
    ``hm08_vid`` field); an absent field or vertex leaves the name out."""
    out = {}
    if hm08_vid is None:
        return out
    hv = np.asarray(hm08_vid).reshape(-1)
    for k, vid in ANATOMICAL_HM08.items():
        j = np.flatnonzero(hv == vid)
        if len(j):
            out[k] = np.asarray(V[j[0]], np.float64)
    return out


@step("template_muscles", 1, extra_modules=(str(TABLE_PATH),))
def template_muscles(ctx, skin: Ref, landmarks: Ref, cranium: Ref, jaw: Ref, *,
                     n_samples: int = 2000, surface_res: tuple = (24, 6, 3)) -> dict:
    """Muscle lattices (JSON), their surface meshes (NPZ) and a report (JSON), canonical
    frame, metres."""
    V, F, fields = ctx.store.load_mesh(skin)
    CV, CF, _ = ctx.store.load_mesh(cranium)
    JV, JF, _ = ctx.store.load_mesh(jaw)
    lms = _landmarks(ctx.store.load_json(landmarks))
    table = load_table()
    res = tuple(int(x) for x in surface_res)
    ms, bl, report = build(table, V, F, (CV, CF), (JV, JF), lms, hm08_vid=fields.get("hm08_vid"),
                           n_samples=n_samples, res=res)
    arrays = {}
    for m in ms:
        SV, SF = core.surface_mesh(m, res)
        arrays[f"{m.name}_V"], arrays[f"{m.name}_F"] = SV, SF
    seconds = {k: report.pop(k) for k in ("build_seconds", "total_seconds")}  # logged only
    ctx.log(f"{len(ms)} muscles in {seconds['build_seconds']} s ({seconds['total_seconds']} s "
            f"with the inside check), symmetry error "
            f"{report['symmetry_error_m']:.3g} m, min inside {report['min_inside_samples']:.3f}")
    return {
        "muscles": ctx.store.put_json({"frame": "canonical, metres", "table": table.get("about", ""),
                                       "muscles": [m.to_json() for m in ms]}),
        "surfaces": ctx.store.put_arrays(**arrays),
        "report": ctx.store.put_json(report),
    }
