"""The demo flow: build the built-in demo head from the pinned sources, then run the
per-target flow on it."""

from __future__ import annotations

from prefect import flow

from anatomorph.flows.build_model import model_steps
from anatomorph.tasks.steps import FileInput, current_run
from anatomorph.tasks.store import Ref
from anatomorph.tasks.heads.task import DEMO_SPEC_DICT, head
from anatomorph.tasks.sources.task import pin_params, sources

DEMO_STEPS = (sources, head)


@flow(name="demo", log_prints=False, validate_parameters=False)
def demo(params: dict, edits: dict | None = None, until: str | None = None) -> dict[str, Ref]:
    """Demo head (HM08 variant with known landmarks) -> the per-target DAG."""
    src = sources(**pin_params("anny"))
    h = head(sources=src["manifest"], spec=DEMO_SPEC_DICT)
    store = current_run().store
    scan = FileInput(path=str(store.path(h["mesh"])), digest=h["mesh"].digest)
    outs = model_steps(scan, params, edits, until)
    return {**outs, "demo_head": h["mesh"], "truth": h["truth"]}
