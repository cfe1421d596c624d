import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def hm08_head():
    """An HM08 test head (8.8k triangles, centimetres, turned away from the canonical
    pose) with its ground truth (``tasks.heads.core.Head``)."""
    from anatomorph.tasks.heads.core import Spec, load_head_data, make_head
    from anatomorph.tasks.sources.core import acquire

    tree = acquire("anny", Path(os.environ["ANATOMORPH_CACHE"]) / "sources")
    c, s = 0.8660254037844387, 0.5  # 30 degrees about Y
    spec = Spec(gender=0.3, age=0.4, unit="cm", rotation=[[c, 0, s], [0, 1, 0], [-s, 0, c]],
                offset=[3.0, -40.0, 12.0])
    return make_head(load_head_data(tree), spec)


@pytest.fixture(scope="session")
def head_ply(tmp_path_factory, hm08_head):
    """:func:`hm08_head` as a PLY scan file."""
    from anatomorph.tasks.store import encode_ply

    p = tmp_path_factory.mktemp("scans") / "head.ply"
    p.write_bytes(encode_ply(hm08_head.V, hm08_head.F))
    return p
