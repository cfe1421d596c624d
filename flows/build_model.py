"""Per-target flow (DESIGN.md, "Steps"): wiring only — the order of the steps and what
feeds what. Steps that exist so far:

    ingest -> clean -> headcut -> levelset
                              -> orient -> curvature -> landmarks
"""

from __future__ import annotations

from typing import Any, Mapping

from prefect import flow

from tasks._step import FileInput
from tasks._store import Ref
from tasks.clean.task import clean, levelset
from tasks.curvature.task import curvature
from tasks.edits.task import landmarks_edit
from tasks.headcut.task import headcut
from tasks.ingest.task import ingest
from tasks.landmarks.task import landmarks
from tasks.orient.task import orient

#: Steps of the per-target DAG, in order; ``--set STEP.PARAM=VALUE`` names them.
STEPS = (ingest, clean, headcut, levelset, orient, curvature, landmarks, landmarks_edit)


def model_steps(scan: FileInput, params: Mapping[str, Mapping[str, Any]],
                edits: Mapping[str, FileInput] | None = None) -> dict[str, Ref]:
    """The per-target DAG. ``params`` maps step name -> keyword overrides; ``edits`` maps
    "landmarks" / "curves" to a person's edited file (flows/outdir.py), which replaces
    that result for every step after it."""
    edits = dict(edits or {})
    p = {s.name: dict(params.get(s.name, {})) for s in STEPS}
    raw = ingest(scan=scan, **p["ingest"])
    cl = clean(mesh=raw["mesh"], **p["clean"])
    hc = headcut(mesh=cl["mesh"], **p["headcut"])
    ls = levelset(mesh=hc["mesh"], **p["levelset"])
    ori = orient(mesh=hc["mesh"], **p["orient"])
    cv = curvature(mesh=hc["mesh"], orientation=ori["orientation"], **p["curvature"])
    lm = landmarks(mesh=hc["mesh"], orientation=ori["orientation"], curvature=cv["curvature"],
                   profile=ori["profile"], **p["landmarks"])
    if "landmarks" in edits:
        lm = landmarks_edit(landmarks=lm["landmarks"], edited=edits["landmarks"], mesh=hc["mesh"],
                            orientation=ori["orientation"])
    return {"input": raw["mesh"], "clean": cl["mesh"], "clean_maps": cl["maps"],
            "clean_report": cl["report"], "head": hc["mesh"], "headcut_report": hc["report"],
            "levelset": ls["levelset"], "orientation": ori["orientation"], "profile": ori["profile"],
            "curvature": cv["curvature"], "landmarks": lm["landmarks"]}


@flow(name="build-model", log_prints=False, validate_parameters=False)
def build_model(scan: FileInput, params: dict, edits: dict | None = None) -> dict[str, Ref]:
    """Build the model of one scan (so far: ingest, clean, head cut, level set,
    orientation, curvature, landmarks)."""
    return model_steps(scan, params, edits)
