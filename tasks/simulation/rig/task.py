"""Cached ``rig`` step: the simulated targets of a model gathered into one blendshape rig
(see :mod:`tasks.simulation.rig.core`).

Inputs: ``neutral`` (the rest-pose skin, a ``simulate`` skin output), ``skins`` {target:
skin Ref} and ``reports`` {target: simulate report Ref}, all in the same frame (the
target's, with ``to_target`` the canonical -> target similarity they were written with,
or canonical). The targets' solves are the ``simulate`` steps themselves (one cached step
each); this step only assembles them.

Outputs
-------
``glb``       the rig: neutral skin + one morph target per entry of ``order``
              (``mesh.extras.targetNames``), normals; texture coordinates when the
              neutral skin carries ``u``/``v`` vertex fields.
``rig_json``  JSON: per target its kind, activations, jaw angle, the target whose solve
              it shares (``same_as``), Newton iterations, residual, convergence, largest skin
              displacement; the file's counts (the solves' seconds are in the simulate
              steps' records, ``anatomorph simulate --rig`` prints them).
``obj/<t>``   OBJ of every target, ``obj/neutral`` the neutral (same vertex order).

The rig's picture is a step of its own (``rig_preview`` in :mod:`tasks.previews.rig`),
drawn from the ``glb`` bytes, so editing the plot re-assembles nothing.
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.simulation.rig import core


@step("rig", 1)
def rig(ctx, neutral: Ref, skins: dict, reports: dict, *, order: list, targets: list,
        to_target: list | None = None, normals: bool = True, name: str = "skin") -> dict:
    """Assemble the rig (outputs in the module docstring). ``targets``: the entries of
    :func:`core.rig_targets` (name, kind, activations, jaw_deg, same_as) for the names in
    ``order``."""
    V0, F, fields = ctx.store.load_mesh(neutral)
    meta = {t["name"]: t for t in targets}
    missing = [n for n in order if n not in skins or n not in reports or n not in meta]
    if missing:
        raise InputError("rig", f"no skin, report or description for target(s) {', '.join(missing)}")
    shapes = []
    rows = []
    for n in order:
        V, Ft, _ = ctx.store.load_mesh(skins[n])
        if V.shape != V0.shape or not np.array_equal(Ft, F):
            raise InputError(f"rig target {n!r}", "its skin has another topology than the neutral skin")
        shapes.append((n, V))
        rep = ctx.store.load_json(reports[n])
        t = meta[n]
        rows.append({"name": n, "kind": t["kind"], "activations": t["activations"],
                     "jaw_deg": t["jaw_deg"], "same_as": t.get("same_as"),
                     "newton_iterations": rep.get("newton_iterations"),
                     "rel_residual": rep.get("rel_residual"), "converged": rep.get("converged"),
                     "n_inverted": rep.get("n_inverted"),
                     "skin_max_displacement_mm": rep.get("skin_max_displacement_mm")})
    uv = None
    if "u" in fields and "v" in fields:
        uv = np.stack([fields["u"], fields["v"]], 1)
    try:
        glb = core.glb_bytes(V0, F, shapes, normals=normals, uv=uv, name=name)
    except MeshError as e:
        raise InputError("rig", str(e)) from e
    info = {"file": "rig.glb", "n_vertices": int(len(V0)), "n_faces": int(len(F)),
            "n_targets": len(order), "n_solves": sum(r["same_as"] is None for r in rows),
            "normals": bool(normals), "uv": uv is not None,
            "frame": "target" if to_target is not None else "canonical, metres",
            "glb_bytes": len(glb),
            "targets": rows}
    ctx.log(f"{len(order)} targets, {len(glb) / 1e6:.1f} MB")
    out = {"glb": ctx.store.put_bytes(glb, "file", ".glb"), "rig_json": ctx.store.put_json(info),
           "obj/neutral": ctx.store.put_bytes(core.obj_bytes(V0, F, comment="neutral"), "file", ".obj")}
    for n, V in shapes:
        out[f"obj/{n}"] = ctx.store.put_bytes(core.obj_bytes(V, F, comment=n), "file", ".obj")
    return out
