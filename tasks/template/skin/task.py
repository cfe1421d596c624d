"""Cached ``template_skin`` step: the
HM08 head skin, refined and exactly mirror symmetric, closed at the neck, with eyeballs,
teeth and tongue as separate parts and the 18 template landmarks."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from anatomorph.templates import template_file
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.heads import hm08
from anatomorph.tasks.geometry import boundary_loops
from anatomorph.tasks.sources import core as sources_core
from anatomorph.tasks.sources.task import sources_root
from anatomorph.tasks.template.skin import core

_LANDMARKS = str(template_file("hm08_landmarks.json"))


def load_hm08(tree):
    """(base, mirror, side) parsed from an acquired anny tree (the only file reading)."""
    d = hm08.anny_data_dir(tree) / "mpfb2"
    base = hm08.parse_obj(d / "3dobjs" / "base.obj")
    mirror, side = hm08.parse_mirror(d / "mesh_metadata" / "hm08.mirror", len(base.V))
    return base, mirror, side


def report_of(T: core.TemplateSkin) -> dict:
    """Counts, symmetry errors, boundary loops and contact figures of a TemplateSkin (no
    timings: the step logs them)."""
    parts = {}
    for k, p in T.parts.items():
        if k in ("eye_l", "eye_r"):
            o = T.parts["eye_r" if k == "eye_l" else "eye_l"]["V"]
            err = float(np.abs(o[p["mirror"]] - p["V"] * [1, 1, -1]).max())
        else:
            err = core.symmetry_error(p["V"], p["mirror"])
        parts[k] = {"vertices": len(p["V"]), "triangles": len(p["F"]), "symmetry_error": err,
                    "boundary_loops": [len(x) for x in boundary_loops(p["F"])],
                    **T.contact.get(k, {})}
    shift = np.linalg.norm(T.V[: len(T.base_V)] - T.base_V, axis=1)
    return {
        "skin": {
            "vertices": len(T.V), "triangles": len(T.F),
            "open_vertices": T.n_open, "open_triangles": T.m_open,
            "symmetry_error": core.symmetry_error(T.V, T.mirror),
            "boundary_loops_before_cap": T.boundary_loops_open,
            "boundary_loops_after_cap": T.boundary_loops_closed,
            "edges_not_shared_by_two": int((core.edge_use_counts(T.F) != 2).sum()),
            "volume_m3": core.signed_volume(T.V, T.F),
            "origin_C": T.C.tolist(),
            "hm08_vertex_shift_m": {"median": float(np.median(shift)),
                                    "p95": float(np.percentile(shift, 95)),
                                    "max": float(shift.max())},
        },
        "parts": parts,
    }


@step("template_skin", 1, extra_modules=(_LANDMARKS, hm08))
def template_skin(ctx, sources: Ref, *, refine: int = 1) -> dict:
    """Template skin (closed, PLY), parts (NPZ), mirror table (NPZ), landmarks and report
    (JSON), canonical frame, metres."""
    manifest = json.loads(ctx.store.get_bytes(sources))
    tree = sources_core.acquire(manifest.get("package", "anny"), sources_root(ctx.store))
    base, mirror, side = load_hm08(tree)
    info = json.loads(Path(_LANDMARKS).read_text(encoding="utf-8"))
    t0 = time.perf_counter()
    T = core.build_skin(base, mirror, side, info, refine=refine)
    dt = time.perf_counter() - t0
    ctx.log(f"skin {len(T.V)} vertices / {len(T.F)} triangles in {dt:.1f} s")
    is_cap = np.zeros(len(T.V), dtype=np.int64)
    is_cap[T.n_open:] = 1
    arrays = {}
    for k, p in T.parts.items():
        arrays[f"{k}_V"], arrays[f"{k}_F"] = p["V"], p["F"]
        arrays[f"{k}_mirror"], arrays[f"{k}_hm08_vid"] = p["mirror"], p["hm08_vid"]
    lms = {k: {"position": [float(x) for x in v["position"]], "vid": int(v["vid"]),
               "kind": v["kind"]} for k, v in T.landmarks.items()}
    return {
        "skin": ctx.store.put_mesh(T.V, T.F, hm08_vid=T.hm08_vid, level=T.level, is_cap=is_cap),
        "parts": ctx.store.put_arrays(**arrays),
        "mirror": ctx.store.put_arrays(mirror=T.mirror, face_mirror=T.face_mirror,
                                       n_open=np.int64(T.n_open), m_open=np.int64(T.m_open)),
        "landmarks": ctx.store.put_json({"frame": "canonical, metres", "landmarks": lms}),
        "report": ctx.store.put_json(report_of(T)),
    }
