"""The rig's picture is the ``rig_preview`` step (``tasks/previews/rig.py``), drawn from
the ``rig`` step's .glb bytes read back: the asked targets the rig has, the same picture for a rig
written in a target's frame (given ``to_target``) as for the canonical one, one line
for bytes that are no .glb."""

from __future__ import annotations

import io

import numpy as np
import pytest

from anatomorph.tasks.simulation.rig import core
from tests.rig.test_core import _mesh, _targets


def _similarity():
    c, s_ = np.cos(0.4), np.sin(0.4)
    T = np.eye(4)
    T[:3, :3] = 1000.0 * np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])
    T[:3, 3] = [1.0, 2.0, -3.0]
    return T, (lambda X: X @ T[:3, :3].T + T[:3, 3])


def test_rig_preview_draws_the_glb_read_back(tmp_path):
    import matplotlib.image as mpimg

    from anatomorph.tasks.errors import InputError
    from anatomorph.tasks.previews.rig import preview_png, rig_preview
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store

    V, F = _mesh()
    shapes = _targets(V)
    T, tgt = _similarity()
    glb = core.glb_bytes(V, F, shapes)
    store = Store(tmp_path / "cache")
    with run_context(store, "rig", mode="direct"):
        a = rig_preview(glb=store.put_bytes(glb, "file", ".glb"), preview_targets=["wide", "nope"])
        b = rig_preview(glb=store.put_bytes(core.glb_bytes(tgt(V), F, [(n, tgt(X)) for n, X in shapes]),
                                            "file", ".glb"),
                        to_target=T.tolist(), preview_targets=["wide"])
        with pytest.raises(InputError, match="rig"):
            rig_preview(glb=store.put_bytes(b"not a glb", "file", ".glb"))
    back = core.read_glb(glb)
    want = preview_png(back["V"], back["F"], [("wide", back["V"] + back["targets"]["wide"])],
                       title="rig.glb: 3 morph targets")
    assert store.get_bytes(a["preview"]) == want  # only the targets the rig has
    A, B = (mpimg.imread(io.BytesIO(store.get_bytes(r["preview"]))) for r in (a, b))
    assert A.shape == B.shape
    assert np.abs(A - B).mean() < 2e-3
