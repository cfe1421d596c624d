"""Cached ``template_bones`` step: myo-sim cranium and jaw fitted inside the template skin
under the soft-tissue depths of ``templates/tissue_depths.json``."""

from __future__ import annotations

import math

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.heads import hm08
from anatomorph.tasks.sources import core as sources_core
from anatomorph.tasks.sources.task import sources_root
from anatomorph.tasks.template.bones import core, recipe

#: opening range of the joint (degrees). Adult maximal interincisal opening is about
#: 40-50 mm; with ~100 mm from the condyle to the incisal edge that is ~25-30 degrees of
#: rotation (approximate).
JAW_RANGE_DEG = (0.0, 30.0)
#: the condyles' slide (:mod:`tasks.joint`): the first ~20 mm of incisal opening (~10
#: degrees at ~100 mm) is rotation alone; beyond, the condyles glide forward and down the
#: articular eminence, whose path is inclined ~30-40 degrees below the horizontal, by
#: ~10-15 mm at a maximal opening (approximate textbook figures; metres at template size)
JAW_SLIDE_START_DEG = 10.0
JAW_SLIDE_INCLINATION_DEG = 35.0
JAW_SLIDE_LENGTH_M = 0.010


def _landmarks(obj) -> dict:
    d = obj.get("landmarks", obj) if isinstance(obj, dict) else {}
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and "position" in v:
            v = v["position"]
        if isinstance(v, (list, tuple)) and len(v) == 3:
            out[k] = np.asarray(v, np.float64)
    return out


@step("template_bones", 4, extra_modules=(str(recipe.TABLE_PATH),))
def template_bones(ctx, skin: Ref, landmarks: Ref, sources: dict, parts: Ref | None = None, *,
                   grid_mm: float = 2.0, gum_clearance_mm: float = 2.0,
                   margin_mm: float = 2.0, inner_margin_mm: float = 1.0,
                   eye_margin_mm: float = 1.0, gap_mm: float = 2.0, n_refine: int = 6,
                   n_outer: int = 2, cranium_faces: int = 40000, jaw_faces: int = 16000) -> dict:
    """Cranium and jaw warped into ``skin`` (canonical metres, vertex field ``hm08_vid``),
    symmetrized and made watertight; jaw joint axis; report.

    ``sources`` maps ``"myo-sim"`` and ``"anny"`` to their ``sources`` step manifests;
    ``parts`` is the ``template_skin`` parts NPZ (refined eyes, teeth, tongue). With
    ``parts``, the skin's mouth bag is first adapted to the teeth
    (:func:`core.adapt_mouth_bag`: gums raised/lowered to the teeth roots so the
    alveolar bone can reach them) and the teeth are cut back to what lies in the mouth
    (:func:`core.clip_teeth`); the adapted skin, tongue and the parts with the clipped
    teeth are outputs of this step (``skin``, ``tongue``, ``parts``) and replace the
    template_skin ones downstream.
    """
    for k in ("myo-sim", "anny"):
        ctx.store.get_bytes(sources[k])  # must exist and verify
    root = sources_root(ctx.store)
    myo = sources_core.acquire("myo-sim", root) / "myo_sim" / "models" / "meshes"
    anny = sources_core.acquire("anny", root)
    base = hm08.parse_obj(hm08.anny_data_dir(anny) / "mpfb2" / "3dobjs" / "base.obj")
    V, F, fields = ctx.store.load_mesh(skin)
    hv = np.asarray(fields.get("hm08_vid", np.full(len(V), -1)), np.int64)
    lms = _landmarks(ctx.store.load_json(landmarks))
    SV, SF, _ = recipe.load_stl(myo / "hat_skull.stl")
    JV, JF, _ = recipe.load_stl(myo / "hat_jaw.stl")
    table = recipe.load_table()
    is_outer = core.outer_faces(V, F)
    P = None
    bag_rep = None
    out_extra = {}
    if parts is not None:
        A = ctx.store.load_arrays(parts)
        P = {k: {"V": A[f"{k}_V"], "F": A[f"{k}_F"]} for k in
             ("eye_l", "eye_r", "teeth_upper", "teeth_lower", "tongue")}
        B = core.adapt_mouth_bag(V, F, (P["teeth_upper"]["V"], P["teeth_upper"]["F"]),
                                 (P["teeth_lower"]["V"], P["teeth_lower"]["F"]),
                                 P["tongue"]["V"], is_outer=is_outer,
                                 clearance=gum_clearance_mm * 1e-3, max_frac=0.8)
        V = B.V
        bag_rep = B.report
        # the teeth cut back to the mouth: HM08's rims reach into the gums and, at the
        # front, up through the upper lip
        teeth_rep = {}
        for k in ("teeth_upper", "teeth_lower"):
            TV, TF, teeth_rep[k] = core.clip_teeth(V, F, P[k]["V"], P[k]["F"])
            P[k] = {"V": TV, "F": TF}
        bag_rep = {**B.report, "teeth_clipped": teeth_rep}
        out_extra = {"skin": ctx.store.put_mesh(V, F, **{k: np.asarray(v) for k, v in fields.items()
                                                          if len(np.asarray(v)) == len(V)}),
                     "tongue": ctx.store.put_mesh(B.tongue_V, P["tongue"]["F"]),
                     "parts": ctx.store.put_arrays(**{**dict(A),
                                                      **{f"{k}_{x}": P[k][x] for k in ("teeth_upper", "teeth_lower")
                                                         for x in ("V", "F")}})}
    r = recipe.resolve(table, V, F, hv, lms, base, SV, JV, parts=P)
    res = core.fit_bones(
        V, F, SV, SF, JV, JF, **recipe.fit_kwargs(r),
        grid_h=grid_mm * 1e-3, margin=margin_mm * 1e-3, inner_margin=inner_margin_mm * 1e-3,
        eye_margin=eye_margin_mm * 1e-3, gap=gap_mm * 1e-3, n_refine=n_refine,
        n_outer=n_outer, cranium_faces=cranium_faces, jaw_faces=jaw_faces,
        is_outer=is_outer, progress=ctx.progress)
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    cap_V, cap_F = core.cap_boundaries(V, F)
    min_clear = {}
    for name, (BV, BF) in (("cranium", (res.V_cranium, res.F_cranium)), ("jaw", (res.V_jaw, res.F_jaw))):
        w = core._winding(cap_V, cap_F, BV)
        d = core._dist(V, F, BV)
        min_clear[name] = float(np.where(w > 0.5, d, -d).min())
    report = {
        "landmarks": [{"name": n, "target_mm": float(a), "achieved_mm": float(b),
                       "error_mm": float(b - a), "measured_to": "teeth_or_bone" if t else "bone",
                       "warp_pair": bool(w)} for n, a, b, t, w in
                      zip(r["names"], res.depth_target_mm, res.depth_achieved_mm,
                          r["to_teeth"], r["warp_target"])],
        "symmetry_error": {"cranium": core.mirror_error(res.V_cranium, res.F_cranium) / size,
                           "jaw": core.mirror_error(res.V_jaw, res.F_jaw) / size,
                           "unit": "fraction of the skin bounding-box diagonal"},
        "min_bone_skin_m": min_clear,
        "watertight": {"cranium": core.is_watertight(res.F_cranium),
                       "jaw": core.is_watertight(res.F_jaw)},
        "counts": {"cranium": [len(res.V_cranium), len(res.F_cranium)],
                   "jaw": [len(res.V_jaw), len(res.F_jaw)]},
        "fit": res.report,
        "mouth_bag": bag_rep,
    }
    if P is not None:
        report["teeth_root_to_bone_mm"] = {
            k: (1e3 * core.teeth_root_gap(P[k]["V"], P[k]["F"], [(res.V_cranium, res.F_cranium)]
                                          if k == "teeth_upper" else [(res.V_jaw, res.F_jaw)])).tolist()
            for k in ("teeth_upper", "teeth_lower")}
    axis = res.condyle_right - res.condyle_left
    joint = {"condyle_right": res.condyle_right.tolist(), "condyle_left": res.condyle_left.tolist(),
             "axis": (axis / np.linalg.norm(axis)).tolist(), "range_deg": list(JAW_RANGE_DEG),
             "range_rad": [math.radians(a) for a in JAW_RANGE_DEG],
             "opening": "rotation by -angle about axis (axis points left -> right, +Z; right-hand rule) through the condyles' midpoint, which moves the chin down and back; then the slide",
             "range_source": "adult maximal interincisal opening ~40-50 mm at ~100 mm from the condyle (approximate)",
             "slide": {"start_deg": JAW_SLIDE_START_DEG,
                       "direction": [math.cos(math.radians(JAW_SLIDE_INCLINATION_DEG)),
                                     -math.sin(math.radians(JAW_SLIDE_INCLINATION_DEG)), 0.0],
                       "length": JAW_SLIDE_LENGTH_M,
                       "rule": "past start_deg the jaw also moves by length * (angle - start_deg) / "
                               "(range end - start_deg) along direction (forward and down the "
                               "articular eminence), tasks/joint.py"}}
    ctx.log(f"cranium {len(res.F_cranium)} faces, jaw {len(res.F_jaw)} faces")
    return {"cranium": ctx.store.put_mesh(res.V_cranium, res.F_cranium),
            "jaw": ctx.store.put_mesh(res.V_jaw, res.F_jaw),
            "joint": ctx.store.put_json(joint),
            "report": ctx.store.put_json(report), **out_extra}
