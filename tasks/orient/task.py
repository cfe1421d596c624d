"""Cached ``orient`` step (§5): symmetry plane, nose tip, similarity into the canonical frame."""

from __future__ import annotations

from tasks._step import step
from tasks._store import Ref
from tasks.errors import InputError, MeshError
from tasks.orient import core


@step("orient", 2)
def orient(ctx, mesh: Ref, *, n_samples: int = 40000, refine: bool = True,
           align_to_reference: bool = True, min_confidence: float = 0.15, seed: int = 0) -> dict:
    """Orientation of the (head-cut, cleaned) target: ``orientation`` JSON (matrices as
    lists, symmetry plane, nose tip, confidence) and the ``profile`` polyline."""
    V, F, _ = ctx.store.load_mesh(mesh)
    try:
        o = core.orient(V, F, n_samples=n_samples, refine=refine,
                        align_to_reference=align_to_reference, min_confidence=min_confidence,
                        seed=seed)
    except MeshError as e:
        raise InputError("orient (head mesh after clean/headcut)", str(e)) from None
    ctx.log(f"scale {o.scale:.4g}, confidence {o.confidence:.2f}, symmetry error "
            f"{100 * o.details['symmetry_error_rel']:.2f} %")
    out = {"T_target_to_canonical": o.T_target_to_canonical.tolist(),
           "T_canonical_to_target": o.T_canonical_to_target.tolist(),
           "scale": o.scale, "plane_point": o.plane_point.tolist(),
           "plane_normal": o.plane_normal.tolist(), "nose_tip": o.nose_tip.tolist(),
           "nose_tip_canonical": o.nose_tip_canonical.tolist(),
           "confidence": o.confidence, "details": o.details}
    return {"orientation": ctx.store.put_json(out),
            "profile": ctx.store.put_arrays(profile_canonical=o.profile)}
