"""Cranium and jaw fitted inside the template skin (paper §3).

Pure core: arrays in, arrays out.

Source frame
------------
myo-sim ``hat_skull.stl`` / ``hat_jaw.stl`` are in **metres**, OpenSim/MuJoCo body axes:
**+X forward (anterior), +Y up, +Z lateral**, mid-sagittal plane Z = 0, the skull far
above the origin (the head sits on a standing body). So the axes already agree with the canonical frame; the rough map is a similarity
``canonical = s * R @ p + t`` with ``R`` close to the identity, fitted (Umeyama, least
squares) from the bone landmark vertices to their tissue-depth targets (the step's
report, ``rough``, gives it). The STLs are triangle soups (every triangle has its
own three vertices): :func:`prepare_bone` welds identical positions (index map kept)
and keeps the largest connected part (the skull file also holds tiny slivers on the
mid-plane). The welded skull is not watertight (open and non-manifold edges), so
inside/outside always comes from generalized winding numbers, never from parity.

Pipeline (:func:`fit_bones`)
----------------------------
1. Similarity from the bone landmarks to ``skin point - depth * outward skin normal``.
2. Thin-plate spline (scipy ``RBFInterpolator``, ``thin_plate_spline``, degree-1
   polynomial) of the displacement from the bone landmarks to those targets, applied to
   every skull and jaw vertex; the same warp carries "dental" pairs (skull incisors and
   molars to the HM08 teeth) so the teeth sit in the mouth.
3. Refinement: measure the achieved depth (distance from the skin point to the nearest
   point of the bone surface), move each target along the normal by the error, re-warp
   (``n_refine`` times). Then ``n_outer`` full rounds of steps 4-5, each correcting the
   targets by the error measured on the clipped, extracted bone: the clip removes warped
   bone that lies in the mouth bag or too near the skin, so the warp's own measure can
   sit on bone that is gone (the mid-philtrum, the zygomatic arch).
4. Symmetric signed distance: a grid with a node plane exactly at Z = 0 and Z nodes
   symmetric about it; bone SDF (sign by winding number, exact distance in a band)
   clipped by the constraints (inside the skin by ``margin``, outside the eyeballs by
   ``eye_margin``, jaw at least ``gap`` from the cranium), averaged with its mirror.
5. Marching cubes on the Z >= 0 half; quadric decimation of the half with its Z = 0
   boundary locked; mirror and weld the seam: exactly symmetric, watertight, outward;
   crumbs under 1 % of the faces dropped.
6. Jaw joint: condyle tops (highest points of the back third of each ramus), axis
   through them (parallel to Z by construction), opening range.

Modules: :mod:`.meshtools` (welding, capping, warps), :mod:`.sdf` (symmetric grids and
extraction), :mod:`.mouth` (mouth bag, teeth on the gums); :func:`fit_bones` here runs
the pipeline as named stages.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import edges as _edges  # noqa: F401  (re-exported)
from anatomorph.tasks.geometry import signed_volume, vertex_normals  # noqa: F401
from anatomorph.tasks.geometry import winding_number as _winding  # noqa: F401
from anatomorph.tasks.template.bones.meshtools import (  # noqa: F401  (re-exported)
    _canon_faces, cap_boundaries, edge_counts, is_watertight, mirror_error, outer_faces,
    prepare_bone, similarity_fit, tps_warp)
from anatomorph.tasks.template.bones.mouth import (  # noqa: F401  (re-exported)
    BagResult, _apply_column_map, _column_map, _crossed_faces, _interp, _sample_tris,
    _segment_hits, adapt_mouth_bag, clip_teeth, mouth_bag_faces, surface_crossings,
    teeth_root_gap)
from anatomorph.tasks.template.bones.sdf import (  # noqa: F401  (re-exported)
    SymGrid, _boundary_vertices, _decimate_half, _dist, _drop_small_parts, _half_mc,
    measure_depths, mesh_sdf, symmetric_extract, symmetric_grid)


__all__ = [
    "prepare_bone", "similarity_fit", "tps_warp", "vertex_normals", "cap_boundaries",
    "SymGrid", "symmetric_grid", "mesh_sdf", "symmetric_extract", "edge_counts",
    "is_watertight", "mirror_error", "condyle_axis", "BonesResult", "fit_bones",
    "measure_depths", "outer_faces", "mouth_bag_faces", "adapt_mouth_bag", "BagResult",
    "surface_crossings", "clip_teeth",
]



# ------------------------------------------------------------------ joint

def condyle_axis(V, *, back_frac: float = 0.3):
    """Condyle tops of a symmetric jaw and the hinge axis through them.

    The condyle top on each side is the highest vertex among those in the back
    ``back_frac`` of the jaw's X extent on that side (the coronoid process is further
    forward). The left one is the exact mirror of the right one.

    Returns
    -------
    right, left : (3,) float64
    """
    x0, x1 = V[:, 0].min(), V[:, 0].max()
    sel = np.flatnonzero((V[:, 2] > 0) & (V[:, 0] <= x0 + back_frac * (x1 - x0)))
    if len(sel) == 0:
        raise MeshError("jaw has no vertices in the back of its right half")
    r = V[sel[np.argmax(V[sel, 1])]].copy()
    return r, r * np.array([1.0, 1.0, -1.0])


# ------------------------------------------------------------------ fit

@dataclass
class BonesResult:
    """Output of :func:`fit_bones`.

    Attributes
    ----------
    V_cranium, V_jaw : (n, 3) float64
    F_cranium, F_jaw : (m, 3) int64
    condyle_right, condyle_left : (3,) float64
    depth_target_mm, depth_achieved_mm : (k,) float64  (per tissue-depth landmark)
    report : dict
    """

    V_cranium: np.ndarray
    F_cranium: np.ndarray
    V_jaw: np.ndarray
    F_jaw: np.ndarray
    condyle_right: np.ndarray
    condyle_left: np.ndarray
    depth_target_mm: np.ndarray
    depth_achieved_mm: np.ndarray
    report: dict = field(default_factory=dict)



def _mirror_pairs(P, tol):
    """Index of the mirror (about Z = 0) of every point of P, or -1."""
    from scipy.spatial import cKDTree

    d, j = cKDTree(P).query(P * np.array([1.0, 1.0, -1.0]))
    return np.where(d <= tol, j, -1)



@dataclass(frozen=True)
class BonesOptions:
    """The keyword parameters of :func:`fit_bones` that tune the clip and the extraction
    (documented there)."""

    eye_radius: float = 0.0
    grid_h: float = 0.001
    margin: float = 0.002
    eye_margin: float = 0.001
    gap: float = 0.002
    inner_margin: float = 0.001
    n_refine: int = 6
    n_outer: int = 2
    cranium_faces: int = 40000
    jaw_faces: int = 16000


@dataclass
class _DepthPairs:
    """The tissue-depth landmarks and the warp pairs, checked: skin points and outward
    normals, table depths, the bone vertex of each landmark and the dental pairs (source
    frame), which landmarks are warp pairs (``wt``) and which are measured to the teeth
    too (``tt``)."""

    skin_pts: np.ndarray
    skin_nrm: np.ndarray
    depth_m: np.ndarray
    parts: list
    facesP: list
    src0: np.ndarray
    dsrc: np.ndarray
    ddst: np.ndarray
    wt: np.ndarray
    tt: np.ndarray
    teeth: list


class _Warp:
    """The bones mapped by the rough similarity, warped (thin-plate spline) so that the
    bone landmarks land at ``skin point - depth * normal`` for the current depths."""

    def __init__(self, dp: _DepthPairs):
        self.dp = dp
        src_all = np.concatenate([dp.src0[dp.wt], dp.dsrc])
        # 1. rough similarity
        tgt = dp.skin_pts - dp.depth_m[:, None] * dp.skin_nrm
        s, R, t = similarity_fit(src_all, np.concatenate([tgt[dp.wt], dp.ddst]))
        sim = lambda X: s * X @ R.T + t  # noqa: E731
        self.s, self.R, self.t = s, R, t
        self.P0 = [sim(dp.parts[0]), sim(dp.parts[1])]
        self.src = sim(src_all)

    def __call__(self, d_eff):
        dp = self.dp
        dst = np.concatenate([(dp.skin_pts - d_eff[:, None] * dp.skin_nrm)[dp.wt], dp.ddst])
        return [tps_warp(self.src, dst, X) for X in self.P0]


def fit_bones(skin_V, skin_F, skull_V, skull_F, jaw_V, jaw_F, *,
              skin_pts, skin_nrm, depth_m, bone_part, bone_vid,
              dental_src_part=None, dental_src_vid=None, dental_dst=None,
              warp_target=None, to_teeth=None, teeth=(),
              eye_centres=None, eye_radius: float = 0.0,
              grid_h: float = 0.001, margin: float = 0.002, eye_margin: float = 0.001,
              gap: float = 0.002, inner_margin: float = 0.001, n_refine: int = 6, n_outer: int = 2,
              cranium_faces: int = 40000, jaw_faces: int = 16000,
              is_outer=None, progress=None) -> BonesResult:
    """Warp, refine, constrain and symmetrize the skull and jaw into a skin.

    Parameters
    ----------
    skin_V : (n, 3) float64, skin_F : (m, 3) int64
        The template skin, canonical frame (metres), exactly symmetric about Z = 0,
        outward; may have open boundaries (the neck cut), which are capped here.
    skull_V, skull_F, jaw_V, jaw_F
        Bone meshes from :func:`prepare_bone` (source frame).
    skin_pts : (k, 3) float64
        Skin point of each tissue-depth landmark (mirror pairs exactly mirrored).
    skin_nrm : (k, 3) float64
        Outward unit skin normal there.
    depth_m : (k,) float64
        Target soft-tissue depth (metres).
    bone_part : (k,) int64
        0 = landmark on the skull, 1 = on the jaw.
    bone_vid : (k,) int64
        Bone vertex of each landmark (index into skull_V or jaw_V).
    dental_src_part, dental_src_vid : (d,) int64, dental_dst : (d, 3) float64, optional
        Extra warp pairs (bone vertex -> canonical point), e.g. incisors to HM08 teeth.
    warp_target : (k,) bool, optional
        Landmarks whose bone vertex is a warp pair (default all). A landmark that is not
        is only measured: e.g. the lip margins, whose bone vertex (the alveolar crest) is
        placed by the dental pairs; as a warp pair too it would squeeze the incisors
        between two targets and fold the maxilla.
    to_teeth : (k,) bool, optional
        Landmarks whose achieved depth is measured to the nearest hard tissue, bone or
        ``teeth`` (a list of ``(V, F)``), not to bone alone: the lip margins, where the
        published depth ends on the incisors' labial surface (default none). The warp's
        own corrections always aim the bone at the table depth.
    eye_centres : (2, 3) float64, optional
        Eyeball centres; bone is kept ``eye_radius + eye_margin`` away from them.
    grid_h : float
        Grid spacing (m) of the signed-distance symmetrization.
    margin : float
        Minimum bone-to-outer-skin clearance (m).
    inner_margin : float
        Minimum clearance (m) from the skin's inner pockets (mouth bag, eye pockets,
        nostrils; faces that do not see the outside, :func:`outer_faces`): HM08's mouth
        bag fills the whole oral cavity, so the maxilla and mandible have to hug it. The clip uses ``margin + 0.5 * grid_h``
        so marching-cubes and decimation error stay on the safe side.
    gap : float
        Minimum jaw-to-cranium clearance (m).
    n_refine, n_outer : int
        Target-correction iterations before symmetrization, and full re-runs after.
    cranium_faces, jaw_faces : int
        Face budgets after decimation (0: no decimation).
    progress : callable(frac, msg), optional
    """
    opt = BonesOptions(eye_radius=eye_radius, grid_h=grid_h, margin=margin,
                       eye_margin=eye_margin, gap=gap, inner_margin=inner_margin,
                       n_refine=n_refine, n_outer=n_outer, cranium_faces=cranium_faces,
                       jaw_faces=jaw_faces)
    say = progress or (lambda f, m: None)
    skin_V = np.asarray(skin_V, np.float64)
    skin_F = np.asarray(skin_F, np.int64)
    dp = _depth_pairs(skull_V, skull_F, jaw_V, jaw_F, skin_pts, skin_nrm, depth_m, bone_part,
                      bone_vid, dental_src_part, dental_src_vid, dental_dst, warp_target,
                      to_teeth, teeth)
    # 1. rough similarity
    warp = _Warp(dp)
    # 2-3. TPS + target correction on the raw warped meshes
    d_eff, hist, ach_warp = _refine_warp(warp, dp, opt.n_refine)
    say(0.2, f"warp: max depth error {hist[-1] * 1e3:.2f} mm after {opt.n_refine} corrections")
    # 4-5. constraints on a symmetric grid, extraction; rounds correcting the targets
    cap_V, cap_F = cap_boundaries(skin_V, skin_F)
    is_outer = outer_faces(skin_V, skin_F) if is_outer is None else np.asarray(is_outer, bool)
    margin_clip = opt.margin + 0.5 * opt.grid_h
    ec = _mirrored_eye_centres(eye_centres)
    out = None
    for outer in range(max(opt.n_outer, 0) + 1):
        W = warp(d_eff)
        grid, phiC, phiJ = _clipped_bone_sdfs(W, dp.facesP, skin_V, skin_F, cap_V, cap_F,
                                              is_outer, ec, margin_clip, opt)
        say(0.5 + 0.4 * outer / (opt.n_outer + 1), f"grid {grid.shape}, extracting")
        Vc, Fc = symmetric_extract(phiC, grid, target_faces=opt.cranium_faces)
        Vj, Fj = symmetric_extract(phiJ, grid, target_faces=opt.jaw_faces)
        ach = _measure_hard_tissue(dp, [(Vc, Fc), (Vj, Fj)])
        err = ach - dp.depth_m
        out = (Vc, Fc, Vj, Fj, ach, grid)
        if outer < opt.n_outer:
            d_eff = d_eff - err
    Vc, Fc, Vj, Fj, ach, grid = out
    # 6. jaw joint
    cr, cl = condyle_axis(Vj)
    report = {
        "rough": {"scale": warp.s, "R": warp.R.tolist(), "t": warp.t.tolist()},
        "warp_max_depth_error_mm": [h * 1e3 for h in hist],
        "warp_depths_mm": (ach_warp * 1e3).tolist(),
        "grid": {"h": grid.h, "shape": list(grid.shape)},
        "margin_clip_m": margin_clip,
    }
    return BonesResult(Vc, Fc, Vj, Fj, cr, cl, dp.depth_m * 1e3, ach * 1e3, report)


# ------------------------------------------------------------------ stages of fit_bones
def _depth_pairs(skull_V, skull_F, jaw_V, jaw_F, skin_pts, skin_nrm, depth_m, bone_part,
                 bone_vid, dental_src_part, dental_src_vid, dental_dst, warp_target, to_teeth,
                 teeth) -> _DepthPairs:
    """The landmark arrays as float64 / int64, checked (one row per landmark, at least
    four, bone vertex ids in range); MeshError otherwise."""
    skin_pts = np.asarray(skin_pts, np.float64)
    skin_nrm = np.asarray(skin_nrm, np.float64)
    depth_m = np.asarray(depth_m, np.float64)
    bone_part = np.asarray(bone_part, np.int64)
    bone_vid = np.asarray(bone_vid, np.int64)
    k = len(skin_pts)
    if not (skin_nrm.shape == skin_pts.shape == (k, 3) and depth_m.shape == bone_part.shape
            == bone_vid.shape == (k,)):
        raise MeshError("tissue-depth arrays must all have one row per landmark")
    if k < 4:
        raise MeshError("need at least 4 tissue-depth landmarks")
    parts = [np.asarray(skull_V, np.float64), np.asarray(jaw_V, np.float64)]
    facesP = [np.asarray(skull_F, np.int64), np.asarray(jaw_F, np.int64)]
    for p in (0, 1):
        sel = bone_vid[bone_part == p]
        if len(sel) and (sel.min() < 0 or sel.max() >= len(parts[p])):
            raise MeshError("a tissue-depth bone vertex id is out of range")
    src0 = np.stack([parts[p][v] for p, v in zip(bone_part, bone_vid)])
    if dental_dst is not None and len(dental_dst):
        dsrc = np.stack([parts[p][v] for p, v in zip(dental_src_part, dental_src_vid)])
        ddst = np.asarray(dental_dst, np.float64)
    else:
        dsrc, ddst = np.zeros((0, 3)), np.zeros((0, 3))
    wt = np.ones(k, bool) if warp_target is None else np.asarray(warp_target, bool)
    tt = np.zeros(k, bool) if to_teeth is None else np.asarray(to_teeth, bool)
    if wt.shape != (k,) or tt.shape != (k,):
        raise MeshError("warp_target / to_teeth must have one entry per landmark")
    teeth = [(np.asarray(V, np.float64), np.asarray(F, np.int64)) for V, F in teeth]
    return _DepthPairs(skin_pts=skin_pts, skin_nrm=skin_nrm, depth_m=depth_m, parts=parts,
                       facesP=facesP, src0=src0, dsrc=dsrc, ddst=ddst, wt=wt, tt=tt,
                       teeth=teeth)


def _measure_hard_tissue(dp: _DepthPairs, meshes):
    """Achieved depths to ``meshes``; the ``to_teeth`` landmarks to the teeth too."""
    d = measure_depths(dp.skin_pts, meshes)
    if dp.tt.any() and dp.teeth:
        d[dp.tt] = np.minimum(d[dp.tt], measure_depths(dp.skin_pts[dp.tt], dp.teeth))
    return d


def _refine_warp(warp: _Warp, dp: _DepthPairs, n_refine):
    """Steps 2-3: warp, measure the achieved depth on the raw warped bone, move each target
    by the error, ``n_refine`` times. The warp moves bone only, so the bone is aimed at the
    table depth (the teeth do not move). Returns ``(depths to warp to, max error per pass,
    achieved depths of the last pass)``."""
    d_eff = dp.depth_m.copy()
    hist = []
    for it in range(max(n_refine, 0) + 1):
        W = warp(d_eff)
        ach = measure_depths(dp.skin_pts, [(W[0], dp.facesP[0]), (W[1], dp.facesP[1])])
        hist.append(float(np.abs(ach - dp.depth_m)[dp.wt].max()))
        if it < n_refine:
            d_eff = d_eff + (dp.depth_m - ach)
    return d_eff, hist, ach


def _mirrored_eye_centres(eye_centres):
    """The eyeball centres as an exact mirror pair (right one mirrored), or None."""
    if eye_centres is None:
        return None
    ec = np.asarray(eye_centres, np.float64).copy()
    r = ec[np.argmax(ec[:, 2])].copy()
    return np.stack([r * np.array([1.0, 1.0, -1.0]), r])


def _clipped_bone_sdfs(W, facesP, skin_V, skin_F, cap_V, cap_F, is_outer, ec, margin_clip,
                       opt: BonesOptions):
    """Step 4: the symmetric grid around the warped bones and their signed distances,
    clipped by the constraints (inside the capped skin clear of its pockets by
    ``inner_margin``, clear of the outer skin by ``margin_clip``, of the eyeballs by
    ``eye_radius + eye_margin``, the jaw of the cranium by ``gap``; each plus half a cell
    so extraction error stays on the safe side), averaged with their mirrors. Returns
    ``(grid, phi cranium, phi jaw)``."""
    grid_h = opt.grid_h
    lo = np.minimum(W[0].min(0), W[1].min(0))
    hi = np.maximum(W[0].max(0), W[1].max(0))
    grid = symmetric_grid(lo, hi, grid_h, pad=3 * grid_h + 0.001)
    phiC = mesh_sdf(W[0], facesP[0], grid)
    phiJ = mesh_sdf(W[1], facesP[1], grid)
    near = (np.minimum(phiC, phiJ) < 3 * grid_h)
    # skin: positive outside; exact where bone is near
    phiS = mesh_sdf(cap_V, cap_F, grid, exact_mask=near)
    cons = opt.inner_margin + 0.5 * grid_h + phiS  # must be <= 0: inside, clear of pockets
    d_out = np.full(grid.shape, np.inf)
    Pn = grid.points(near)
    d_out[near] = _dist(skin_V, skin_F[is_outer], Pn)
    cons = np.maximum(cons, margin_clip - d_out)  # clear of the outer skin by margin
    if ec is not None:
        G = grid.points().reshape(grid.shape + (3,))
        for c in ec:
            cons = np.maximum(cons, opt.eye_radius + opt.eye_margin + 0.5 * grid_h
                              - np.linalg.norm(G - c, axis=-1))
    cons = np.maximum(cons, cons[:, :, ::-1])  # exactly symmetric and conservative
    phiC = np.maximum(phiC, cons)
    phiC = 0.5 * (phiC + phiC[:, :, ::-1])
    phiJ = np.maximum(phiJ, cons)
    phiJ = np.maximum(phiJ, opt.gap + 0.5 * grid_h - phiC)
    phiJ = 0.5 * (phiJ + phiJ[:, :, ::-1])
    return grid, phiC, phiJ
