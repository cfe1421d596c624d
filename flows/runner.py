"""Run a flow the cheap way when possible.

First the flow's wiring is replayed in *resolve* mode: every step looks up its cache key
and, if every one is a verified hit, the run is complete without orchestration (offline,
that saves the ~10 s a temporary Prefect server costs to start). Otherwise — or always,
with ``orchestrate="always"`` or a configured ``PREFECT_API_URL`` (a dashboard) — the
flow runs under Prefect, each step a task (hits finish in state ``Cached``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from anatomorph.tasks.steps import NeedsCompute, RunEvent, resolving, run_context
from anatomorph.tasks.store import Store


@dataclass
class FlowRun:
    outputs: dict
    events: list[RunEvent] = field(default_factory=list)
    orchestrated: bool = False
    seconds: float = 0.0
    first_miss: str = ""
    flow_run_id: str = ""  # the Prefect flow run (orchestrated runs only)


def run_flow(flow_obj: Any, kwargs: dict, *, store: Store, slot: str, orchestrate: str = "auto",
             on_event: Callable[[RunEvent], None] | None = None,
             preflight: Callable[[], None] | None = None) -> FlowRun:
    """Run ``flow_obj(**kwargs)``; ``preflight`` (e.g. validating the input file) is
    called before a Prefect server is started, so bad input fails in a second."""
    t0 = time.perf_counter()
    store.sweep_temp()
    first_miss = ""
    if orchestrate == "auto" and not os.environ.get("PREFECT_API_URL"):
        with resolving(store, slot) as rc:
            try:
                outs = flow_obj.fn(**kwargs)
            except NeedsCompute as e:
                first_miss = f"{e.step} ({e.why})"
                if preflight and not rc.events:  # the very first step is missing
                    preflight()
            else:
                for ev in rc.events:
                    if on_event:
                        on_event(ev)
                return FlowRun(outs, rc.events, False, time.perf_counter() - t0)
    elif preflight:
        preflight()
    from anatomorph.flows._runtime import prefect_api

    with prefect_api():
        with run_context(store, slot, on_event=on_event) as rc:
            state = flow_obj(**kwargs, return_state=True)
            outs = state.result()  # raises the flow's exception, as a plain call would
    return FlowRun(outs, rc.events, True, time.perf_counter() - t0, first_miss,
                   str(state.state_details.flow_run_id or ""))
