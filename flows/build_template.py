"""Template flow (DESIGN.md, "Template"): built once, cached; every per-target run refers
to its artifacts by digest. Wiring only.

Steps that exist so far: sources (anny, myo-sim) -> template_skin -> template_bones
-> template_muscles, template_tets (flesh between skin and bones).
"""

from __future__ import annotations

from typing import Any, Mapping

from prefect import flow

from tasks._store import Ref
from tasks.sources.task import pin_params, sources
from tasks.template_bones.task import template_bones
from tasks.template_muscles.task import template_muscles
from tasks.template_tets.task import template_tets
from tasks.template_skin.task import template_skin

#: Steps of the template DAG, in order (``--set STEP.PARAM=VALUE`` names them).
TEMPLATE_STEPS = (sources, template_skin, template_bones, template_muscles, template_tets)


def template_steps(params: Mapping[str, Mapping[str, Any]]) -> dict[str, Ref]:
    p = {s.name: dict(params.get(s.name, {})) for s in TEMPLATE_STEPS}
    anny = sources(**pin_params("anny"))["manifest"]
    myo = sources(**pin_params("myo-sim"))["manifest"]
    skin = template_skin(sources=anny, **p["template_skin"])
    bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                           sources={"anny": anny, "myo-sim": myo}, **p["template_bones"])
    # template_bones adapts the mouth bag to make room for the jaw: its skin and tongue
    # supersede template_skin's
    mus = template_muscles(skin=bones["skin"], landmarks=skin["landmarks"], cranium=bones["cranium"],
                           jaw=bones["jaw"], **p["template_muscles"])
    tets = template_tets(skin=bones["skin"], cranium=bones["cranium"], jaw=bones["jaw"], **p["template_tets"])
    return {"tets": tets["tets"], "tets_npz": tets["tets_npz"], "tets_report": tets["report"],
            "muscles": mus["muscles"], "muscle_surfaces": mus["surfaces"],
            "muscles_report": mus["report"],"skin": bones["skin"], "tongue": bones["tongue"], "skin_unadapted": skin["skin"],
            "parts": skin["parts"], "mirror": skin["mirror"],
            "landmarks": skin["landmarks"], "skin_report": skin["report"],
            "cranium": bones["cranium"], "jaw": bones["jaw"], "joint": bones["joint"],
            "bones_report": bones["report"]}


@flow(name="build-template", log_prints=False, validate_parameters=False)
def build_template(params: dict) -> dict[str, Ref]:
    """Build (or reuse) the default anatomical template."""
    return template_steps(params)
