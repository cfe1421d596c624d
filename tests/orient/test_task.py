"""The cached ``orient`` step with a given frame (orient.frame)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.steps import run_context
from anatomorph.tasks.store import Store
from anatomorph.tasks.errors import InputError
from anatomorph.tasks.target.orient.task import orient


def test_given_frame_is_used_as_is_and_checked():
    m = trimesh.creation.icosphere(subdivisions=2)
    store = Store()
    mesh = store.put_mesh(np.asarray(m.vertices) * 100.0, np.asarray(m.faces, np.int64))
    th = 0.3
    T = np.eye(4)
    T[:3, :3] = 0.01 * np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    T[:3, 3] = [0.1, -0.2, 0.3]
    with run_context(store, "test-orient-frame", mode="direct"):
        out = orient(mesh=mesh, frame=T.tolist())
        o = store.load_json(out["orientation"])
        assert np.allclose(o["T_target_to_canonical"], T)
        assert np.allclose(np.asarray(o["T_canonical_to_target"]) @ T, np.eye(4))
        assert o["scale"] == pytest.approx(0.01) and o["details"]["given_frame"]
        shear = T.copy()
        shear[0, 1] += 0.005
        for bad in ([[1, 0], [0, 1]], shear.tolist(), (-T).tolist()):
            with pytest.raises(InputError, match="orient.frame"):
                orient(mesh=mesh, frame=bad)
