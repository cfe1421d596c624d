"""Robustness of target analysis: damaged / partial / expressive HM08 heads go
through clean -> orient -> landmarks and land near the ground truth, or fail with a clear
MeshError that says what was not found and how to give the landmarks by hand; shapes that
are not heads (sphere, cube, blobs) never give silent garbage.

Heads: the HM08 skin (no remesh, ~8.5k triangles) with exact ground truth from vertex ids,
in a fixed pose (rotation, millimetres, offset), so orientation is part of every check.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError

#: per-landmark tolerance (mm, subject size ~ template size)
TOL = {"nose_tip": 4.0, "nose_bridge": 5.0, "subnasale": 4.0, "upper_lip": 4.0,
       "lower_lip": 4.0, "chin": 5.0, "neck_start": 6.0, "head_top": 6.0,
       "side_extreme_left": 6.0, "side_extreme_right": 6.0,
       "eye_inner_left": 5.0, "eye_inner_right": 5.0, "eye_outer_left": 5.0,
       "eye_outer_right": 5.0, "mouth_corner_left": 4.0, "mouth_corner_right": 4.0,
       "alar_left": 5.0, "alar_right": 5.0}
POSE = dict(rotation=trimesh.transformations.rotation_matrix(
    0.7, [0.3, 1.0, -0.4])[:3, :3].tolist(), unit="mm", offset=[12.0, -30.0, 250.0])


@pytest.fixture(scope="module")
def head_data():
    from anatomorph.tasks.heads.core import load_head_data
    from anatomorph.tasks.sources.core import acquire
    return load_head_data(acquire("anny", "cache/sources"))


def _skin(data, **spec_kw):
    """The posed HM08 skin (open at the neck, no eyeballs): V (target frame), F, truth
    (target frame), canonical->target transform."""
    from anatomorph.tasks.heads.core import Spec, make_head
    h = make_head(data, Spec(gender=0.7, age=0.5, **{**POSE, **spec_kw}))
    Fs = h.F[: data.skin_faces]
    return h.V[: h.n_skin], Fs, h.landmarks, h.T_canonical_to_target


def _canonical(V, T):
    A, t = T[:3, :3], T[:3, 3]
    return np.linalg.solve(A, (V - t).T).T


def _keep(V, F, m):
    u, inv = np.unique(F[m], return_inverse=True)
    return V[u], inv.reshape(-1, 3)


def _analyse(V, F):
    """clean -> orient -> landmarks, as flows/build_model.py runs them (target frame)."""
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.target.landmarks.core import detect_landmarks
    from anatomorph.tasks.target.orient.core import orient
    c = clean_mesh(V, F)
    o = orient(c.V, c.F, n_samples=20000)
    T = o.T_target_to_canonical
    Vc = c.V @ T[:3, :3].T + T[:3, 3]
    L = detect_landmarks(Vc, c.F, filled=c.orig_fid < 0)
    Ti = o.T_canonical_to_target
    return {k: Ti[:3, :3] @ l.position + Ti[:3, 3] for k, l in L.items()}, o


def _check(P, truth, T, skip=(), tol=None):
    s = np.cbrt(np.linalg.det(T[:3, :3]))  # target units per canonical metre
    tol = {**TOL, **(tol or {})}
    err = {k: 1000.0 * np.linalg.norm(P[k] - truth[k]) / s for k in TOL if k not in skip}
    bad = {k: round(e, 1) for k, e in err.items() if e > tol[k]}
    assert not bad, bad
    return err


pytestmark = [pytest.mark.sources, pytest.mark.slow]


def test_open_neck_no_cap(head_data):
    # the skin as generated: open at the neck (clean closes it, as for any scan)
    V, F, truth, T = _skin(head_data)
    P, o = _analyse(V, F)
    _check(P, truth, T)


def test_holes_in_cheek_and_scalp(head_data):
    V, F, truth, T = _skin(head_data)
    Vc = _canonical(V, T)
    C = Vc[F].mean(1)
    cheek = Vc[np.argmin(np.linalg.norm(Vc - [0.06, -0.03, 0.05], axis=1))]
    scalp = Vc[np.argmin(np.linalg.norm(Vc - [0.0, 0.12, 0.02], axis=1))]
    m = (np.linalg.norm(C - cheek, axis=1) > 0.012) & (np.linalg.norm(C - scalp, axis=1) > 0.02)
    assert (~m).sum() >= 15  # real holes (coarse HM08 faces: ~1 cm across on the scalp)
    P, o = _analyse(*_keep(V, F, m))
    _check(P, truth, T)


def test_front_only_face_scan(head_data):
    # the back half removed (X < 0 in the canonical frame): a partial face scan
    V, F, truth, T = _skin(head_data)
    m = _canonical(V, T)[F].mean(1)[:, 0] > 0.0
    P, o = _analyse(*_keep(V, F, m))
    assert o.details["model_fit"]["partial"]  # the face half of the shape model fitted
    _check(P, truth, T, skip=("side_extreme_left", "side_extreme_right", "head_top"))


def test_open_mouth(head_data):
    V, F, truth, T = _skin(head_data, expressions={"jawOpen": 1.0})
    P, o = _analyse(V, F)
    # the jaw drops ~35 mm: the chin (gnathion, a fixed vertex) and the rule's chin part
    _check(P, truth, T, tol={"chin": 10.0, "neck_start": 10.0, "lower_lip": 5.0})


def test_closed_eyes(head_data):
    V, F, truth, T = _skin(head_data, expressions={"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0})
    P, o = _analyse(V, F)
    _check(P, truth, T)


# ------------------------------------------------------------------ not heads
def _blob(seed, symmetric=True):
    m = trimesh.creation.icosphere(subdivisions=3)
    V = np.asarray(m.vertices)
    rng = np.random.default_rng(seed)
    r = np.ones(len(V))
    for _ in range(10):
        c = rng.normal(size=3)
        c /= np.linalg.norm(c)
        a, w = rng.uniform(0.2, 0.5), rng.uniform(0.3, 0.6)
        for cc in ((c, c * [1, 1, -1]) if symmetric else (c,)):
            r += a * np.exp(-np.sum((V - cc) ** 2, 1) / w ** 2)
    return V * r[:, None] * [0.09, 0.11, 0.075], np.asarray(m.faces, dtype=np.int64)


@pytest.mark.parametrize("shape", ["sphere", "cube", "blob"])
def test_no_symmetry_plane_raises(shape):
    from anatomorph.tasks.target.orient.core import orient
    if shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    elif shape == "cube":
        m = trimesh.creation.box(extents=(0.2, 0.2, 0.2)).subdivide().subdivide()
    if shape == "blob":
        V, F = _blob(0, symmetric=False)
    else:
        V, F = np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)
    with pytest.raises(MeshError, match="symmetry plane.*landmarks.json.*anatomorph rerun"):
        orient(V, F, n_samples=10000)


@pytest.mark.parametrize("seed", [0, 3])
def test_symmetric_blob_no_nose_raises(seed):
    # one clear symmetry plane but no nose: orient (confidence threshold) or landmarks
    # (no nose shape on the profile) must refuse, naming the nose
    from anatomorph.tasks.target.landmarks.core import detect_landmarks
    from anatomorph.tasks.target.orient.core import orient
    V, F = _blob(seed)
    with pytest.raises(MeshError, match="nose.*landmarks.json.*anatomorph rerun"):
        o = orient(V, F, n_samples=10000)
        T = o.T_target_to_canonical
        detect_landmarks(V @ T[:3, :3].T + T[:3, 3], F)


def test_min_confidence_parameter():
    # the threshold is a parameter: a blob's nose is never trusted at 0.9, and 0 disables it
    from anatomorph.tasks.target.orient.core import orient
    V, F = _blob(5)
    with pytest.raises(MeshError, match=r"not found reliably \(confidence .* < "
                                        r"orient.min_confidence 0.9\)"):
        orient(V, F, n_samples=10000, min_confidence=0.9)
    o = orient(V, F, n_samples=10000, min_confidence=0.0)
    assert 0.0 <= o.confidence <= 1.0
