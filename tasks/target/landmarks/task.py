"""Cached ``landmarks`` step (§6): the 18 landmarks of DESIGN.md with confidences, found in
the canonical frame and reported in the target's own frame and units."""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.curvature.core import Curvature
from anatomorph.tasks.geometry import apply_transform
from anatomorph.tasks.target.landmarks import core, detector


def filled_faces(clean_orig_fid, head_orig_fid):
    """Triangles of the head mesh added by hole filling (clean's or headcut's): (m,) bool."""
    cf = np.asarray(clean_orig_fid, dtype=np.int64)
    hf = np.asarray(head_orig_fid, dtype=np.int64)
    out = hf < 0
    ok = ~out & (hf < len(cf))
    out[ok] = cf[hf[ok]] < 0
    return out


@step("landmarks", 3)
def landmarks(ctx, mesh: Ref, orientation: Ref, curvature: Ref, profile: Ref,
              clean_maps: Ref | None = None, head_maps: Ref | None = None,
              models: Ref | None = None) -> dict:
    """``landmarks`` JSON: ``landmarks`` {name: [x, y, z]} in the target frame, the same in
    ``canonical``, and per landmark ``confidence``, ``rule`` and ``vertex`` (of the cleaned
    mesh; -1 when the point is not a vertex). With ``clean_maps`` and ``head_maps`` (the
    ``maps`` of clean and headcut) the triangles added by hole filling are known exactly
    (open eyes / mouth); without them they are guessed from the geometry.

    With ``models`` (the ``sources`` manifest of the pinned face models) the face detector
    runs in the found frame: its nose points seed the profile rule where that finds no
    nose, and each rule landmark is checked against the detector's point and replaced by
    it where they disagree and the detector is sure (:mod:`tasks.target.landmarks.detector`).
    The JSON then also holds ``rule_canonical`` (the rules' own points, what the analysis
    check compares with the detector), ``agreement`` per landmark and ``face_evidence``."""
    from anatomorph.tasks.errors import InputError, MeshError
    V, F, _ = ctx.store.load_mesh(mesh)
    filled = None
    if clean_maps is not None and head_maps is not None:
        hf = ctx.store.load_arrays(head_maps)["orig_fid"]
        if len(hf) == len(F):
            filled = filled_faces(ctx.store.load_arrays(clean_maps)["orig_fid"], hf)
    o = ctx.store.load_json(orientation)
    c = ctx.store.load_arrays(curvature)
    prof = ctx.store.load_arrays(profile)["profile_canonical"]
    Vc = apply_transform(o["T_target_to_canonical"], V)
    curv = Curvature(**{k: c[k] for k in ("k1", "k2", "d1", "normal", "abs_sum", "n_arms")})
    points, evidence = None, None
    if models is not None:
        points, evidence = _detector(ctx, V, F, o["T_target_to_canonical"])
    try:
        lm, rule, agreement = detector.detect_with_detector(
            Vc, F, points, evidence, curvature=curv, profile=prof if len(prof) else None, filled=filled)
    except MeshError as e:
        raise InputError("landmarks (head mesh after clean/headcut/orient)", str(e)) from None
    if agreement is not None:
        swapped = [k for k, a in agreement.items() if a["source"] == "detector"]
        if swapped:
            ctx.log("the face detector's point replaces the rule's (on another feature): "
                    + ", ".join(f"{k} ({agreement[k]['distance_mm']:.0f} mm)" for k in swapped))
    low = [k for k, v in lm.items() if v.confidence < 0.3]
    if low:
        ctx.log(f"low confidence: {', '.join(low)}")
    P = np.array([lm[k].position for k in core.LANDMARK_NAMES])
    Pt = apply_transform(o["T_canonical_to_target"], P)
    out = {
        "frame": "target (the scan's own frame and units)",
        "landmarks": {k: Pt[i].tolist() for i, k in enumerate(core.LANDMARK_NAMES)},
        "canonical": {k: P[i].tolist() for i, k in enumerate(core.LANDMARK_NAMES)},
        "confidence": {k: float(lm[k].confidence) for k in core.LANDMARK_NAMES},
        "rule": {k: lm[k].rule for k in core.LANDMARK_NAMES},
        "vertex": {k: int(lm[k].vertex) for k in core.LANDMARK_NAMES},
    }
    if agreement is not None:
        out["rule_canonical"] = {k: rule[k].position.tolist() for k in core.LANDMARK_NAMES}
        out["agreement"] = agreement
        out["face_evidence"] = round(float(evidence), 4)
    return {"landmarks": ctx.store.put_json(out)}


def _detector(ctx, V, F, T):
    """The face detector's 468 points (canonical frame) in the found frame and its face
    evidence."""
    from anatomorph.tasks.errors import InputError, MeshError, SourceError
    from anatomorph.tasks.faceprior.core import face_prior
    from anatomorph.tasks.faceprior.models import load_models
    from anatomorph.tasks.sources.task import sources_root

    try:
        mdl = load_models(sources_root(ctx.store))
    except SourceError as e:
        raise InputError("face prior models", str(e)) from None
    try:
        pr = face_prior(V, F, T, mdl)
    except MeshError as e:
        raise InputError("landmarks (face detector on the oriented head)", str(e)) from None
    return pr.points_canonical, pr.score
