"""Head finding checked by the face prior: a cut whose head shows no face is moved below
the face the prior finds at one end of the input.

Pure core: arrays in, a :class:`~tasks.target.headcut.core.HeadCut` out; the two TFLite
interpreters are passed in (:mod:`tasks.faceprior`).

Rule
----
The girth rules (:func:`tasks.target.headcut.core.extract_head`) can take a forehead, a bun of
hair or the legs of a small-bodied figure for the head blob. Those heads show no face,
which the face prior sees:

1. When the rules cut, the kept head is checked: the face evidence (detector x Face Mesh
   score) of its best axis-aligned frame (24 frames of its inertia axes,
   :func:`tasks.faceprior.frame.best_axis_frame`). At least :data:`MIN_FACE_SCORE`: the
   cut stands.
2. Else the face is looked for at both ends of the input's long axis, in windows of
   :data:`WINDOWS` of its length (a head is a small part of a full body and most of a
   bust). The best face scoring at least :data:`MIN_FACE_SCORE` gives the head's
   direction (chin -> eyes along the long axis) and the chin's position.
3. The neck is the least girth between :data:`NECK_WINDOW` face heights (chin to eyes)
   below the chin; the cut is there, across the long axis. A cut that would keep at
   least :data:`KEEP_ALL_FRAC` of the area (a head with a neck stub: nothing to cut) keeps
   everything instead.
4. The new head must show the face (rule 1's test); else the rules' cut stands (the
   orientation will refuse it, as before).
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.faceprior.core import MEDIAPIPE_INDEX
from anatomorph.tasks.faceprior.frame import best_axis_frame, inertia_axes
from anatomorph.tasks.target.headcut.core import HeadCut, _areas, _long_axis, _samples, cut_plane, girth_profile, keep_all

__all__ = ["face_checked", "face_evidence", "find_face", "MIN_FACE_SCORE", "WINDOWS",
           "NECK_WINDOW", "KEEP_ALL_FRAC", "HEAD_RMS_M"]

#: least face evidence of a head (between what human heads and non-faces show in their
#: best axis-aligned frame; see bench/frames.py)
MIN_FACE_SCORE = 0.6
#: end windows searched for a face, fractions of the long axis from each end (1: the
#: whole input)
WINDOWS = (0.15, 0.3, 0.6, 1.0)
#: the neck is searched between these many face heights (chin to eyes) below the chin
NECK_WINDOW = (0.15, 1.2)
#: a cut keeping at least this fraction of the area keeps everything instead
KEEP_ALL_FRAC = 0.9
#: RMS distance (m) of a head's surface from its centroid at template size: renders are
#: made at about metres (the renderer's slit test is in metres)
HEAD_RMS_M = 0.092


def _rms(V):
    return float(np.sqrt(((V - V.mean(0)) ** 2).sum(1).mean()))


def face_evidence(V: np.ndarray, F: np.ndarray, models, *, enough: float | None = None):
    """``(score, FacePrior)`` of the best of the 24 axis-aligned frames of a mesh; with
    ``enough``, of the first frame scoring at least that (the question is only whether
    the mesh shows a face, and a head that does shows it in a few frames)."""
    c, axes = inertia_axes(V, F)
    pr, _, _ = best_axis_frame(V, F, models, axes, c, HEAD_RMS_M / max(_rms(V), 1e-300), stop_at=enough)
    return float(pr.score), pr


def _submesh(V, F, keep_f):
    used = np.unique(F[keep_f])
    remap = np.full(len(V), -1, np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F[keep_f]]


def find_face(V: np.ndarray, F: np.ndarray, models, *, windows=WINDOWS) -> dict | None:
    """The best face at either end of the long axis (rule 2): ``score``, ``sign`` (+1:
    the +axis end), ``window``, ``points`` (468, 3) on the mesh, or None when no window
    has at least a few faces."""
    _, ax = _long_axis(V, F)
    t = V[F].mean(1) @ ax
    lo, hi = float(t.min()), float(t.max())
    L = hi - lo
    best, seen = None, set()
    for sign in (1, -1):
        for w in windows:
            sel = np.flatnonzero(t >= hi - w * L) if sign > 0 else np.flatnonzero(t <= lo + w * L)
            key = (int(sel[0]), int(sel[-1]), len(sel)) if len(sel) else None
            if len(sel) < 20 or key in seen:  # too small, or the same faces as before
                continue
            seen.add(key)
            Vs, Fs = _submesh(V, F, sel)
            score, pr = face_evidence(Vs, Fs, models)
            if best is None or score > best["score"]:
                best = {"score": score, "sign": sign, "window": w, "points": pr.points}
    return best


def face_checked(V: np.ndarray, F: np.ndarray, cut: HeadCut, models, *, n_bins: int = 100,
                 n_samples: int = 60000, min_face_score: float = MIN_FACE_SCORE,
                 seed: int = 0) -> HeadCut:
    """``cut`` (the rules' head cut of ``V``, ``F``) checked by the face prior and moved
    below the face when its head shows none (see the module docstring)."""
    if not cut.cut:
        return cut
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    s_rule, _ = face_evidence(cut.V, cut.F, models, enough=min_face_score)
    info = {"rule_head_face_score": s_rule}
    if s_rule >= min_face_score:
        cut.details["face_check"] = info
        return cut
    found = find_face(V, F, models)
    info["found"] = None if found is None else {k: found[k] for k in ("score", "sign", "window")}

    def stand(why):
        cut.details["face_check"] = {**info, "kept_rule_cut": why}
        return cut

    if found is None or found["score"] < min_face_score:
        return stand("no face at either end")
    P = found["points"]
    I = MEDIAPIPE_INDEX
    eyes = P[[I["eye_outer_right"], I["eye_inner_right"], I["eye_inner_left"],
              I["eye_outer_left"]]].mean(0)
    chin = P[I["chin"]]
    if not (np.isfinite(eyes).all() and np.isfinite(chin).all()):
        return stand("the face's eye or chin points are off the mesh")
    _, ax = _long_axis(V, F)
    d = ax if (eyes - chin) @ ax > 0 else -ax  # toward the head top
    h = float((eyes - chin) @ d)
    if not h > 0:
        return stand("the face is not along the long axis")
    S = _samples(V, F, n_samples, seed)
    tc, g, _ = girth_profile(S, d, n_bins)
    t_chin = float(chin @ d)
    win = (tc >= t_chin - NECK_WINDOW[1] * h) & (tc <= t_chin - NECK_WINDOW[0] * h)
    if not win.any():
        return stand("no room for a neck below the chin")
    i = np.flatnonzero(win)[np.argmin(g[win])]
    p0 = chin + (tc[i] - t_chin) * d
    V3, F3, ovid, ofid, kept = cut_plane(V, F, p0, d)
    ar = _areas(V, F)
    frac = 1.0 - float(ar[kept].sum() / ar.sum())
    if 1.0 - frac >= KEEP_ALL_FRAC:
        new = keep_all(V, F, "nothing cut: the face prior found the face at one end, with "
                             "no more than a neck below it", {})
    else:
        new = HeadCut(V=V3, F=F3, orig_vid=ovid, orig_fid=ofid, kept_faces=kept, cut=True,
                      plane_point=p0, plane_normal=d, area_removed_frac=frac,
                      description=f"cut {100 * frac:.0f} % of the area below a plane at the "
                                  "neck under the face the face prior found",
                      details={})
    s_new, _ = face_evidence(new.V, new.F, models, enough=min_face_score)
    info["new_head_face_score"] = s_new
    if s_new < min_face_score:
        return stand("the head below which the face was found shows no face")
    new.details.update({**cut.details, "face_check": {**info, "moved": True},
                        "rule_description": cut.description})
    return new
