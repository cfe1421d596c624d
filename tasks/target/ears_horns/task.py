"""Cached ``ears_horns`` step (§9.1). See :mod:`tasks.target.ears_horns.core`.

Inputs: the target's ``levelset`` (NPZ, target frame), ``orientation`` (JSON), the surface
morph's canonical ``skin`` (PLY, template order) and ``report`` (JSON, ``ear_boxes``).

Outputs: ``region`` NPZ (``V``, ``F``: the ear/horn volume's closed surface, canonical
metres; empty arrays when the target has nothing beyond the morphed skin in its boxes),
``report`` JSON (per box: grid nodes, volume in canonical mm^3 and in target units^3).
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.ears_horns import core
from anatomorph.tasks.errors import InputError


@step("ears_horns", 1)
def ears_horns(ctx, levelset: Ref, orientation: Ref, skin: Ref, surface_report: Ref, *,
               grow: int = 1, min_nodes: int = 8, enabled: bool = True) -> dict:
    """The target's ear/horn volume outside the morphed skin (module docstring);
    ``enabled=False`` (``--set ears_horns.enabled=false``): an empty region, so the flesh
    is the morphed template's alone."""
    la = ctx.store.load_arrays(levelset)
    phi = np.asarray(la["phi"])
    if phi.ndim != 3:
        raise InputError(f"level set {levelset}", f"phi has shape {phi.shape}, not a 3-D grid")
    o = ctx.store.load_json(orientation)
    T = np.asarray(o["T_target_to_canonical"], np.float64)
    V, F, _ = ctx.store.load_mesh(skin)
    rep = ctx.store.load_json(surface_report)
    boxes = {k: (np.asarray(b["lo"], float), np.asarray(b["hi"], float))
             for k, b in (rep.get("ear_boxes") or {}).items()} if enabled else {}
    r = core.ear_region(phi, la["origin"], float(np.asarray(la["spacing"]).reshape(-1)[0]), T, V, F,
                        boxes, grow=int(grow), min_nodes=int(min_nodes))
    s3 = abs(float(np.linalg.det(np.asarray(o["T_canonical_to_target"], float)[:3, :3])))
    per = {k: {**v, "volume_mm3_canonical": v["volume_m3"] * 1e9,
               "volume_target_units3": v["volume_m3"] * s3} for k, v in r.per_box.items()}
    found = [k for k, v in per.items() if v["nodes"]]
    ctx.log(f"ear/horn boxes: {', '.join(sorted(boxes)) or 'none'}; region in "
            f"{', '.join(found) or 'none'} ({len(r.F)} triangles)")
    return {"region": ctx.store.put_arrays(V=r.V, F=np.asarray(r.F, np.int64)),
            "report": ctx.store.put_json({"boxes": sorted(boxes), "per_box": per,
                                          "triangles": int(len(r.F))})}
