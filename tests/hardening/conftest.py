import math
import os
from pathlib import Path

import pytest


def _rot_y(deg: float):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[c, 0, s], [0, 1, 0], [-s, 0, c]]


#: three small HM08 heads (8.8k triangles) the pipeline handles (the specs of tests/batch)
HEADS = {
    "a": dict(gender=0.3, age=0.4, unit="cm", rotation=_rot_y(30), offset=[3.0, -40.0, 12.0]),
    "b": dict(gender=0.8, age=0.5, unit="mm", rotation=_rot_y(-20)),
    "e": dict(gender=0.6, age=0.6, unit="cm"),
}


@pytest.fixture(scope="session")
def hardening_heads():
    """``{key: PLY bytes}`` of :data:`HEADS`."""
    from anatomorph.tasks.store import encode_ply
    from anatomorph.tasks.heads.core import Spec, load_head_data, make_head
    from anatomorph.tasks.sources.core import acquire

    data = load_head_data(acquire("anny", Path(os.environ["ANATOMORPH_CACHE"]) / "sources"))
    return {k: encode_ply(*(lambda h: (h.V, h.F))(make_head(data, Spec(**kw)))) for k, kw in HEADS.items()}
