"""Cached ``surface_morph`` step (§8, §8.1, §9.1; per target). See
:mod:`tasks.target.surface_morph.core`.

Reads the template's ``template_surface_system`` output (:mod:`tasks.template.surface_system`)
-> ``skin`` PLY canonical frame (template vertex order; fields ``distance`` m,
``snapped``, ``in_ear_box``), ``surface`` PLY in the target's frame and units (field
``distance`` in target units: publish as OUT/<name>/surface.ply), ``report`` JSON,
``outer`` NPZ (the template's outer-skin vertex mask, for the ``surface_preview`` step's
distance heat map: tasks/previews/surface.py).
"""

from __future__ import annotations

import time

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.poisson import linsolve
from anatomorph.tasks.poisson import surface as poisson_surface
from anatomorph.tasks.poisson.surface import SurfaceSystem
from anatomorph.tasks.target.surface_morph import core
from anatomorph.tasks.geometry import apply_transform

#: the Poisson solver modules are part of the step's code hash
_EXTRA = (poisson_surface, linsolve)


def levelset_fns(ls, T_canonical_to_target):
    """``(normal_fn, phi_fn)`` of a target-frame level set, for canonical points: unit
    outward normals (canonical) and signed distances (canonical units)."""
    from anatomorph.tasks.levelset import sample_normals, sample_phi

    T = np.asarray(T_canonical_to_target, np.float64)
    A, t = T[:3, :3], T[:3, 3]
    s = float(np.cbrt(abs(np.linalg.det(A))))

    def normal_fn(P):
        n = sample_normals(ls, np.asarray(P) @ A.T + t) @ A
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def phi_fn(P):
        return sample_phi(ls, np.asarray(P) @ A.T + t) / s

    return normal_fn, phi_fn


def _apply(T, P):
    return apply_transform(T, P)


def target_curve_dict(obj: dict, where: str = "curves.json") -> dict:
    """``{name: (q, 3) canonical points}`` from a target curves JSON (empty curves skipped)."""
    cs = obj.get("curves", obj) if isinstance(obj, dict) else None
    if not isinstance(cs, dict):
        raise InputError(where, "no 'curves' object")
    out = {}
    for k in sorted(cs):
        P = np.asarray(cs[k].get("canonical", []), np.float64)
        if P.ndim != 2 or P.shape[1:] != (3,):
            if P.size:
                raise InputError(where, f"curve {k!r}: 'canonical' must be a list of [x, y, z]")
            continue
        if len(P) >= 2:
            if not np.isfinite(P).all():
                raise InputError(where, f"curve {k!r}: non-finite point")
            out[k] = P
    return out


_SCALARS = ("n", "K_method", "factorize_s", "prepare_s")


def _landmarks_canonical(obj) -> dict:
    d = obj.get("canonical") if isinstance(obj, dict) else None
    if not isinstance(d, dict):
        raise InputError("landmarks.json", "no 'canonical' landmark positions")
    return {k: np.asarray(v, np.float64) for k, v in d.items()
            if isinstance(v, (list, tuple)) and len(v) == 3}


def filled_faces(store, Ft, clean_maps, head_maps) -> np.ndarray:
    """(m,) bool: faces of the head mesh that hole filling added (clean's, then headcut's
    neck cap); all False without the maps."""
    out = np.zeros(len(Ft), bool)
    if head_maps is None:
        return out
    hf = np.asarray(store.load_arrays(head_maps)["orig_fid"], np.int64).reshape(-1)
    if len(hf) != len(Ft):
        raise InputError("headcut maps", f"{len(hf)} faces for a head mesh of {len(Ft)}")
    out = hf < 0
    if clean_maps is not None:
        cf = np.asarray(store.load_arrays(clean_maps)["orig_fid"], np.int64).reshape(-1)
        ok = (hf >= 0) & (hf < len(cf))
        out[ok] = cf[hf[ok]] < 0
    return out


@step("surface_morph", 1, extra_modules=_EXTRA)
def surface_morph(ctx, template_skin: Ref, template_curves: Ref, system: Ref, mesh: Ref,
                  orientation: Ref, levelset: Ref, landmarks: Ref, curvature: Ref, curves: Ref,
                  clean_maps: Ref | None = None, head_maps: Ref | None = None, *,
                  max_dist_mm: float = 20.0, ear_curvature: float = 140.0, ear_boxes: bool = True,
                  ear_head_radius: float = 0.7,
                  rings: int = 1, max_iter: int = 8, snap_filled: bool = False,
                  self_x_sigma_mm: float = 1.0, self_x_passes: int = 8,
                  envelope_mm: float = 0.0) -> dict:
    """Morph the template skin onto the target (canonical frame and target frame).

    Triangles that ``clean`` or ``headcut`` added to close holes (with ``clean_maps`` and
    ``head_maps``) are not scan data: nothing snaps onto them (§8.1: only vertices with a
    counterpart on the scan are snapped; the open back of a face-only scan, eye and mouth
    openings and the neck cut follow the second Poisson solve), unless ``snap_filled``.
    ``ear_head_radius``: side-extreme landmarks farther than this fraction of the chin to
    head-top distance from their midpoint are not on the head (a kept shoulder); the ear
    boxes then start from the head's own side extremes (:func:`core.head_side_extremes`).
    ``self_x_sigma_mm`` / ``self_x_passes`` (canonical mm / passes; 0 passes: off): where
    the morphed skin crosses itself, its displacement is smoothed in space that wide
    (:func:`core.separate_self_intersections`); the report's ``self_intersections`` gives
    the crossing triangles per pass and the largest move. ``envelope_mm`` (canonical mm;
    0, the default: off): only the scan's outer envelope is snapped onto -- triangles
    whose point that far out along the normal is inside the shrink-wrapped level set (the
    scan's own mouth bag, eye sockets) and the vertices only they use are left out
    (:func:`core.envelope_target`; report ``target_faces_off_envelope``)."""
    t0 = time.perf_counter()
    V, F, sa, sysm, cons, outer, check = _load_template(ctx, template_skin, system)
    Vt, Ft, filled, T_c2t, normal_fn, phi_fn = _load_target(ctx, mesh, orientation, levelset,
                                                            clean_maps, head_maps)
    lms = _landmarks_canonical(ctx.store.load_json(landmarks))
    tc = target_curve_dict(ctx.store.load_json(curves))
    boxes = {}
    if ear_boxes:
        k = ctx.store.load_arrays(curvature)["abs_sum"]
        if len(k) != len(Vt):
            raise InputError("curvature", f"{len(k)} values for a mesh of {len(Vt)} vertices")
        boxes = core.ear_boxes(Vt, Ft, k, lms, threshold=ear_curvature, head_radius=ear_head_radius)
    t_load = time.perf_counter() - t0
    Fs = Ft if snap_filled or not filled.any() else Ft[~filled]
    if len(Fs) == 0:
        raise InputError("head mesh", "every triangle was added by hole filling: no scan data")
    n_off = 0
    if envelope_mm > 0:
        Vt, Fs, n_off = core.envelope_target(Vt, Fs, phi_fn, envelope_mm / 1000.0)
    try:
        r = core.morph_surface(V, F, sysm, cons, tc, Vt, Fs, outer=outer, check=check,
                               normal_fn=normal_fn, phi_fn=phi_fn, boxes=boxes,
                               max_dist=max_dist_mm / 1000.0, rings=rings, max_iter=max_iter,
                               self_x_sigma=self_x_sigma_mm / 1000.0, self_x_passes=self_x_passes)
    except MeshError as exc:
        raise InputError("curves.json", str(exc)) from None
    s = float(np.cbrt(abs(np.linalg.det(T_c2t[:3, :3]))))
    d_mm = r.distance * 1000.0
    report = _report(r, d_mm, cons, tc, outer, s, 0 if snap_filled else int(filled.sum()), n_off)
    for part, sec in {"load": t_load, **r.timings}.items():
        ctx.time(part, sec)
    ctx.log(f"skin->target mean {report['distance_mm_canonical']['outer_skin']['mean']:.3f} mm, "
            f"inverted {r.inverted_per_iter} -> {r.inverted_final}, self-intersecting triangles "
            f"{r.info.get('self_intersecting_per_pass')}, {r.timings['total']:.1f} s")
    fields = dict(distance=r.distance, snapped=r.snapped.astype(np.int32),
                  in_ear_box=r.in_ear_box.astype(np.int32))
    return {
        "skin": ctx.store.put_mesh(r.V, F, **fields),
        "surface": ctx.store.put_mesh(_apply(T_c2t, r.V), F, distance=r.distance * s,
                                      snapped=fields["snapped"], in_ear_box=fields["in_ear_box"]),
        "report": ctx.store.put_json(report),
        "outer": ctx.store.put_arrays(outer=outer.astype(np.int8)),
    }


def _load_template(ctx, template_skin, system):
    """The template skin, its surface system (as stored: scalars back to 0-d), the system,
    its curve constraints and the outer / checkable masks; InputError when the system was
    built for another skin."""
    V, F, _ = ctx.store.load_mesh(template_skin)
    sa = ctx.store.load_arrays(system)
    # the store writes 0-d arrays as shape (1,) (np.ascontiguousarray): undo for scalars
    sa = {k: (v.reshape(()) if k in _SCALARS and v.shape == (1,) else v) for k, v in sa.items()}
    sysm = SurfaceSystem.from_arrays(sa)
    cons = core.CurveConstraints.from_arrays(sa)
    outer = np.asarray(sa["outer"]).astype(bool)
    check = np.asarray(sa["check"]).astype(bool)
    if sysm.n != len(V) or len(outer) != len(V):
        raise InputError("surface system", "was built for another template skin")
    return V, F, sa, sysm, cons, outer, check


def _load_target(ctx, mesh, orientation, levelset, clean_maps, head_maps):
    """The target head in the canonical frame, its filled faces, the canonical -> target
    similarity and the level set's normal / signed-distance functions (canonical)."""
    from anatomorph.tasks.levelset import LevelSet

    Vt_tgt, Ft, _ = ctx.store.load_mesh(mesh)
    filled = filled_faces(ctx.store, Ft, clean_maps, head_maps)
    o = ctx.store.load_json(orientation)
    T_t2c = np.asarray(o["T_target_to_canonical"], np.float64)
    T_c2t = np.asarray(o["T_canonical_to_target"], np.float64)
    Vt = _apply(T_t2c, Vt_tgt)
    la = ctx.store.load_arrays(levelset)
    ls = LevelSet(origin=np.asarray(la["origin"], np.float64), spacing=float(np.asarray(la["spacing"]).reshape(-1)[0]),
                  phi=np.asarray(la["phi"]))
    normal_fn, phi_fn = levelset_fns(ls, T_c2t)
    return Vt, Ft, filled, T_c2t, normal_fn, phi_fn


def _stats(x):
    return ({"mean": float(np.mean(x)), "p95": float(np.percentile(x, 95)),
             "max": float(np.max(x)), "n": int(len(x))} if len(x) else None)


def _report(r, d_mm, cons, tc, outer, s, n_filled_not_snapped, n_off) -> dict:
    """The step's report: distances (canonical mm), inverted and self-intersecting
    triangles per stage, ear boxes, curves used (the timings go to ``ctx.time``)."""
    m_out = outer & ~r.in_ear_box
    return {
        "distance_mm_canonical": {"outer_skin": _stats(d_mm[m_out]),
                                  "snapped": _stats(d_mm[r.snapped]),
                                  "ear_boxes": _stats(d_mm[outer & r.in_ear_box]),
                                  "all": _stats(d_mm)},
        "inverted_triangles": {
            "after_poisson": r.info.get("inverted_after_poisson"),
            "per_iteration": r.inverted_per_iter,
            "snapped_after_repair": r.info.get("inverted_snapped_after_repair"),
            "unsnapped_by_repair": r.info.get("unsnapped_by_repair"),
            "final": r.inverted_final,
            "final_snapped": r.info.get("inverted_final_snapped"),
            "final_levelset_only": r.info.get("inverted_final_levelset_only"),
            "final_levelset_test": r.info.get("inverted_final_levelset_test"),
            "per_unsnap_pass": r.info.get("inverted_per_unsnap"),
            "per_untangle_pass": r.info.get("inverted_per_untangle"),
            "curve_vertices_released": r.info.get("curve_vertices_released"),
            "flipped_rest_vs_poisson": r.info.get("flipped_rest_vs_poisson")},
        "self_intersections": {
            "triangles_per_pass": r.info.get("self_intersecting_per_pass"),
            "final": r.info.get("self_intersecting_final"),
            "moved_vertices": r.info.get("self_intersection_moved_vertices"),
            "inverted_after_smoothing": r.info.get("self_intersection_inverted"),
            "max_move_mm_canonical": (None if r.info.get("self_intersection_max_move") is None
                                      else 1000.0 * r.info["self_intersection_max_move"])},
        "ear_boxes": {k: {"lo": lo.tolist(), "hi": hi.tolist()} for k, (lo, hi) in r.boxes.items()},
        "snapped_vertices": int(r.snapped.sum()), "outer_vertices": int(outer.sum()),
        "curves_used": [k for k in cons.names if k in tc],
        "curves_missing": r.info.get("curves_missing", []),
        "target_scale": s,
        "filled_triangles_not_snapped": n_filled_not_snapped,
        "target_faces_off_envelope": n_off,
    }
