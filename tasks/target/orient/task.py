"""Cached ``orient`` step (§5): symmetry plane, nose tip, similarity into the canonical frame."""

from __future__ import annotations

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.target.orient import core


@step("orient", 4)
def orient(ctx, mesh: Ref, clean_maps: Ref | None = None, head_maps: Ref | None = None,
           headcut_report: Ref | None = None, models: Ref | None = None, *,
           n_samples: int = 40000, refine: bool = True, align_to_reference: bool = True,
           min_confidence: float = 0.15, seed: int = 0, frame: list | None = None,
           face_only: bool | None = None, face_fallback: bool = True) -> dict:
    """Orientation of the (head-cut, cleaned) target: ``orientation`` JSON (matrices as
    lists, symmetry plane, nose tip, confidence) and the ``profile`` polyline.

    ``frame``: a known 4x4 similarity from the target's frame to the canonical one (rows
    as lists; e.g. scans from a calibrated rig, or a face-only scan whose frame the
    estimate misses): used as given, nothing is estimated.

    Face-only scans: with ``clean_maps`` and ``head_maps`` (the ``maps`` of clean and
    headcut) the faces that hole filling added are known; when ``headcut_report`` says
    the scan is face-only (headcut rule 0: a large filled opening facing sideways), or
    ``face_only=True`` is set, the core fits the frame from the face alone (see
    ``tasks.target.orient.model_fit._orient_face_only``). ``face_only=False`` turns that off.

    Face-prior fallback: with ``models`` (the ``sources`` manifest of the pinned face
    models), when the rules fail (no unique symmetry plane, no nose on the profile) the
    frame comes from the face detector on renders (:mod:`tasks.target.orient.face_frame`); when
    it is not sure either, the rules' error stands, extended with what it saw.
    ``face_fallback=False`` turns that off."""
    V, F, _ = ctx.store.load_mesh(mesh)
    if frame is not None:
        return _given_frame(ctx, V, frame)
    filled = None
    if face_only is None and headcut_report is not None:
        face_only = ctx.store.load_json(headcut_report).get("face_only") is not None
    if face_only and clean_maps is not None and head_maps is not None:
        import numpy as np
        hf = np.asarray(ctx.store.load_arrays(head_maps)["orig_fid"], np.int64)
        if len(hf) == len(F):  # added by hole filling: clean's (orig_fid < 0) or headcut's
            cf = np.asarray(ctx.store.load_arrays(clean_maps)["orig_fid"], np.int64)
            filled = hf < 0
            ok = ~filled & (hf < len(cf))
            filled[ok] = cf[hf[ok]] < 0
    try:
        o = core.orient(V, F, n_samples=n_samples, refine=refine,
                        align_to_reference=align_to_reference, min_confidence=min_confidence,
                        filled=filled, seed=seed)
    except MeshError as e:
        if models is None or not face_fallback:
            raise InputError("orient (head mesh after clean/headcut)", str(e)) from None
        o = _face_fallback(ctx, V, F, e, n_samples=n_samples, seed=seed)
    ctx.log(f"scale {o.scale:.4g}, confidence {o.confidence:.2f}, symmetry error "
            f"{100 * o.details['symmetry_error_rel']:.2f} %"
            + (", face-only fit" if o.details.get("face_only") else "")
            + (", frame from the face prior" if o.details.get("face_frame") else ""))
    out = {"T_target_to_canonical": o.T_target_to_canonical.tolist(),
           "T_canonical_to_target": o.T_canonical_to_target.tolist(),
           "scale": o.scale, "plane_point": o.plane_point.tolist(),
           "plane_normal": o.plane_normal.tolist(), "nose_tip": o.nose_tip.tolist(),
           "nose_tip_canonical": o.nose_tip_canonical.tolist(),
           "confidence": o.confidence, "details": o.details}
    return {"orientation": ctx.store.put_json(out),
            "profile": ctx.store.put_arrays(profile_canonical=o.profile)}


def _face_fallback(ctx, V, F, err, *, n_samples, seed):
    """The face prior's frame after the rules failed with ``err`` (an InputError when it is
    not sure either)."""
    from anatomorph.tasks.errors import SourceError
    from anatomorph.tasks.faceprior.models import load_models
    from anatomorph.tasks.target.orient import face_frame
    from anatomorph.tasks.sources.task import sources_root

    try:
        mdl = load_models(sources_root(ctx.store))
    except SourceError as e:
        raise InputError("face prior models", str(e)) from None
    try:
        r = face_frame.frame_from_face(V, F, mdl, n_samples=n_samples, seed=seed)
    except MeshError as e:
        r = face_frame.FaceFrame(None, {}, str(e))
    if r.orientation is None:
        rule, _, hint = str(err).partition("; ")
        raise InputError("orient (head mesh after clean/headcut)",
                         f"{rule}; the face prior found no face frame either ({r.reason})"
                         + (f"; {hint}" if hint else "")) from None
    o = r.orientation
    o.details = {"symmetry_error_rel": r.details["symmetry_error_rel"],
                 "face_frame": {"rule_failed": str(err).partition("; ")[0],
                                "models": mdl.label, **r.details}}
    ctx.log(f"orientation rules failed ({str(err).partition('; ')[0]}); frame from the face "
            f"prior (face evidence {r.details['face_score']:.2f})")
    return o


def _given_frame(ctx, V, frame) -> dict:
    import numpy as np

    try:
        T = np.asarray(frame, np.float64)
    except (TypeError, ValueError):
        T = np.zeros(0)
    if T.shape != (4, 4) or not np.isfinite(T).all() or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InputError("orient.frame", "must be a 4x4 matrix (rows as lists) with last row 0 0 0 1")
    A = T[:3, :3]
    d = float(np.linalg.det(A))
    s = abs(d) ** (1 / 3)
    if not d > 0 or np.abs(A.T @ A / s ** 2 - np.eye(3)).max() > 1e-3:
        raise InputError("orient.frame", "is not a similarity (rotation times a positive scale)")
    Ti = np.linalg.inv(T)
    nose_c = np.array([0.0, 0.0, 0.0])
    ctx.log(f"given frame, scale {s:.4g}")
    out = {"T_target_to_canonical": T.tolist(), "T_canonical_to_target": Ti.tolist(),
           "scale": s, "plane_point": Ti[:3, 3].tolist(),
           "plane_normal": (Ti[:3, :3] @ [0.0, 0.0, 1.0] / s).tolist(),
           "nose_tip": (Ti[:3, :3] @ nose_c + Ti[:3, 3]).tolist(),
           "nose_tip_canonical": nose_c.tolist(), "confidence": 1.0,
           "details": {"given_frame": True}}
    return {"orientation": ctx.store.put_json(out),
            "profile": ctx.store.put_arrays(profile_canonical=np.zeros((0, 3)))}
