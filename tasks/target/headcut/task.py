"""Cached ``headcut`` step: the head of a body or bust, cut below the neck and closed."""

from __future__ import annotations

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.headcut import core


@step("headcut", 2)
def headcut(ctx, mesh: Ref, clean_maps: Ref | None = None, models: Ref | None = None, *,
            n_bins: int = 100, shoulder_ratio: float = 1.25, neck_ratio: float = 0.9,
            min_head_frac: float = 0.06, max_head_frac: float = 0.8, cut: bool = True,
            face_check: bool = True) -> dict:
    """Find the head (long-axis girth profile, neck = narrowest section before the
    shoulders) and cut there; a head-only input comes back unchanged. ``cut=False``
    keeps the whole input (a face-only scan has no neck: ``--set headcut.cut=false``).

    With ``models`` (the ``sources`` manifest of the pinned face models) and
    ``face_check``, a cut whose head shows no face is moved below the face the face
    prior finds at one end of the input (:mod:`tasks.target.headcut.face`)."""
    V, F, _ = ctx.store.load_mesh(mesh)
    filled = None
    if clean_maps is not None:
        ofid = ctx.store.load_arrays(clean_maps)["orig_fid"]
        if len(ofid) == len(F):
            filled = ofid < 0
    if cut:
        r = core.extract_head(V, F, n_bins=n_bins, shoulder_ratio=shoulder_ratio,
                              neck_ratio=neck_ratio, min_head_frac=min_head_frac,
                              max_head_frac=max_head_frac, filled=filled)
        if r.cut and models is not None and face_check:
            from anatomorph.tasks.errors import InputError, SourceError
            from anatomorph.tasks.faceprior.models import load_models
            from anatomorph.tasks.target.headcut import face
            from anatomorph.tasks.sources.task import sources_root

            try:
                mdl = load_models(sources_root(ctx.store))
            except SourceError as e:
                raise InputError("face prior models", str(e)) from None
            rule = r.description
            r = face.face_checked(V, F, r, mdl)
            fc = r.details.get("face_check", {})
            if fc.get("moved"):
                ctx.log(f"the rules' head ({rule}) shows no face (face evidence "
                        f"{fc['rule_head_face_score']:.2f}); moved below the face the face "
                        f"prior found (face evidence {fc['new_head_face_score']:.2f})")
    else:
        r = core.keep_all(V, F, "nothing cut (headcut.cut=false)")
    ctx.log(r.description)
    report = {"cut": r.cut, "description": r.description,
              "area_removed_frac": r.area_removed_frac,
              "plane_point": r.plane_point.tolist() if r.cut else None,
              "plane_normal": r.plane_normal.tolist() if r.cut else None,
              "input_faces": int(len(F)), "faces": int(len(r.F)),
              "face_only": r.details.get("face_only"),
              "face_check": r.details.get("face_check")}
    return {
        "mesh": ctx.store.put_mesh(r.V, r.F, orig_vid=r.orig_vid),
        "maps": ctx.store.put_arrays(orig_vid=r.orig_vid, orig_fid=r.orig_fid,
                                     kept_faces=r.kept_faces),
        "report": ctx.store.put_json(report),
    }
