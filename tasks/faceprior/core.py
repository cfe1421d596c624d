"""A learned face prior used through renders: is there a face in a candidate canonical
frame of a head mesh, and where do its landmarks fall on the mesh?

Pure core: arrays in, arrays out. The TFLite interpreters are passed in
(:func:`tasks.faceprior.models.load_models` loads them); nothing here reads files.

Method
------
1. The mesh is mapped into the candidate canonical frame (``T_target_to_canonical``) and
   rendered orthographically (:mod:`tasks.faceprior.render`) from the front (or a yaw
   view), the window fitted to the head, at the detector's 128 x 128.
2. **Detection**: BlazeFace short range (MediaPipe ``face_detection_short_range``). Its 896
   SSD anchors are those of MediaPipe's ``SsdAnchorsCalculator`` with the face detection
   graph's options (4 layers, strides 8/16/16/16, fixed anchor size, one aspect ratio plus
   the interpolated one, offset 0.5). The regressors are decoded as MediaPipe does (centre
   x, y, width, height and 6 key points, scaled by 128 and offset by the anchor centre),
   scores are sigmoids of the logits clipped to +-100, and overlapping boxes are merged by
   MediaPipe's weighted non-maximum suppression (IoU 0.3). The best detection is used
   whatever its score (its score is reported), so a weak face still gets a landmark
   check; callers decide on thresholds.
3. **Region of interest** as MediaPipe's face landmark graph builds it from a detection:
   the box centre, rotated so the two eye key points are level, square of 1.5 times the
   box's longer side. Instead of warping the image, the region is rendered again at the
   landmark model's 192 x 192 (the renderer is exact at any window and roll), so the
   second render's buffers carry the landmarks straight back to the mesh.
4. **Landmarks**: the 468-point Face Mesh (``face_landmark``); its face-presence logit's
   sigmoid is the face score. The 2-D landmarks are carried back to the mesh through the
   crop's raster (:func:`tasks.faceprior.render.unproject`, which steps over slits such
   as open eyes and lips).
5. **Frame evidence** (:attr:`FacePrior.score`): face score times detection score. The
   crop-only Face Mesh also accepts upside-down faces and ears; the detector, which sees
   the whole head, does not score them like an upright face.

Both networks take RGB; the grey render is repeated in the three channels.

:data:`MEDIAPIPE_INDEX` maps the project's landmark names to Face Mesh indices (see its
comment for how each was chosen).
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.faceprior import render as rnd
from anatomorph.tasks.geometry import apply_transform as _apply_transform

__all__ = [
    "MEDIAPIPE_INDEX",
    "crop_arrays",
    "crop_from_arrays",
    "Detection",
    "FacePrior",
    "ssd_anchors",
    "decode_detections",
    "weighted_nms",
    "detect_faces",
    "run_landmarks",
    "crop_view",
    "face_prior",
    "apply_transform",
    "AGREE_MM",
]

DET_SIZE = 128
LMK_SIZE = 192
N_LANDMARKS = 468
SCORE_CLIP = 100.0
NMS_IOU = 0.3
ROI_SCALE = 1.5

#: Face Mesh index of each project landmark (left/right = the subject's own; Face Mesh
#: index 33 is the subject's right outer eye corner, on the image's left in a frontal
#: view). The usual indices of the Face Mesh topology; where several are in use (nose
#: tip 1/4, subnasale 2/94, bridge 6/168/197, alar base 48/64/98/129, chin 152/175/199),
#: the one nearest the ground truth of real and generated heads is kept
#: (bench/faceprior.py --candidates): e.g. the chin is 175 rather than 152 (the menton,
#: under the chin), the nose tip 4 rather than 1.
MEDIAPIPE_INDEX = {
    "eye_outer_right": 33,
    "eye_inner_right": 133,
    "eye_inner_left": 362,
    "eye_outer_left": 263,
    "nose_bridge": 168,
    "nose_tip": 4,
    "subnasale": 2,
    "alar_right": 98,
    "alar_left": 327,
    "mouth_corner_right": 61,
    "mouth_corner_left": 291,
    "upper_lip": 13,
    "lower_lip": 14,
    "chin": 175,
}


#: a landmark agrees with the detector within this distance (template-scale mm): the 95th
#: percentile of the rule-detector distance of rule landmarks within 6 mm of the truth on
#: right frames is 4.5-7 mm for most landmarks (bench/frames.py); the bridge (the
#: detector's point sits higher on the nose: p95 9.2, max 10.1) and the alar base (p95
#: 10.1, max 12.4) get more room, the chin (p95 10.3) too. With these, 46 of 48 rule
#: landmarks more than 10 mm off (on another feature) disagree, and 11 of 543 within
#: 6 mm do; the two missed and most false ones are outer eye corners, which the detector
#: itself misses by 15-20 mm on a few heads.
AGREE_MM = {name: 8.0 for name in MEDIAPIPE_INDEX} | {"nose_bridge": 11.0, "alar_left": 12.0,
                                                     "alar_right": 12.0, "chin": 12.0}


@dataclasses.dataclass(frozen=True)
class Detection:
    """One face detection in the detector image.

    Attributes
    ----------
    score : float
        Sigmoid of the detector's logit.
    box : (4,) float64
        Centre x, centre y, width, height, as fractions of the image size.
    keypoints : (6, 2) float64
        Right eye, left eye, nose tip, mouth centre, right ear tragion, left ear tragion
        (the subject's right/left), fractions of the image size, y down.
    """

    score: float
    box: np.ndarray
    keypoints: np.ndarray


def crop_arrays(prior: "FacePrior") -> dict[str, np.ndarray]:
    """The landmark model's crop of a face prior's answer, its view and the detector's 2D
    points, as arrays for an NPZ artifact (read back by :func:`crop_from_arrays`): what a
    picture of the check needs, without re-running the models."""
    v = prior.crop_view
    return {"crop": np.asarray(prior.crop, np.uint8), "landmarks_2d": np.asarray(prior.landmarks_2d, np.float64),
            "view_R": np.asarray(v.R, np.float64), "view_center": np.asarray(v.center, np.float64),
            "view_half": np.array([v.half], np.float64), "view_size": np.array([v.size], np.int64)}


def crop_from_arrays(A: dict) -> SimpleNamespace:
    """``crop``, ``crop_view`` and ``landmarks_2d`` back from :func:`crop_arrays`."""
    view = rnd.View(R=np.asarray(A["view_R"]), center=np.asarray(A["view_center"]),
                    half=float(np.asarray(A["view_half"]).reshape(-1)[0]),
                    size=int(np.asarray(A["view_size"]).reshape(-1)[0]))
    return SimpleNamespace(crop=np.asarray(A["crop"]), crop_view=view, landmarks_2d=np.asarray(A["landmarks_2d"]))


@dataclasses.dataclass(frozen=True)
class FacePrior:
    """The face prior's answer for one candidate frame and view.

    Attributes
    ----------
    face_score : float
        Face Mesh presence probability on the region of interest.
    detection_score : float
        Score of the best BlazeFace detection (0 when none decodes).
    detection : Detection or None
    landmarks_2d : (468, 2) float64
        Face Mesh landmarks in the crop image (continuous pixels, y down).
    points_canonical : (468, 3) float64
        Their back-projection onto the mesh, candidate canonical frame (NaN off the mesh).
    points : (468, 3) float64
        The same surface points in the input frame.
    face_ids : (468,) int64
        Mesh face under each landmark (-1 off the mesh).
    bary : (468, 3) float64
        Barycentric coordinates in that face.
    image : (128, 128) uint8
        The detector's render.
    crop : (192, 192) uint8
        The landmark model's render.
    view, crop_view : render.View
    """

    face_score: float
    detection_score: float
    detection: Detection | None
    landmarks_2d: np.ndarray
    points_canonical: np.ndarray
    points: np.ndarray
    face_ids: np.ndarray
    bary: np.ndarray
    image: np.ndarray
    crop: np.ndarray
    view: rnd.View
    crop_view: rnd.View

    @property
    def score(self) -> float:
        """Face score times detection score: the frame's face evidence.

        Face Mesh's presence alone also fires on an upside-down face and on an ear (it
        only sees a crop); BlazeFace sees the whole head and scores an upright frontal
        face well above those, so a frame needs both (bench/faceprior.py)."""
        return float(self.face_score * self.detection_score)

    def landmark(self, name: str) -> np.ndarray:
        """(3,) input-frame point of a project landmark (:data:`MEDIAPIPE_INDEX`)."""
        return self.points[MEDIAPIPE_INDEX[name]]


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(np.asarray(x, dtype=np.float64), -SCORE_CLIP, SCORE_CLIP)))


def ssd_anchors(*, input_size: int = DET_SIZE, strides=(8, 16, 16, 16), offset: float = 0.5,
                n_aspect: int = 1, interpolated: bool = True) -> np.ndarray:
    """(k, 2) anchor centres (x, y fractions) of MediaPipe's SSD anchor calculator with
    ``fixed_anchor_size`` (every anchor 1 x 1, so only centres matter).

    Consecutive layers with the same stride share one feature map; each cell gets
    ``n_aspect`` (+1 interpolated) anchors per layer, in MediaPipe's order (layer group,
    row, column, anchor). The face detection options give 16x16x2 + 8x8x6 = 896.
    """
    centres = []
    layer = 0
    n = len(strides)
    while layer < n:
        last = layer
        per_cell = 0
        while last < n and strides[last] == strides[layer]:
            per_cell += n_aspect + (1 if interpolated else 0)
            last += 1
        fm = int(math.ceil(input_size / strides[layer]))
        ys, xs = np.meshgrid((np.arange(fm) + offset) / fm, (np.arange(fm) + offset) / fm,
                             indexing="ij")
        cell = np.stack([xs.ravel(), ys.ravel()], axis=1)
        centres.append(np.repeat(cell, per_cell, axis=0))
        layer = last
    return np.concatenate(centres, axis=0)


def decode_detections(regressors: np.ndarray, logits: np.ndarray, anchors: np.ndarray, *,
                      input_size: int = DET_SIZE, min_score: float = 0.0):
    """Decode BlazeFace outputs as MediaPipe's TensorsToDetections does.

    Parameters
    ----------
    regressors : (k, 16) float
        Per anchor: centre x, centre y, width, height, then 6 (x, y) key points, in input
        pixels relative to the anchor centre.
    logits : (k,) float
    anchors : (k, 2) float64
        Anchor centres (:func:`ssd_anchors`).
    min_score : float
        Keep anchors scoring at least this.

    Returns
    -------
    boxes : (j, 4) float64
        Centre x, centre y, width, height (fractions of the image).
    keypoints : (j, 6, 2) float64
    scores : (j,) float64
    """
    reg = np.asarray(regressors, dtype=np.float64).reshape(len(anchors), -1)
    scores = _sigmoid(np.asarray(logits).reshape(-1))
    keep = scores >= min_score
    reg, a, scores = reg[keep], anchors[keep], scores[keep]
    boxes = np.empty((len(reg), 4))
    boxes[:, 0:2] = reg[:, 0:2] / input_size + a
    boxes[:, 2:4] = reg[:, 2:4] / input_size
    kp = reg[:, 4:16].reshape(-1, 6, 2) / input_size + a[:, None, :]
    return boxes, kp, scores


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    lo = np.maximum(box[:2] - box[2:] / 2, boxes[:, :2] - boxes[:, 2:] / 2)
    hi = np.minimum(box[:2] + box[2:] / 2, boxes[:, :2] + boxes[:, 2:] / 2)
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=1)
    union = np.prod(box[2:]) + np.prod(boxes[:, 2:], axis=1) - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def weighted_nms(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, *,
                 iou: float = NMS_IOU) -> list[Detection]:
    """MediaPipe's weighted non-maximum suppression: take the best remaining box, merge
    every remaining box overlapping it by more than ``iou`` into a score-weighted mean of
    their boxes and key points (the score stays the best one), repeat.

    Returns the detections, best first (ties broken by anchor order: stable sort).
    """
    order = np.argsort(-scores, kind="stable")
    remaining = order
    out: list[Detection] = []
    while len(remaining):
        best = remaining[0]
        ov = _iou(boxes[best], boxes[remaining])
        group = remaining[ov > iou]
        group = group if len(group) else remaining[:1]
        w = scores[group]
        box = (boxes[group] * w[:, None]).sum(axis=0) / w.sum()
        kp = (keypoints[group] * w[:, None, None]).sum(axis=0) / w.sum()
        out.append(Detection(score=float(scores[best]), box=box, keypoints=kp))
        remaining = remaining[~np.isin(remaining, group)]
    return out


def _rgb(image: np.ndarray, lo: float, hi: float) -> np.ndarray:
    g = image.astype(np.float32) / np.float32(255.0) * np.float32(hi - lo) + np.float32(lo)
    return np.ascontiguousarray(np.repeat(g[None, :, :, None], 3, axis=3))


def _invoke(interpreter, x: np.ndarray) -> list[np.ndarray]:
    interpreter.set_tensor(interpreter.get_input_details()[0]["index"], x)
    interpreter.invoke()
    return [np.array(interpreter.get_tensor(d["index"])) for d in interpreter.get_output_details()]


def _outputs_by_size(outs: list[np.ndarray], sizes: tuple[int, ...]) -> list[np.ndarray]:
    got = {}
    for o in outs:
        got[o.size] = o
    try:
        return [got[s] for s in sizes]
    except KeyError:
        raise MeshError(f"face prior: model outputs of sizes {sorted(got)} are not the "
                        f"expected {list(sizes)}") from None


def detect_faces(image: np.ndarray, detector, *, anchors: np.ndarray | None = None,
                 min_score: float = 0.0) -> list[Detection]:
    """BlazeFace detections in a (128, 128) uint8 grey image, best first.

    The image is scaled to [-1, 1] (MediaPipe's input range for this model). With the
    default ``min_score = 0`` every anchor takes part and the best detection is the most
    face-like place in the image, however weak.
    """
    image = np.asarray(image)
    if image.shape != (DET_SIZE, DET_SIZE):
        raise MeshError(f"face prior: detector image must be {DET_SIZE}x{DET_SIZE}, got "
                        f"{image.shape}")
    if anchors is None:
        anchors = ssd_anchors()
    outs = _invoke(detector, _rgb(image, -1.0, 1.0))
    reg, logit = _outputs_by_size(outs, (len(anchors) * 16, len(anchors)))
    boxes, kp, scores = decode_detections(reg, logit, anchors, min_score=min_score)
    return weighted_nms(boxes, kp, scores)


def run_landmarks(crop: np.ndarray, landmarker) -> tuple[np.ndarray, float]:
    """Face Mesh on a (192, 192) uint8 grey crop, scaled to [0, 1].

    Returns
    -------
    points : (468, 3) float64
        x, y in crop pixels (y down), z relative depth (pixels, smaller = nearer).
    presence : float
        Sigmoid of the face-presence logit.
    """
    crop = np.asarray(crop)
    if crop.shape != (LMK_SIZE, LMK_SIZE):
        raise MeshError(f"face prior: landmark crop must be {LMK_SIZE}x{LMK_SIZE}, got "
                        f"{crop.shape}")
    outs = _invoke(landmarker, _rgb(crop, 0.0, 1.0))
    pts, flag = _outputs_by_size(outs, (N_LANDMARKS * 3, 1))
    return pts.reshape(N_LANDMARKS, 3).astype(np.float64), float(_sigmoid(flag.reshape(())))


def crop_view(det: Detection, view: rnd.View, *, size: int = LMK_SIZE,
              scale: float = ROI_SCALE) -> rnd.View:
    """The landmark model's view of a detection: centred on the box, rolled so the two
    eye key points are level (right eye on the image's left), a square of ``scale`` times
    the box's longer side (MediaPipe's face-detection-to-ROI rule)."""
    centre_xy = det.box[:2] * view.size
    side = float(det.box[2:].max()) * view.size * scale * view.pixel  # metres
    uv = rnd.image_to_view(np.vstack([centre_xy, det.keypoints[:2] * view.size]), view)
    e = uv[2] - uv[1]  # right eye -> left eye, camera (right, up)
    phi = math.atan2(e[1], e[0]) if np.hypot(*e) > 0 else 0.0
    c, s = math.cos(phi), math.sin(phi)
    M = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    R = M @ view.R
    centre = M[:2, :2] @ uv[0]
    if not side > 0.0:
        raise MeshError("face prior: the detection has an empty box")
    return rnd.View(R=R, center=centre, half=0.5 * side, size=int(size))


def apply_transform(T: np.ndarray, V: np.ndarray) -> np.ndarray:
    """(n, 3) points mapped by a 4x4 affine transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise MeshError("face prior: the frame must be a finite 4x4 transform")
    return _apply_transform(T, V)


def face_prior(V: np.ndarray, F: np.ndarray, T_target_to_canonical: np.ndarray, models, *,
               yaw_deg: float = 0.0, pitch_deg: float = 0.0,
               supersample: tuple[int, int] = (2, 1),
               normals: np.ndarray | None = None) -> FacePrior:
    """Face score and back-projected Face Mesh landmarks of a mesh in a candidate frame.

    Parameters
    ----------
    V : (n, 3) float64
        Vertices in the input (target) frame.
    F : (m, 3) int64
    T_target_to_canonical : (4, 4) float64
        The candidate frame (a similarity: rotation, scale, offset).
    models : tasks.faceprior.models.Models
        Anything with ``detector`` and ``landmarker`` TFLite interpreters.
    yaw_deg, pitch_deg : float
        Camera swing from the frontal view (:func:`tasks.faceprior.render.camera`).
    supersample : (int, int)
        Anti-aliasing of the detector's and the crop's render (see
        :func:`tasks.faceprior.render.render`). 2x2 on the detector's small render keeps
        aliasing from making a face of a non-face (an animal's head scores higher
        without it); on the crop it changes the landmarks by far less than their error
        at several times the cost, so it is off there (bench/faceprior.py).
    normals : (n, 3) float64, optional
        Canonical-frame vertex normals, when evaluating many views of one frame.

    Returns
    -------
    FacePrior
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    Vc = apply_transform(T_target_to_canonical, V)
    if normals is None:
        normals = rnd.vertex_normals(Vc, F)
    R = rnd.camera(yaw_deg=yaw_deg, pitch_deg=pitch_deg)
    view = rnd.fit_view(Vc, R, size=DET_SIZE)
    ss_det, ss_crop = supersample
    image, _ = rnd.render(Vc, F, view, normals=normals, supersample=ss_det, buffers=False)
    dets = detect_faces(image, models.detector)
    if dets:
        det = dets[0]
        cview = crop_view(det, view)
    else:  # no anchor decoded at all: check the whole window
        det = None
        cview = dataclasses.replace(view, size=LMK_SIZE)
    crop, craster = rnd.render(Vc, F, cview, normals=normals, supersample=ss_crop)
    pts, presence = run_landmarks(crop, models.landmarker)
    Pc, fid, bary = rnd.unproject(pts[:, :2], craster, Vc, F)
    P = np.full_like(Pc, np.nan)
    hit = fid >= 0
    P[hit] = (bary[hit, :, None] * V[F[fid[hit]]]).sum(axis=1)
    return FacePrior(face_score=presence, detection_score=det.score if det else 0.0,
                     detection=det, landmarks_2d=pts[:, :2], points_canonical=Pc, points=P,
                     face_ids=fid, bary=bary, image=image, crop=crop, view=view,
                     crop_view=cview)
