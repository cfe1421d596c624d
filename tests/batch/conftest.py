import math
import os
from pathlib import Path

import pytest


def _rot(axis: str, deg: float):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {"x": [[1, 0, 0], [0, c, -s], [0, s, c]],
            "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
            "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]


#: small HM08 heads (8.8k triangles) that the current pipeline handles (each checked with
#: `anatomorph run`): gender/age variations, cm or mm, small rotations and offsets
HEAD_SPECS = {
    "a": dict(gender=0.3, age=0.4, unit="cm", rotation=_rot("y", 30), offset=[3.0, -40.0, 12.0]),
    "b": dict(gender=0.8, age=0.5, unit="mm", rotation=_rot("y", -20)),
    "c": dict(gender=0.5, age=0.7, unit="cm", rotation=_rot("x", 10)),
    "d": dict(gender=0.1, age=0.3, unit="mm", rotation=_rot("z", 15), offset=[10.0, 5.0, -3.0]),
    "e": dict(gender=0.6, age=0.6, unit="cm"),
}


@pytest.fixture(scope="session")
def batch_heads():
    """``{key: (V, F)}`` for :data:`HEAD_SPECS`."""
    from anatomorph.tasks.heads.core import Spec, load_head_data, make_head
    from anatomorph.tasks.sources.core import acquire

    data = load_head_data(acquire("anny", Path(os.environ["ANATOMORPH_CACHE"]) / "sources"))
    out = {}
    for k, kw in HEAD_SPECS.items():
        h = make_head(data, Spec(**kw))
        out[k] = (h.V, h.F)
    return out
