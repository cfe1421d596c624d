"""Per-target flow (DESIGN.md, "Steps"): wiring only — the order of the steps and what
feeds what. Steps that exist so far:

    ingest -> clean -> headcut -> levelset ----------------------------.
                              -> orient -> curvature -> landmarks [-> landmarks_edit] -> analysis
                                 -> curves [-> curves_edit] -> surface_morph -> volume_morph
                                    -> collisions -> remesh -> export_model (OUT/<name>/model/)
                                 surface_morph + levelset -> ears_horns -> remesh

The template (flows/build_template.py) is part of the DAG: its steps are cache hits once
it is built (``--template`` / ``--set template_*.X=Y`` choose its settings).

``analysis`` is a gate: it checks the head cut, frame and landmarks against a learned face
prior and stops the run (exit code 2) when it is not sure; nothing after it reads its
output, so accepting a low confidence changes no later step's cache key.
"""

from __future__ import annotations

from typing import Any, Mapping

from prefect import flow

from anatomorph.tasks.steps import FileInput
from anatomorph.tasks.store import Ref
from anatomorph.tasks.target.analysis.task import analysis
from anatomorph.tasks.target.clean.task import clean
from anatomorph.tasks.target.levelset.task import levelset
from anatomorph.tasks.target.curvature.task import curvature
from anatomorph.tasks.target.curves.task import curves
from anatomorph.tasks.target.edits.task import curves_edit, landmarks_edit
from anatomorph.tasks.target.headcut.task import headcut
from anatomorph.tasks.target.ingest.task import ingest
from anatomorph.tasks.target.landmarks.task import landmarks
from anatomorph.tasks.target.orient.task import orient
from anatomorph.tasks.target.surface_morph.task import surface_morph
from anatomorph.tasks.target.volume_morph.task import volume_morph
from anatomorph.tasks.target.collisions.task import collisions
from anatomorph.tasks.target.remesh.task import remesh
from anatomorph.tasks.target.ears_horns.task import ears_horns
from anatomorph.tasks.target.export.model import export_model
from anatomorph.tasks.sources.task import pin_params, sources
from anatomorph.tasks.previews.analysis import analysis_preview
from anatomorph.tasks.previews.curves import curves_preview
from anatomorph.tasks.previews.model import model_preview
from anatomorph.tasks.previews.surface import surface_preview
from anatomorph.flows.build_template import template_params, template_steps

#: Steps of the per-target DAG, in order; ``--set STEP.PARAM=VALUE`` names them.
STEPS = (ingest, clean, headcut, levelset, orient, curvature, landmarks, landmarks_edit, analysis, curves,
         curves_edit, surface_morph, volume_morph, ears_horns, collisions, remesh, export_model,
         analysis_preview, curves_preview, surface_preview, model_preview)


#: where a run may stop (``--until``): the last step of each stage
UNTIL = ("landmarks", "curves", "surface_morph", "volume_morph", "export_model")


def model_steps(scan: FileInput, params: Mapping[str, Mapping[str, Any]],
                edits: Mapping[str, FileInput] | None = None, until: str | None = None) -> dict[str, Ref]:
    """The per-target DAG. ``params`` maps step name -> keyword overrides; ``edits`` maps
    "landmarks" / "curves" to a person's edited file (flows/outdir.py), which replaces
    that result for every step after it; ``until`` (one of :data:`UNTIL`) stops after that
    stage (the template is only needed from "curves" on)."""
    from anatomorph.tasks.errors import AnatomorphError

    if until is not None and until not in UNTIL:
        raise AnatomorphError(f"--until: unknown stage {until!r} (stages: {', '.join(UNTIL)})")
    edits = dict(edits or {})
    p = {s.name: dict(params.get(s.name, {})) for s in STEPS}
    raw = ingest(scan=scan, **p["ingest"])
    cl = clean(mesh=raw["mesh"], **p["clean"])
    face_models = sources(**pin_params("mediapipe"))["manifest"]
    hc = headcut(mesh=cl["mesh"], clean_maps=cl["maps"], models=face_models, **p["headcut"])
    ls = levelset(mesh=hc["mesh"], **p["levelset"])
    ori = orient(mesh=hc["mesh"], clean_maps=cl["maps"], head_maps=hc["maps"],
                 headcut_report=hc["report"], models=face_models, **p["orient"])
    cv = curvature(mesh=hc["mesh"], orientation=ori["orientation"], **p["curvature"])
    lm = landmarks(mesh=hc["mesh"], orientation=ori["orientation"], curvature=cv["curvature"],
                   profile=ori["profile"], clean_maps=cl["maps"], head_maps=hc["maps"],
                   models=face_models, **p["landmarks"])
    edit_reports = {}
    if "landmarks" in edits:
        lm = landmarks_edit(landmarks=lm["landmarks"], edited=edits["landmarks"], mesh=hc["mesh"],
                            orientation=ori["orientation"])
        edit_reports["landmarks"] = lm["report"]
    an = analysis(mesh=hc["mesh"], orientation=ori["orientation"], landmarks=lm["landmarks"],
                  models=face_models, **p["analysis"])
    anp = analysis_preview(face=an["face"], landmarks=lm["landmarks"], report=an["report"])
    out = {"analysis_report": an["report"], "analysis_preview": anp["preview"],
           "edit_reports": edit_reports, "input": raw["mesh"], "clean": cl["mesh"], "clean_maps": cl["maps"],
           "clean_report": cl["report"], "head": hc["mesh"], "headcut_report": hc["report"],
           "levelset": ls["levelset"], "orientation": ori["orientation"], "profile": ori["profile"],
           "curvature": cv["curvature"], "landmarks": lm["landmarks"]}
    if until == "landmarks":
        return out
    T = template_steps(template_params(params), surface_only=until in ("curves", "surface_morph"))
    cu = curves(mesh=hc["mesh"], orientation=ori["orientation"], landmarks=lm["landmarks"],
                template_curves=T["curves"], template_image=T["curves_image"],
                image_system=T["curves_image_system"], **p["curves"])
    cur = cu["curves"]
    if "curves" in edits:
        ce = curves_edit(curves=cur, edited=edits["curves"], mesh=hc["mesh"],
                         orientation=ori["orientation"], template_curves=T["curves"])
        cur = ce["curves"]
        edit_reports["curves"] = ce["report"]
    cup = curves_preview(mesh=hc["mesh"], orientation=ori["orientation"], landmarks=lm["landmarks"],
                         curves=cur, template_curves=T["curves"], template_image=T["curves_image"],
                         # the 2D transfer pictures the found curves, not a person's edit
                         transfer=cu.get("transfer") if cur == cu["curves"] else None)
    out.update({"curves": cur, "curves_report": cu["report"], "curves_preview": cup["preview"],
                "curves_preview_2d": cup.get("preview_2d")})
    if until == "curves":
        return out
    sm = surface_morph(template_skin=T["skin"], template_curves=T["curves"], system=T["surface_system"],
                       mesh=hc["mesh"], orientation=ori["orientation"], levelset=ls["levelset"],
                       landmarks=lm["landmarks"], curvature=cv["curvature"], curves=cur,
                       clean_maps=cl["maps"], head_maps=hc["maps"], **p["surface_morph"])
    out.update({"surface": sm["surface"], "surface_canonical": sm["skin"], "surface_report": sm["report"],
                "surface_preview": surface_preview(skin=sm["skin"], outer=sm["outer"])["preview"]})
    if until == "surface_morph":
        return out
    vm = volume_morph(skin=T["skin"], tets_npz=T["tets_npz"], cranium=T["cranium"], jaw=T["jaw"],
                      joint=T["joint"], parts=T["parts"], muscles=T["muscles"], tongue=T["tongue"],
                      morphed_skin=sm["skin"], system=T["grid_system"], **p["volume_morph"])
    out.update({"volume": vm["tets_npz"], "volume_report": vm["report"], "volume_tets": vm["tets"],
                "model_cranium": vm["cranium"], "model_jaw": vm["jaw"], "model_joint": vm["joint"],
                "model_parts": vm["parts"], "model_muscles": vm["muscles"],
                "model_muscle_surfaces": vm["muscle_surfaces"],
                # the muscle embedding of the template's tets: the morph keeps their topology
                "embed": T["embed"], "embed_report": T["embed_report"]})
    if until == "volume_morph":
        return out
    eh = ears_horns(levelset=ls["levelset"], orientation=ori["orientation"], skin=sm["skin"],
                    surface_report=sm["report"], **p["ears_horns"])
    co = collisions(morphed_skin=sm["skin"], cranium=vm["cranium"], jaw=vm["jaw"], parts=vm["parts"],
                    tongue=vm["tongue"], **p["collisions"])
    rm = remesh(tets_npz=vm["tets_npz"], morphed_skin=sm["skin"], cranium=co["cranium"], jaw=co["jaw"],
                joint=vm["joint"], embed=T["embed"], muscles=T["muscles"], ears=eh["region"], parts=co["parts"],
                template_skin=T["skin"], template_landmarks=T["landmarks"], **p["remesh"])
    ex = export_model(tets_npz=rm["tets_npz"], cranium=co["cranium"], jaw=co["jaw"], joint=vm["joint"],
                      parts=co["parts"], muscles=vm["muscles"], muscle_surfaces=vm["muscle_surfaces"],
                      orientation=ori["orientation"], skin=sm["skin"], tongue=co["tongue"],
                      template={k: T[k] for k in ("skin", "tets_npz", "muscles", "cranium", "jaw",
                                                  "grid_system", "surface_system", "curves")},
                      **p["export_model"])
    ex = dict(ex)
    ex["model/preview.png"] = model_preview(cranium=co["cranium"], jaw=co["jaw"], parts=co["parts"],
                                            muscles=vm["muscles"], muscle_surfaces=vm["muscle_surfaces"],
                                            skin=sm["skin"], tongue=co["tongue"],
                                            name=p["export_model"].get("name", ""))["preview"]
    out.update({"model_files": ex, "collisions_report": co["report"], "remesh_report": rm["report"],
                "ears_horns_report": eh["report"],
                # the exported flesh (model/flesh.vtu): what `anatomorph simulate` runs on;
                # the template skin's `is_cap` field marks its neck cap
                "model_tets": rm["tets_npz"], "model_flesh": rm["tets"], "template_skin": T["skin"],
                # the parts as exported (model/eye_*.ply): the eyeballs the simulated lids slide on
                "model_eye_parts": co["parts"]})
    return out


@flow(name="build-model", log_prints=False, validate_parameters=False)
def build_model(scan: FileInput, params: dict, edits: dict | None = None,
                until: str | None = None) -> dict[str, Ref]:
    """Build the anatomical model of one scan (or its first stages, ``until``)."""
    return model_steps(scan, params, edits, until)
