"""Cached ``template_curves`` step (§7 Fig. 8a-b): the template's
feature curves on its skin, the template's 2D image data (projected correspondence curves
and the hard eyelid curves) and the cached 2D image Poisson system (NPZ), so a target only
changes the Dirichlet values."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from anatomorph.templates import template_file
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.featurecurves import core
from anatomorph.tasks.errors import InputError, MeshError

DEFS = str(template_file("curves.json"))


def load_defs() -> dict:
    return json.loads(Path(DEFS).read_text(encoding="utf-8"))


@step("template_curves", 1, extra_modules=(DEFS,))
def template_curves(ctx, skin: Ref, landmarks: Ref, parts: Ref, mirror: Ref) -> dict:
    """``curves`` (curves artifact, canonical = template frame), ``image`` (JSON: camera,
    correspondence polylines, hard curves, grid), ``image_system`` (NPZ, ImageSystem) and
    ``report`` (JSON)."""
    V, F, _ = ctx.store.load_mesh(skin)
    L = {k: np.asarray(v["position"], np.float64)
         for k, v in ctx.store.load_json(landmarks)["landmarks"].items()}
    P = ctx.store.load_arrays(parts)
    M = ctx.store.load_arrays(mirror)
    t0 = time.perf_counter()
    try:
        C, image, system, _ = core.build_template_curves(V, F, L, P["eye_l_V"], P["eye_l_F"],
                                                         M["face_mirror"], load_defs())
    except MeshError as e:
        raise InputError("template skin", str(e)) from None
    dt = time.perf_counter() - t0
    ctx.log(f"{len(C)} curves, image grid {image['grid']['shape']} in {dt:.1f} s")
    rep = {k: {"points": len(v["canonical"]), "source": v["source"],
               "length_m": float(np.linalg.norm(np.diff(np.asarray(v["canonical"]), axis=0), axis=1).sum())}
           for k, v in C.items()}
    return {
        "curves": ctx.store.put_json({"frame": "canonical (template), metres", "curves": C}),
        "image": ctx.store.put_json(image),
        "image_system": ctx.store.put_arrays(**system.to_arrays()),
        "report": ctx.store.put_json({"curves": rep}),
    }
