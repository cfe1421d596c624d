"""Template flow (DESIGN.md, "Template"): built once, cached; every per-target run refers
to its artifacts by digest. Wiring only.

    sources (anny, myo-sim) -> template_skin -> template_bones -> template_muscles
                                                           -> template_tets -> template_embed (muscles in tets)
                                                           -> template_grid_system (3D Poisson, §8)
                                            -> template_curves (§7, 2D image system)
                                               -> template_surface_system (surface Poisson, §8)
"""

from __future__ import annotations

from typing import Any, Mapping

from prefect import flow

from anatomorph.tasks.store import Ref
from anatomorph.tasks.sources.task import pin_params, sources
from anatomorph.tasks.template.surface_system.task import template_surface_system
from anatomorph.tasks.template.bones.task import template_bones
from anatomorph.tasks.template.curves.task import template_curves
from anatomorph.tasks.template.embed.task import template_embed
from anatomorph.tasks.template.muscles.task import template_muscles
from anatomorph.tasks.template.tets.task import template_tets
from anatomorph.tasks.template.skin.task import template_skin
from anatomorph.tasks.template.grid_system.task import template_grid_system

#: Steps of the template DAG, in order (``--set STEP.PARAM=VALUE`` names them).
TEMPLATE_STEPS = (sources, template_skin, template_bones, template_muscles, template_tets,
                  template_grid_system, template_curves, template_surface_system, template_embed)


#: Named template settings (``--template NAME`` or ``$ANATOMORPH_TEMPLATE``): each is a set
#: of ``--set`` values for the template steps; ``--set`` given by hand overrides them.
#: "coarse" is for tests and quick looks (a 4 mm bone grid, 16 mm flesh tets, also when
#: the target's flesh is remeshed): minutes less to build, the same kind of model.
PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "default": {},
    "coarse": {
        "template_bones": {"grid_mm": 4.0},
        "template_muscles": {"n_samples": 300, "surface_res": [8, 3, 2]},
        "template_tets": {"edge_length_mm": 16.0, "epsilon_rel": 0.004, "num_opt_iter": 10},
        "template_grid_system": {"spacing_mm": 10.0},
        # per-target steps too: the flesh re-tetrahedralised as coarsely as the template's
        "remesh": {"edge_length_mm": 16.0, "num_opt_iter": 5},
    },
}


def profile_params(name: str, params: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The profile's settings with ``params`` (from ``--set``) on top."""
    from anatomorph.tasks.errors import AnatomorphError

    if name not in PROFILES:
        raise AnatomorphError(f"--template: unknown template {name!r} (known: {', '.join(PROFILES)})")
    out = {k: dict(v) for k, v in PROFILES[name].items()}
    for k, v in params.items():
        out.setdefault(k, {}).update(v)
    return out


def template_params(params: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """The part of a run's parameters that belongs to template steps."""
    names = {s.name for s in TEMPLATE_STEPS}
    return {k: dict(v) for k, v in params.items() if k in names}


def template_steps(params: Mapping[str, Mapping[str, Any]], *,
                   surface_only: bool = False) -> dict[str, Ref]:
    """The template DAG; ``surface_only``: just what the curves and the surface morph
    need (skin, bones, curves, surface system), not muscles, tets, embedding or grid."""
    p = {s.name: dict(params.get(s.name, {})) for s in TEMPLATE_STEPS}
    anny = sources(**pin_params("anny"))["manifest"]
    myo = sources(**pin_params("myo-sim"))["manifest"]
    skin = template_skin(sources=anny, **p["template_skin"])
    bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                           sources={"anny": anny, "myo-sim": myo}, **p["template_bones"])
    if surface_only:
        cur = template_curves(skin=bones["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                              mirror=skin["mirror"], **p["template_curves"])
        surf = template_surface_system(skin=bones["skin"], curves=cur["curves"], parts=skin["parts"],
                                       **p["template_surface_system"])
        return {"curves": cur["curves"], "curves_image": cur["image"],
                "curves_image_system": cur["image_system"], "curves_report": cur["report"],
                "surface_system": surf["system"], "skin": bones["skin"], "parts": bones["parts"],
                "mirror": skin["mirror"], "landmarks": skin["landmarks"]}
    # template_bones adapts the mouth bag to make room for the jaw and cuts the teeth back
    # to the mouth: its skin, tongue and parts supersede template_skin's
    mus = template_muscles(skin=bones["skin"], landmarks=skin["landmarks"], cranium=bones["cranium"],
                           jaw=bones["jaw"], **p["template_muscles"])
    tets = template_tets(skin=bones["skin"], cranium=bones["cranium"], jaw=bones["jaw"], **p["template_tets"])
    emb = template_embed(tets_npz=tets["tets_npz"], muscles=mus["muscles"], skin=bones["skin"],
                         **p["template_embed"])
    grid = template_grid_system(skin=bones["skin"], **p["template_grid_system"])
    cur = template_curves(skin=bones["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                          mirror=skin["mirror"], **p["template_curves"])
    surf = template_surface_system(skin=bones["skin"], curves=cur["curves"], parts=skin["parts"],
                                   **p["template_surface_system"])
    return {"grid_system": grid["system"], "grid_report": grid["report"],
            "curves": cur["curves"], "curves_image": cur["image"],
            "curves_image_system": cur["image_system"], "curves_report": cur["report"],
            "surface_system": surf["system"], "embed": emb["embed"], "embed_report": emb["report"],
            "tets": tets["tets"], "tets_npz": tets["tets_npz"], "tets_report": tets["report"],
            "muscles": mus["muscles"], "muscle_surfaces": mus["surfaces"],
            "muscles_report": mus["report"],"skin": bones["skin"], "tongue": bones["tongue"], "skin_unadapted": skin["skin"],
            "parts": bones["parts"], "mirror": skin["mirror"],
            "landmarks": skin["landmarks"], "skin_report": skin["report"],
            "cranium": bones["cranium"], "jaw": bones["jaw"], "joint": bones["joint"],
            "bones_report": bones["report"]}


@flow(name="build-template", log_prints=False, validate_parameters=False)
def build_template(params: dict) -> dict[str, Ref]:
    """Build (or reuse) the default anatomical template."""
    return template_steps(params)
