"""Cached steps that apply a person's edit of ``landmarks.json`` / ``curves.json``.

Each is keyed by the edited file's content, so an unchanged edit is a cache hit and only
the steps after it run again when it changes. Each returns the applied artifact and a
``report`` (``edited``: the names that changed, ``notes``: lists recomputed from
``points``). When nothing changed the applied artifact *is* the detected one (the same
reference): a file saved re-indented or with its keys reordered re-runs nothing after the
edit step."""

from __future__ import annotations

from pathlib import Path

from anatomorph.tasks.steps import FileInput, step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.geometry import apply_transform
from anatomorph.tasks.target.edits import core
from anatomorph.tasks.errors import InputError, MeshError


def read_edit(edited: FileInput):
    """The parsed JSON of an edited file, or :class:`InputError` naming it."""
    p = Path(edited.path)
    data = edited.read_bytes()
    try:
        return core.parse_json(data.decode("utf-8"), p.name)
    except UnicodeDecodeError:
        raise InputError(p, "not UTF-8 text") from None
    except MeshError as e:
        raise InputError(p, str(e).removeprefix(f"{p.name} ")) from None


def _mesh_canonical(ctx, mesh: Ref, orientation: Ref):
    V, F, _ = ctx.store.load_mesh(mesh)
    T = ctx.store.load_json(orientation)["T_target_to_canonical"]
    return apply_transform(T, V), F, T


def _result(ctx, key: str, detected: Ref, applied: dict, changed: list[str], notes: list[str]) -> dict:
    for n in notes:
        ctx.log(n)
    if changed:
        ctx.log(f"edited: {', '.join(changed)}")
        ref = ctx.store.put_json(applied)
    else:
        ctx.log("edited: nothing, nothing re-run")
        ref = detected
    return {key: ref, "report": ctx.store.put_json({"edited": changed, "notes": notes})}


@step("landmarks_edit", 2)
def landmarks_edit(ctx, landmarks: Ref, edited: FileInput, mesh: Ref, orientation: Ref) -> dict:
    """``landmarks``: the landmarks JSON with a person's edited positions (target frame)
    snapped onto the head surface, the same format as the ``landmarks`` step (the detected
    artifact itself when nothing moved); ``report``: what changed."""
    obj = read_edit(edited)
    Vc, F, T = _mesh_canonical(ctx, mesh, orientation)
    try:
        out, changed = core.apply_landmark_edits(ctx.store.load_json(landmarks), obj, Vc, F, T,
                                                 what=Path(edited.path).name)
    except MeshError as e:
        raise InputError(edited.path, str(e).split(": ", 1)[-1]) from None
    return _result(ctx, "landmarks", landmarks, out, changed, [])


@step("curves_edit", 2)
def curves_edit(ctx, curves: Ref, edited: FileInput, mesh: Ref, orientation: Ref,
                template_curves: Ref) -> dict:
    """``curves``: the curves JSON after a person's edit of ``curves.json`` (points moved,
    added or deleted; curves deleted), validated against the head mesh and every point put
    back onto it (tasks/target/curves/task.py ``apply_edit``; the detected artifact itself when
    nothing changed); ``report``: the curves that changed and the lists recomputed."""
    from anatomorph.tasks.target.curves.task import apply_edit

    name = Path(edited.path).name
    obj, notes = core.reconcile_curve_lists(read_edit(edited), what=name)
    V, F, _ = ctx.store.load_mesh(mesh)
    T = ctx.store.load_json(orientation)["T_target_to_canonical"]
    out = apply_edit(V, F, obj, T, name=edited.path)
    changed = core.changed_curves(ctx.store.load_json(curves)["curves"], out["curves"])
    return _result(ctx, "curves", curves, out, changed, notes)
