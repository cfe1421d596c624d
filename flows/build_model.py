"""Per-target flow (DESIGN.md, "Steps"): wiring only — the order of the steps and what
feeds what. Steps that exist so far: ingest -> clean -> levelset."""

from __future__ import annotations

from typing import Any, Mapping

from prefect import flow

from tasks._step import FileInput
from tasks._store import Ref
from tasks.clean.task import clean, levelset
from tasks.ingest.task import ingest

#: Steps of the per-target DAG, in order; ``--set STEP.PARAM=VALUE`` names them.
STEPS = (ingest, clean, levelset)


def model_steps(scan: FileInput, params: Mapping[str, Mapping[str, Any]]) -> dict[str, Ref]:
    """The per-target DAG. ``params`` maps step name -> keyword overrides."""
    p = {s.name: dict(params.get(s.name, {})) for s in STEPS}
    raw = ingest(scan=scan, **p["ingest"])
    cl = clean(mesh=raw["mesh"], **p["clean"])
    ls = levelset(mesh=cl["mesh"], **p["levelset"])
    return {"input": raw["mesh"], "clean": cl["mesh"], "clean_maps": cl["maps"],
            "clean_report": cl["report"], "levelset": ls["levelset"]}


@flow(name="build-model", log_prints=False, validate_parameters=False)
def build_model(scan: FileInput, params: dict) -> dict[str, Ref]:
    """Build the model of one scan (so far: ingest, clean, level set)."""
    return model_steps(scan, params)
