"""Cached ``collisions`` step (§8 end): the inner surfaces (cranium, jaw,
eyes, teeth, tongue) moved clear of the morphed skin. See :mod:`tasks.target.collisions.core`.

Inputs (canonical frame, metres): ``morphed_skin``, the volume morph's ``cranium``,
``jaw``, ``parts`` (NPZ ``<name>_V`` / ``<name>_F``) and optionally its ``tongue``.

Outputs: ``cranium``, ``jaw`` (PLY, same faces), ``parts`` (NPZ, same keys, ``*_V``
corrected), ``tongue`` (when given), ``report`` (JSON: per surface, side, violations
before / after, largest move). The flesh is rebuilt from these surfaces by the remesh
step, which is the paper's "recompute with the corrected boundary" for the tets.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.collisions import core
from anatomorph.tasks.errors import InputError, MeshError

PART_KEYS = ("eye_l", "eye_r", "teeth_upper", "teeth_lower", "tongue")
#: collision passes for the teeth (tasks.target.collisions.core.separate ``max_iter``)
TEETH_MAX_ITER = 40
#: no tooth vertex moves further than this (mm, canonical): where the passes do not
#: converge (a tooth wedged between lip and gum on a morphed head) repeated dents run
#: away by centimetres; with the cap and the best-pass rule of
#: :func:`tasks.target.collisions.core.separate` the teeth keep their shape, leaving a few
#: samples under 0.5 mm across the lip (the morphed input's own state) rather than deep
#: dents (bench/models.py)
TEETH_MAX_MOVE_MM = 3.0
#: fairing passes (tasks.target.collisions.core.retract) for the bones, eyes and tongue when the
#: collision passes do not converge: a jaw's thin process in a fold of the skin is faired
#: back in a few passes (the teeth keep their capped dents: a tooth wedged between lip
#: and gum would be faired away)
RETRACT_PASSES = 10


@step("collisions", 3)
def collisions(ctx, morphed_skin: Ref, cranium: Ref, jaw: Ref, parts: Ref,
               tongue: Ref | None = None, *, margin_mm: float = 0.5,
               teeth_max_move_mm: float = TEETH_MAX_MOVE_MM,
               retract_passes: int = RETRACT_PASSES) -> dict:
    """Separate every inner surface from the skin by ``margin_mm`` (see the module docstring)."""
    SV, SF, _ = ctx.store.load_mesh(morphed_skin)
    m = margin_mm * 1e-3
    report = {}
    out = {}
    try:
        skin = core.Skin(SV, SF)    # the skin's trees, shared by every surface below
        for name, ref in (("cranium", cranium), ("jaw", jaw)):
            V, F, _ = ctx.store.load_mesh(ref)
            X, report[name] = core.separate(SV, SF, V, F, side=-1, margin=m,
                                            retract_passes=retract_passes, skin=skin)
            out[name] = ctx.store.put_mesh(X, F)
        P = dict(ctx.store.load_arrays(parts))
        for k in PART_KEYS:
            if f"{k}_V" in P:
                # teeth: more passes (the upper incisors' edge sits in a slot of the
                # mouth bag narrower than itself and clears it slowly)
                teeth = k.startswith("teeth")
                X, report[k] = core.separate(SV, SF, P[f"{k}_V"], P[f"{k}_F"], margin=m,
                                             max_iter=TEETH_MAX_ITER if teeth else 20,
                                             max_move=teeth_max_move_mm * 1e-3 if teeth else None,
                                             retract_passes=0 if teeth else retract_passes,
                                             skin=skin)
                P[f"{k}_V"] = X
        out["parts"] = ctx.store.put_arrays(**P)
        if tongue is not None:
            V, F, _ = ctx.store.load_mesh(tongue)
            X, report["tongue_adapted"] = core.separate(SV, SF, V, F, margin=m, skin=skin)
            out["tongue"] = ctx.store.put_mesh(X, F)
    except MeshError as e:
        raise InputError(f"morphed skin {morphed_skin}", str(e)) from e
    n_bad = sum(r["after"]["samples_across"] for r in report.values())
    n_x = sum(r["after"].get("edge_crossings", 0) for r in report.values())
    ctx.log(f"moved {sum(r['moved_vertices'] for r in report.values())} inner vertices; "
            f"{n_bad} samples still across the skin, {n_x} edge crossings")
    out["report"] = ctx.store.put_json(report)
    return out
