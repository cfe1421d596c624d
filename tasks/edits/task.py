"""Cached steps that apply a person's edit of ``landmarks.json`` / ``curves.json``.

Each is keyed by the edited file's content, so an unchanged edit is a cache hit and only
the steps after it run again when it changes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tasks._step import FileInput, step
from tasks._store import Ref, sha256_bytes
from tasks.curvature.task import to_canonical
from tasks.edits import core
from tasks.errors import InputError, MeshError


def read_edit(edited: FileInput):
    """The parsed JSON of an edited file, or :class:`InputError` naming it."""
    p = Path(edited.path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(p, f"cannot read the file ({e.strerror})") from None
    if sha256_bytes(data) != edited.digest:
        raise InputError(p, "the file changed while it was being read; run again")
    try:
        return core.parse_json(data.decode("utf-8"), p.name)
    except UnicodeDecodeError:
        raise InputError(p, "not UTF-8 text") from None
    except MeshError as e:
        raise InputError(p, str(e).removeprefix(f"{p.name} ")) from None


def _mesh_canonical(ctx, mesh: Ref, orientation: Ref):
    V, F, _ = ctx.store.load_mesh(mesh)
    T = ctx.store.load_json(orientation)["T_target_to_canonical"]
    return to_canonical(V, T), F, T


@step("landmarks_edit", 1)
def landmarks_edit(ctx, landmarks: Ref, edited: FileInput, mesh: Ref, orientation: Ref) -> dict:
    """The landmarks JSON with a person's edited positions (target frame) snapped onto
    the head surface; the same format as the ``landmarks`` step."""
    obj = read_edit(edited)
    Vc, F, T = _mesh_canonical(ctx, mesh, orientation)
    try:
        out, changed = core.apply_landmark_edits(ctx.store.load_json(landmarks), obj, Vc, F, T,
                                                 what=Path(edited.path).name)
    except MeshError as e:
        raise InputError(edited.path, str(e).split(": ", 1)[-1]) from None
    ctx.log(f"edited: {', '.join(changed) or 'nothing'}")
    out["edited"] = changed
    return {"landmarks": ctx.store.put_json(out)}


@step("curves_edit", 1)
def curves_edit(ctx, curves: Ref, edited: FileInput, mesh: Ref, orientation: Ref,
                template_curves: Ref) -> dict:
    """The curves JSON after a person's edit of ``curves.json`` (points moved, added or
    deleted; curves deleted), validated against the head mesh and every point put back onto
    it (tasks/curves/task.py ``apply_edit``); ``edited`` lists the curves that changed."""
    from tasks.curves.task import apply_edit

    obj = read_edit(edited)
    V, F, _ = ctx.store.load_mesh(mesh)
    T = ctx.store.load_json(orientation)["T_target_to_canonical"]
    out = apply_edit(V, F, obj, T, name=edited.path)
    det = ctx.store.load_json(curves)["curves"]
    changed = sorted(k for k, c in out["curves"].items()
                     if k not in det or len(det[k]["canonical"]) != len(c["canonical"])
                     or float(np.abs(np.subtract(det[k]["canonical"], c["canonical"])).max()) > core.UNCHANGED_TOL)
    changed += sorted(set(det) - set(out["curves"]))
    ctx.log(f"edited: {', '.join(changed) or 'nothing'}")
    out["edited"] = changed
    return {"curves": ctx.store.put_json(out)}
