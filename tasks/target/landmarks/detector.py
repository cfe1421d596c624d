"""The face detector's landmarks beside the rules': a check of every rule landmark, and
the replacement where a rule latched onto another feature.

Pure core: arrays in, arrays out. The detector's 468 points (MediaPipe Face Mesh on a
frontal render in the oriented frame, carried back onto the mesh by
:func:`tasks.faceprior.core.face_prior`) are read at the project's landmark indices
(:data:`tasks.faceprior.core.MEDIAPIPE_INDEX`).

Rules
-----
1. **A symmetric detector point.** The canonical frame puts the symmetry plane at Z = 0,
   and every landmark is either on it (nose, lips, chin) or one of a mirror pair (eye,
   mouth and alar corners). A paired point is the mean of the detector's point and its
   partner's mirror image, a midline point is put on the plane; then each goes to the
   closest surface point. Averaging halves the detector's independent left/right error;
   the distance between a point and its partner's mirror (``asymmetry_mm``) says how
   sure the detector is of it, and its depth behind the surface seen from the front
   (``depth_mm``) whether the back-projection passed through an eye or mouth slit onto an
   inner surface.
2. **Agreement.** A rule landmark agrees when it lies within
   :data:`tasks.faceprior.core.AGREE_MM` of the detector's point (template-scale mm). The
   rules are more precise than the detector on the features they find (their medians are
   1-2.5 mm, the detector's 2-5 mm), so an agreeing rule landmark is kept.
3. **Replacement.** A paired rule landmark (eye, mouth and alar corners: the rules find
   them by curvature in boxes, which another feature can fill) that disagrees is on
   another feature far more often than the detector is (the thresholds of AGREE_MM were
   set so), so it is replaced by the detector's point when the detector is sure: the frame shows a clear face (face evidence
   at least :data:`FACE_MIN`) and the point is mirror-consistent (``asymmetry_mm`` within
   the landmark's AGREE_MM) and on the front surface (``depth_mm`` within
   :data:`MAX_DEPTH_MM`). When more than :data:`MAX_REPLACED` of the compared
   landmarks disagree, nothing is replaced: the rules and the detector then disagree
   about the whole face (a wrong frame or a face the detector misreads), which is for the
   analysis check to refuse, not for this step to paper over. The midline landmarks
   (nose, lips, chin) are read off the profile curve, where the rules are surer than the
   detector (its lip points lie on the mouth slit, its chin point is a fixed place of its
   face model, not the profile's chin): they are checked, never replaced.
4. **Fusion on coarse meshes.** A corner rule picks a vertex of a curvature loop, so it
   cannot be more precise than the triangles around the corner; the detector works on a
   render and does not depend on them. The detector's point and the template's landmark
   follow different conventions (Face Mesh's corner of an eye is not the template's
   vertex), but the difference is mostly one fixed offset in the canonical frame. So
   where the mesh around a rule's eye or alar corner is coarse (median edge length over
   :data:`~.detector_calibration.FUSE_MIN_EDGE_MM`, template scale, within
   :data:`EDGE_RADIUS`), an agreeing corner of
   :data:`~.detector_calibration.DETECTOR_WEIGHT` is the weighted mean of the rule's point
   and the detector's point less its calibrated offset (``calibrated``), with
   inverse-variance weights, put on the surface. The table and how it was measured, on
   generated coarse heads, are in :mod:`.detector_calibration`. On finer meshes the rule's
   point stays. There, on real scans, the offset measured on generated heads moved the
   corners away from the scans' labels. The mouth corners always stay the rule's: the
   labelled corners of real scans lie lateral of the slit end, where the template's lie
   at it. A corner replaced on a coarse mesh takes the calibrated point. The checks of rules 2-3 and
   every ``distance_mm`` use the detector's own point.
5. **Confidence.** An agreeing landmark keeps its rule's confidence; a replaced one gets
   :data:`DETECTOR_CONFIDENCE`; one that disagrees and is kept gets at most
   :data:`DISAGREE_CONFIDENCE` (below 0.3, the project's "check this one" level).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from anatomorph.tasks.faceprior.core import AGREE_MM, MEDIAPIPE_INDEX
from anatomorph.tasks.geometry import closest_on_mesh
from anatomorph.tasks.target.landmarks.detector_calibration import (
    DETECTOR_OFFSET_MM, DETECTOR_WEIGHT, FUSE_MIN_EDGE_MM)

__all__ = ["PAIRS", "FACE_MIN", "MAX_REPLACED", "MAX_DEPTH_MM", "DetectorPoint", "detector_points",
           "front_depth_mm", "reconcile", "NOSE_SEEDS", "detect_with_detector", "detector_offset",
           "detector_weight", "local_edge_mm", "EDGE_RADIUS"]

#: mirror partner of each paired landmark (the subject's left/right)
PAIRS = {}
for _a, _b in (("eye_outer_right", "eye_outer_left"), ("eye_inner_right", "eye_inner_left"),
               ("alar_right", "alar_left"), ("mouth_corner_right", "mouth_corner_left")):
    PAIRS[_a], PAIRS[_b] = _b, _a
del _a, _b

#: face evidence (detector x face-mesh score) the frame needs before the detector's points
#: replace a rule's: the face prior's own floor for trusting a frame
#: (:data:`tasks.target.analysis.core.SUGGEST_MIN_FACE` is the same number)
FACE_MIN = 0.6
#: more than this fraction of the compared landmarks disagreeing: nothing is replaced
MAX_REPLACED = 0.5
#: a detector point deeper than this behind the surface around it is not used (template
#: mm): a mouth or eye corner lies a few mm inside its fold, an inner surface seen through
#: the opening lies well beyond
MAX_DEPTH_MM = 8.0
DETECTOR_CONFIDENCE = 0.5
DISAGREE_CONFIDENCE = 0.25
#: the detector points that seed the nose on the profile when the rule finds none
NOSE_SEEDS = ("nose_tip", "nose_bridge", "subnasale")

_MIRROR = np.array([1.0, 1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class DetectorPoint:
    """The detector's point of one landmark, canonical frame.

    Attributes
    ----------
    position : (3,) float64
        On the surface (rule 1); NaN when the detector's point is off the mesh.
    asymmetry_mm : float
        Distance between the detector's point and its partner's mirror image (its own
        mirror image for a midline landmark), template-scale mm.
    depth_mm : float
        How far it lies behind the first surface met by a ray from in front of the face
        (+X) through it, template-scale mm (0 on that surface).
    calibrated : (3,) float64 or None
        The mirror-averaged point less its calibrated offset
        (:data:`~.detector_calibration.DETECTOR_OFFSET_MM`), on the surface; None for a
        landmark without one.
    """

    position: np.ndarray
    asymmetry_mm: float
    depth_mm: float = 0.0
    calibrated: np.ndarray | None = None


def detector_offset(name: str) -> np.ndarray | None:
    """The calibrated offset of ``name`` (canonical m, template scale), or None: the
    table's left-side value, mirrored for a right-side landmark."""
    off = DETECTOR_OFFSET_MM.get(name.replace("_right", "_left"))
    if off is None:
        return None
    o = np.asarray(off, np.float64) / 1000.0
    return o * _MIRROR if name.endswith("_right") else o


def detector_weight(name: str) -> float:
    """The calibrated point's weight in the fused ``name`` (0: not fused)."""
    return float(DETECTOR_WEIGHT.get(name.replace("_right", "_left"), 0.0))


#: the neighbourhood of :func:`local_edge_mm` (canonical m): about an eye corner's fold
EDGE_RADIUS = 0.006


def local_edge_mm(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``(k,)`` median of the mean edge length (template-scale mm) of the triangles whose
    centroid lies within :data:`EDGE_RADIUS` of each point ``P`` (canonical frame); that
    of the nearest triangle where none does."""
    from scipy.spatial import cKDTree

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    X = V[F]
    E = np.linalg.norm(X[:, [1, 2, 0]] - X, axis=2).mean(axis=1)
    tree = cKDTree(X.mean(axis=1))
    P = np.atleast_2d(np.asarray(P, np.float64))
    out = np.empty(len(P))
    for i, (p, idx) in enumerate(zip(P, tree.query_ball_point(P, EDGE_RADIUS))):
        out[i] = np.median(E[idx]) if idx else E[tree.query(p)[1]]
    return out * 1000.0


def detector_points(points_canonical: np.ndarray, V: np.ndarray, F: np.ndarray) -> dict:
    """Name -> :class:`DetectorPoint` for every :data:`MEDIAPIPE_INDEX` landmark.

    ``points_canonical``: (468, 3) Face Mesh points on the mesh (NaN off it); ``V``, ``F``:
    the head in the canonical frame (metres at template scale)."""
    P = np.asarray(points_canonical, np.float64)
    raw = {k: P[i] for k, i in MEDIAPIPE_INDEX.items()}
    want, asym = {}, {}
    for k, p in raw.items():
        q = raw[PAIRS[k]] * _MIRROR if k in PAIRS else p * _MIRROR
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            continue
        want[k] = 0.5 * (p + q)
        asym[k] = float(np.linalg.norm(p - q) * 1000.0)
    out = {k: DetectorPoint(np.full(3, np.nan), math.inf) for k in raw}
    if want:
        names = list(want)
        cal = [k for k in names if detector_offset(k) is not None]
        Q = np.array([want[k] for k in names] + [want[k] - detector_offset(k) for k in cal])
        _, _, C, _ = closest_on_mesh(V, F, Q)
        C = np.asarray(C, np.float64)
        Cc = dict(zip(cal, C[len(names):]))
        samples = _depth_samples(V, F)
        for k, c in zip(names, C[:len(names)]):
            out[k] = DetectorPoint(c, asym[k], front_depth_mm(V, F, c, samples=samples),
                                   Cc.get(k))
    return out


def _depth_samples(V, F) -> np.ndarray:
    """The vertices and triangle centroids :func:`front_depth_mm` looks at."""
    V = np.asarray(V, np.float64)
    return np.concatenate([V, V[np.asarray(F, np.int64)].mean(axis=1)])


def front_depth_mm(V: np.ndarray, F: np.ndarray, p: np.ndarray, *, samples=None) -> float:
    """Depth (template-scale mm) of surface point ``p`` behind the surface around it seen
    from in front of the face: the largest canonical X of the vertices and triangle
    centroids within :data:`DEPTH_RADIUS` of it across the view (in Y, Z), less its own X.
    A point on the skin scores a few mm at most (a fold); one carried through an open eye
    or mouth onto the socket or the mouth's inside scores the depth of that hole.
    ``samples``: :func:`_depth_samples` of the mesh, when asking for many points."""
    P = _depth_samples(V, F) if samples is None else samples
    near = np.linalg.norm(P[:, 1:] - np.asarray(p, np.float64)[1:], axis=1) <= DEPTH_RADIUS
    if not near.any():
        return 0.0
    return max(0.0, (float(P[near, 0].max()) - float(p[0])) * 1000.0)


#: the neighbourhood of :func:`front_depth_mm` (canonical m)
DEPTH_RADIUS = 0.005


def reconcile(rule: dict, detector: dict, face_evidence: float, *, agree_mm: dict = AGREE_MM,
              mesh=None):
    """The rules' landmarks with the detector's where they disagree, fused with its
    calibrated points where they agree (module rules 2-5).

    Parameters
    ----------
    rule : dict
        Name -> :class:`tasks.target.landmarks.core.Landmark` (canonical frame).
    detector : dict
        :func:`detector_points`.
    face_evidence : float
        The face prior's score of the frame.
    mesh : (V, F), optional
        The head (canonical frame), which fusion needs: the edge length around a corner
        decides whether it is fused, and a fused corner goes to the closest point on it.
        Without it nothing is fused.

    Returns
    -------
    landmarks : dict
        Name -> Landmark, the same names and order as ``rule``.
    agreement : dict
        Name -> ``{"distance_mm", "agrees", "source", "asymmetry_mm"}`` for the landmarks
        the detector has (``distance_mm`` None where its point is off the mesh; ``source``
        "rule", "detector" or "fused", with ``detector_weight`` for a fused one).
    """
    dist = {}
    for k, d in detector.items():
        if k in rule and np.isfinite(d.position).all():
            dist[k] = float(np.linalg.norm(np.asarray(rule[k].position) - d.position) * 1000.0)
    bad = [k for k, x in dist.items() if x > agree_mm[k]]
    may_replace = face_evidence >= FACE_MIN and len(bad) <= MAX_REPLACED * max(len(dist), 1)
    out = dict(rule)
    agreement = {}
    fused = {}
    coarse = {}
    if mesh is not None:
        cand = [k for k in detector if k in rule and detector_weight(k) > 0.0]
        if cand:
            h = local_edge_mm(mesh[0], mesh[1], np.array([rule[k].position for k in cand]))
            coarse = {k: float(x) for k, x in zip(cand, h)}
    for k, d in detector.items():
        if k not in rule:
            continue
        x = dist.get(k)
        agrees = x is not None and x <= agree_mm[k]
        sure = (x is not None and face_evidence >= FACE_MIN and d.asymmetry_mm <= agree_mm[k]
                and d.depth_mm <= MAX_DEPTH_MM)
        # the detector's convention is corrected only where the mesh is coarse (rule 4)
        calibrate = d.calibrated is not None and coarse.get(k, 0.0) > FUSE_MIN_EDGE_MM
        cal = d.calibrated if calibrate else d.position
        source = "rule"
        lm = rule[k]
        if agrees:
            w = detector_weight(k)
            if sure and w > 0.0 and calibrate:
                fused[k] = (1.0 - w) * np.asarray(lm.position, np.float64) + w * d.calibrated
                out[k] = dataclasses.replace(
                    lm, position=fused[k], vertex=-1,
                    rule=f"{lm.rule}; fused with the face detector's calibrated point "
                         f"(Face Mesh point {MEDIAPIPE_INDEX[k]}, weight {w:.2f}: edges of "
                         f"{coarse[k]:.1f} mm around it)")
                source = "fused"
        elif sure and may_replace and k in PAIRS:
            out[k] = dataclasses.replace(
                lm, position=np.asarray(cal, np.float64).copy(), vertex=-1,
                confidence=DETECTOR_CONFIDENCE,
                rule=f"face detector (Face Mesh point {MEDIAPIPE_INDEX[k]}, mirror-averaged"
                     f"{', calibrated' if calibrate else ''}): "
                     f"the rule's point was {x:.1f} mm away ({lm.rule})")
            source = "detector"
        else:
            out[k] = dataclasses.replace(lm, confidence=min(lm.confidence, DISAGREE_CONFIDENCE))
        agreement[k] = {"distance_mm": None if x is None else round(x, 2), "agrees": bool(agrees),
                        "source": source,
                        "asymmetry_mm": None if not math.isfinite(d.asymmetry_mm) else round(d.asymmetry_mm, 2),
                        "depth_mm": round(d.depth_mm, 2)}
        if source == "fused":
            agreement[k]["detector_weight"] = detector_weight(k)
            agreement[k]["edge_mm"] = round(coarse[k], 2)
    if fused and mesh is not None:
        names = list(fused)
        _, _, C, _ = closest_on_mesh(mesh[0], mesh[1], np.array([fused[k] for k in names]))
        for k, c in zip(names, np.asarray(C, np.float64)):
            out[k] = dataclasses.replace(out[k], position=c)
    return {k: out[k] for k in rule}, agreement


def detect_with_detector(V: np.ndarray, F: np.ndarray, points_canonical: np.ndarray | None,
                         face_evidence: float, **rules):
    """The rules' landmarks with the detector's check and replacements, as the landmarks
    step publishes them: the detector's nose points seed the profile rule when the frame
    shows a clear face, then :func:`reconcile`.

    ``V``, ``F``: the head in the canonical frame; ``points_canonical``: the face prior's
    (468, 3) points there, or None for the rules alone; ``rules``: the other arguments of
    :func:`tasks.target.landmarks.core.detect_landmarks`. Returns ``(landmarks, rule_landmarks,
    agreement)`` (``agreement`` None without the detector)."""
    from anatomorph.tasks.target.landmarks.core import detect_landmarks

    if points_canonical is None:
        lm = detect_landmarks(V, F, **rules)
        return lm, lm, None
    det = detector_points(points_canonical, V, F)
    seeds = {k: det[k].position for k in NOSE_SEEDS} if face_evidence >= FACE_MIN else None
    rule = detect_landmarks(V, F, seeds=seeds, **rules)
    lm, agreement = reconcile(rule, det, face_evidence, mesh=(V, F))
    return lm, rule, agreement
