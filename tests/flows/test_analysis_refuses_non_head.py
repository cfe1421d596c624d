"""A mesh that is not a humanoid head, let through the orientation's own rule
(``orient.min_confidence=0``), reaches the analysis and is refused by it: exit code 2,
one line saying so, nothing published.

The mesh is the procedural four-legged shape of bench/devset.py (``animal_shape`` and
``random_pose``, the first ``negative_animal`` case, seed 14000), rebuilt here: bench/ is
not a package the tests may import. With the orientation's rule relaxed this shape is
oriented and given landmarks, so only the analysis stands between it and a model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flows.cli import main

SEED = 14000
POSE_UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0, "inch": 1000.0 / 25.4}


def _smooth_union_sdf(P, prims, k):
    d = None
    for kind, *a in prims:
        if kind == "ell":
            c, r = np.asarray(a[0]), np.asarray(a[1])
            di = (np.linalg.norm((P - c) / r, axis=1) - 1.0) * r.min()
        else:  # capsule from a[0] to a[1], radius a[2]
            pa, pb, rad = np.asarray(a[0]), np.asarray(a[1]), a[2]
            ba = pb - pa
            h = np.clip(((P - pa) @ ba) / (ba @ ba), 0, 1)
            di = np.linalg.norm(P - pa - h[:, None] * ba, axis=1) - rad
        if d is None:
            d = di
        else:
            h = np.clip(0.5 + 0.5 * (di - d) / k, 0, 1)
            d = di * (1 - h) + d * h - k * h * (1 - h)
    return d


def _sdf_mesh(prims, res, k):
    from skimage.measure import marching_cubes

    box = []
    for kind, *a in prims:
        if kind == "ell":
            box += [np.asarray(a[0]) - a[1], np.asarray(a[0]) + a[1]]
        else:
            box += [np.asarray(a[0]) - a[2], np.asarray(a[0]) + a[2],
                    np.asarray(a[1]) - a[2], np.asarray(a[1]) + a[2]]
    lo = np.min(box, 0) - k - 3 * res
    hi = np.max(box, 0) + k + 3 * res
    axes = [np.arange(lo[i], hi[i], res) for i in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    d = _smooth_union_sdf(G, prims, k).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    V, F, _, _ = marching_cubes(d, 0.0, spacing=(res, res, res))
    return V + lo, F[:, ::-1].astype(np.int64)


def _animal(rng):
    """Trunk, four legs, neck, head, snout, ears, tail (metres), as bench/devset.py."""
    L = rng.uniform(0.5, 0.9)
    H = rng.uniform(0.35, 0.6)
    r = L * rng.uniform(0.22, 0.3)
    y0 = H + r * 0.6
    prims = [("ell", [0, y0, 0], [L / 2, r, r * 0.85])]
    for sx in (-1, 1):
        for sz in (-1, 1):
            top = [sx * L * 0.35, y0 - r * 0.3, sz * r * 0.5]
            prims.append(("cap", top, [top[0] + rng.uniform(-0.03, 0.03), 0.03, top[2]], r * 0.22))
    nk = [L / 2 + r * 0.4, y0 + r * rng.uniform(0.8, 1.4), 0]
    prims.append(("cap", [L * 0.4, y0 + r * 0.3, 0], nk, r * 0.35))
    hr = r * rng.uniform(0.55, 0.75)
    prims.append(("ell", nk, [hr * 1.1, hr * 0.8, hr * 0.7]))
    prims.append(("cap", nk, [nk[0] + hr * 1.4, nk[1] - hr * 0.4, 0], hr * 0.4))
    for sz in (-1, 1):
        prims.append(("cap", [nk[0] - hr * 0.3, nk[1] + hr * 0.5, sz * hr * 0.4],
                      [nk[0] - hr * 0.6, nk[1] + hr * 1.1, sz * hr * 0.8], hr * 0.12))
    prims.append(("cap", [-L / 2, y0 + r * 0.2, 0], [-L / 2 - L * 0.35, y0 - r * 0.5, 0], r * 0.08))
    return _sdf_mesh(prims, res=L / 60, k=r * 0.25)


def _pose(rng):
    """A random similarity (rotation uniform on SO(3), unit, scale, offset), as bench/devset.py."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    unit = str(rng.choice(list(POSE_UNITS) + ["odd"]))
    u = (math.exp(rng.uniform(math.log(0.02), math.log(500.0))) if unit == "odd"
         else POSE_UNITS[unit])
    s = u * math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
    return s * R, rng.uniform(-1, 1, 3) * 0.3 * s


@pytest.fixture(scope="module")
def animal_ply(tmp_path_factory):
    from tasks.store import encode_ply

    rng = np.random.default_rng(SEED)
    V, F = _animal(rng)
    A, t = _pose(rng)
    p = tmp_path_factory.mktemp("scans") / "animal.ply"
    p.write_bytes(encode_ply(V @ A.T + t, F))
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
