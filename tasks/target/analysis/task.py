"""Cached ``analysis`` step: the analysis (head cut, orientation, landmarks) checked against
a learned face prior, and the gate that stops a run the check is not sure of.

Below ``threshold`` the step raises :class:`AnalysisRefused` (exit code 2, one line saying
why and what to do) instead of handing a wrong frame to every later step; with
``accept_low_confidence`` the run goes on and the report carries the warning ("needs
review"). A frame the user gave (``--set orient.frame=...``) is not second-guessed: only
its face evidence and the landmark agreement are reported, and it is never refused.
"""

from __future__ import annotations

import json

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.analysis import core
from anatomorph.tasks.errors import InputError, MeshError, SourceError
from anatomorph.tasks.faceprior.core import crop_arrays
from anatomorph.tasks.faceprior.models import load_models
from anatomorph.tasks.sources.task import sources_root

#: the analysis confidence below which a run stops. bench/frames.py on the labelled
#: development set: right results score 0.71 or more; a wrong frame, landmarks on the
#: wrong features, a non-humanoid, and right frames turned by 30 or 45 deg score 0.00
#: (turned by 20 deg: a few pass); 0.5 lies in that gap, and each part's constants put
#: their own 0.5 mid-way too (tasks.target.analysis.core). A right frame with a few rule landmarks
#: on other features can pass: those landmarks are listed in the warnings.
THRESHOLD = 0.5


class AnalysisRefused(InputError):
    """The analysis check is not sure of the frame or the landmarks."""


@step("analysis", 2)
def analysis(ctx, mesh: Ref, orientation: Ref, landmarks: Ref, models: Ref, *,
             threshold: float = THRESHOLD, accept_low_confidence: bool = False) -> dict:
    """``report`` JSON (confidence and its parts, the frames tried, per-landmark agreement,
    warnings, ``needs_review``) and ``face`` NPZ (the detector's crop, view and points:
    the ``analysis_preview`` step draws them with the landmarks). ``models``: the
    ``sources`` manifest of the pinned face models."""
    V, F, _ = ctx.store.load_mesh(mesh)
    o = ctx.store.load_json(orientation)
    lm = ctx.store.load_json(landmarks)
    given = bool(o.get("details", {}).get("given_frame"))
    try:
        mdl = load_models(sources_root(ctx.store))
    except SourceError as e:
        raise InputError("face prior models", str(e)) from None
    # the rules' own points where the landmarks step kept them: the check asks whether the
    # rules and the detector agree, which the detector's replacements would hide
    L = {k: np.asarray(v, np.float64) for k, v in lm.get("rule_canonical", lm["canonical"]).items()}
    try:
        chk = core.check_frame(V, F, o["T_target_to_canonical"], L, mdl, alternatives=not given)
    except MeshError as e:
        raise InputError("analysis (head mesh after clean/headcut/orient)", str(e)) from None
    conf = chk.confidence
    why = core.reasons(chk, threshold)
    ok = conf >= threshold or given
    ctx.log(f"confidence {conf:.2f} (face {chk.parts['face']:.2f}, margin {chk.parts['margin']:.2f}, "
            f"tilt {chk.parts['tilt']:.2f}, agreement {chk.parts['agreement']:.2f}; median {chk.median_mm:.1f} mm)"
            + ("" if ok else f", below {threshold:.2f}: " + "; ".join(why)))
    frame = None if chk.suggested_frame is None else [[float(f"{x:.6g}") for x in row]
                                                        for row in chk.suggested_frame.tolist()]
    if not ok and not accept_low_confidence:
        hint = ("`--set orient.frame=...`" if frame is None else
                f"the frame the face detector suggests, `--set 'orient.frame={json.dumps(frame)}'`")
        raise AnalysisRefused(
            "analysis", f"not sure of this head (confidence {conf:.2f} < {threshold:.2f}): "
            f"{'; '.join(why)}. Look at it with `--until landmarks --set "
            "analysis.accept_low_confidence=true` (report.html), then fix landmarks.json or give "
            f"{hint}, or go on with `--set analysis.accept_low_confidence=true`")
    warnings = [] if ok else [f"analysis confidence {conf:.2f} below {threshold:.2f}, accepted on request: "
                              + "; ".join(why)]
    # the landmarks step's own verdict where it has one (it compares with the detector's
    # mirror-averaged points); else this check's
    agr = lm.get("agreement") or {k: {"agrees": a, "source": "rule"} for k, a in chk.agrees.items()}
    swapped = sorted(k for k, a in agr.items() if a["source"] == "detector")
    review = sorted(k for k, a in agr.items() if not a["agrees"] and a["source"] == "rule")
    if swapped:
        warnings.append("landmarks taken from the face detector, the rule's point being elsewhere "
                        "(check them in the preview): "
                        + ", ".join(f"{k} ({agr[k]['distance_mm']:.0f} mm)" for k in swapped))
    if review:  # accepted or not: a landmark the detector puts elsewhere is often on another feature
        warnings.append("landmarks the face detector places elsewhere (check them in the preview): "
                        + ", ".join(f"{k} {chk.distance_mm[k]:.0f} mm" if np.isfinite(chk.distance_mm[k])
                                    else f"{k} (no detector point on the mesh)" for k in review))
    rep = {"confidence": round(conf, 4), "threshold": threshold, "needs_review": not ok,
           "parts": {k: round(v, 4) for k, v in chk.parts.items()},
           "face_evidence": round(chk.evidence, 4), "best_other_frame": chk.best_other_name,
           "best_other_evidence": round(chk.best_other, 4), "frames": chk.scores,
           "given_frame": given, "suggested_frame": frame,
           "face_tilt_deg": {"pitch_from_upright": None if not np.isfinite(chk.tilt[0])
                             else round(chk.tilt[0] - core.PITCH_DEG, 1),
                             "eye_line": None if not np.isfinite(chk.tilt[1]) else round(chk.tilt[1], 1)},
           "landmark_median_mm": None if not np.isfinite(chk.median_mm) else round(chk.median_mm, 2),
           "landmarks": {k: {"distance_mm": None if not np.isfinite(d) else round(d, 2),
                             "agrees": chk.agrees[k]} for k, d in chk.distance_mm.items()},
           "landmarks_to_review": review, "landmarks_from_detector": swapped, "warnings": warnings, "models": mdl.label}
    return {"report": ctx.store.put_json(rep), "face": ctx.store.put_arrays(**crop_arrays(chk.prior))}
