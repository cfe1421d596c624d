"""A mesh that is not a humanoid head, let through the orientation's own rule
(``orient.min_confidence=0``), reaches the analysis and is refused by it: exit code 2,
one line saying so, nothing published.

The mesh is the procedural four-legged shape of bench/devset.py's first
``negative_animal`` case (``tasks.heads.shapes.animal_shape`` and ``random_pose``, seed
14000). With the orientation's rule relaxed this shape is oriented and given landmarks,
so only the analysis stands between it and a model.
"""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.flows.cli import main

SEED = 14000


@pytest.fixture(scope="module")
def animal_ply(tmp_path_factory):
    from anatomorph.tasks.heads.shapes import animal_shape, random_pose
    from anatomorph.tasks.store import encode_ply

    rng = np.random.default_rng(SEED)
    V, F = animal_shape(rng)
    T, _ = random_pose(rng)
    p = tmp_path_factory.mktemp("scans") / "animal.ply"
    p.write_bytes(encode_ply(V @ T[:3, :3].T + T[:3, 3], F))
    return p


@pytest.mark.sources
def test_non_head_past_the_orientation_rule_is_refused_by_the_analysis(
        tmp_path, prefect_server, capsys, animal_ply):
    out = tmp_path / "out"
    base = ["run", str(animal_ply), "--out", str(out), "--until", "landmarks"]
    # the orientation's own rule refuses it first ...
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "orient.min_confidence" in err and "not sure of this head" not in err, err
    # ... relaxed, it is oriented and given landmarks, and the analysis refuses it
    assert main(base + ["--set", "orient.min_confidence=0"]) == 2
    err = capsys.readouterr().err
    steps = [x for x in err.splitlines() if x.strip().startswith(("orient ", "landmarks ", "analysis "))]
    assert any(x.split()[:2] == ["landmarks", "ran"] for x in steps), err
    line = [x for x in err.splitlines() if "not sure of this head" in x]
    assert len(line) == 1 and line[0].startswith("anatomorph: error:"), err
    assert "no clear face" in line[0] and "accept_low_confidence" in line[0], line[0]
    assert not (out / "animal").exists()  # nothing published
