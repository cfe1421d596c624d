"""Cached ``head`` step: one generated HM08 head (the demo head, or test heads) with its
ground truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from anatomorph.templates import template_file
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.heads import core
from anatomorph.tasks.sources import core as sources_core
from anatomorph.tasks.sources.task import sources_root

_LANDMARKS = str(template_file("hm08_landmarks.json"))

#: the demo head's spec, as the JSON parameter the step takes
DEMO_SPEC_DICT = json.loads(core.DEMO_SPEC.to_json())

_DATA: dict[str, core.HeadData] = {}


def head_data(store) -> core.HeadData:
    """Parsed HM08 data (once per process)."""
    tree = sources_core.acquire("anny", sources_root(store))
    key = str(tree)
    if key not in _DATA:
        _DATA[key] = core.load_head_data(tree)
    return _DATA[key]


@step("head", 1, extra_modules=(_LANDMARKS,))
def head(ctx, sources: Ref, spec: dict) -> dict:
    """Generate the head ``spec`` describes (target frame and units) and its ground
    truth (landmark positions, landmark vertex ids, canonical->target similarity)."""
    ctx.store.get_bytes(sources)  # the manifest must exist and verify
    h = core.make_head(head_data(ctx.store), core.Spec(**spec))
    ctx.log(f"{len(h.V)} vertices, {len(h.F)} triangles, unit {h.spec.unit}")
    truth = {
        "spec": dataclasses.asdict(h.spec),
        "landmarks": {k: [float(x) for x in v] for k, v in h.landmarks.items()},
        "landmark_vid": {k: int(v) for k, v in h.landmark_vid.items()},
        "T_canonical_to_target": h.T_canonical_to_target.tolist(),
        "n_skin": int(h.n_skin),
    }
    return {"mesh": ctx.store.put_mesh(h.V, h.F, hm08_vid=h.hm08_vid), "truth": ctx.store.put_json(truth)}
