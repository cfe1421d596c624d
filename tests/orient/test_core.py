"""anatomorph.tasks.target.orient (§5): symmetry plane, nose, canonical frame."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.orient import core


def _rotation(seed):
    q = np.random.default_rng(seed).normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def synthetic_head(subdivisions=5):
    """Egg (taller above than below, deeper than wide) with a nose ridge below the
    middle of the front, symmetric about Z = 0; canonical axes by construction.
    Returns V, F, nose apex (3,)."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    D = np.asarray(m.vertices, dtype=np.float64)
    F = np.asarray(m.faces, dtype=np.int64)
    x, y, z = D.T
    up = np.where(y > 0, 0.125, 0.08)
    back = np.where(x > 0, 0.095, 0.13)  # the back of the head is deeper than the face
    E = np.stack([back * x, up * y, 0.08 * z], 1)
    r = np.linalg.norm(E, axis=1)
    phi = np.arctan2(y, x)  # angle in the XY plane from +X
    psi = np.arcsin(np.clip(z, -1, 1))
    dphi = phi + 0.2  # nose centred 0.2 rad below the +X direction
    sig = np.where(dphi > 0, 0.28, 0.12)  # long dorsum above the tip, short base below
    across = np.exp(-0.5 * (psi / 0.12) ** 2) * (x > 0)
    bump = 0.028 * np.exp(-0.5 * (dphi / sig) ** 2) * across
    # dents: the nasion above the dorsum and the subnasale below the tip
    dent = (0.008 * np.exp(-0.5 * ((dphi - 0.55) / 0.1) ** 2)
            + 0.006 * np.exp(-0.5 * ((dphi + 0.25) / 0.06) ** 2)) * across
    V = E * ((r + bump - dent) / r)[:, None]
    apex = V[np.argmax(bump)]
    return V, F, apex


def _true_axes(V, F, apex):
    c, _, _ = core.thin_shell_inertia(V, F)
    X = apex - c
    X[2] = 0
    X /= np.linalg.norm(X)
    Z = np.array([0, 0, 1.0])
    return np.stack([X, np.cross(Z, X), Z])


def _axis_errors(A, R_true_rows):
    Rr = A / np.cbrt(np.linalg.det(A))
    return np.degrees(np.arccos(np.clip((Rr * R_true_rows).sum(1), -1, 1)))


def test_synthetic_head_any_pose_axes_within_1_degree():
    V, F, apex = synthetic_head()
    truth = _true_axes(V, F, apex)
    for seed, s in ((0, 1.0), (1, 100.0), (2, 0.02)):
        R = _rotation(seed)
        t = np.random.default_rng(seed).uniform(-2, 2, 3) * s
        Vt = s * V @ R.T + t
        o = core.orient(Vt, F, align_to_reference=False, fit_model=False)
        err = _axis_errors(o.T_target_to_canonical[:3, :3], truth @ R.T)
        assert err.max() < 1.0, err
        assert np.allclose(o.T_target_to_canonical @ o.T_canonical_to_target, np.eye(4), atol=1e-9)
        assert abs(o.plane_normal @ (R @ [0, 0, 1.0])) > np.cos(np.radians(0.5))
        assert np.linalg.norm(o.nose_tip - (s * R @ apex + t)) < 0.01 * s
        assert 0 < o.confidence <= 1
        assert abs(o.profile[:, 2]).max() < 1e-6  # the profile lies in Z = 0


def test_synthetic_head_with_reference_fit_keeps_the_symmetry_plane():
    V, F, apex = synthetic_head(4)
    R = _rotation(5)
    o = core.orient(V @ R.T, F)
    A = o.T_target_to_canonical[:3, :3]
    z = A[2] / np.linalg.norm(A[2])
    assert abs(z @ (R @ [0, 0, 1.0])) > np.cos(np.radians(1))
    Xn = o.nose_tip_canonical
    assert Xn[0] > 0.05  # the nose is forward


def test_sphere_and_cube_raise(make_sphere, cube):
    V, F = make_sphere(4)
    with pytest.raises(MeshError, match="landmarks.json"):
        core.orient(V, F)
    V, F = cube
    V, F = trimesh.remesh.subdivide_to_size(V, F, 0.05)
    with pytest.raises(MeshError, match="symmetry|nose"):
        core.orient(V, F)


def test_asymmetric_blob_raises():
    m = trimesh.creation.icosphere(subdivisions=4)
    D = np.asarray(m.vertices)
    rng = np.random.default_rng(0)
    V = D * (1 + 0.3 * np.sin(3 * D[:, :1] + 1) * np.cos(2 * D[:, 1:2] + 0.5)
             + 0.2 * D[:, 2:] * D[:, :1] + 0.01 * rng.random((len(D), 1)))
    with pytest.raises(MeshError):
        core.orient(V, np.asarray(m.faces))


def test_plane_section_of_a_sphere(make_sphere):
    V, F = make_sphere(4)
    loops, closed = core.plane_section(V, F, np.zeros(3), np.array([0, 0, 1.0]))
    assert len(loops) == 1 and closed[0]
    assert np.allclose(np.linalg.norm(loops[0], axis=1), 1.0, atol=2e-3)


# ------------------------------------------------------------------ HM08 heads
@pytest.fixture(scope="module")
def head_data(tmp_path_factory):
    from anatomorph.tasks.heads import core as heads
    from anatomorph.tasks.sources.core import acquire

    cache = os.environ.get("ANATOMORPH_CACHE")
    root = Path(cache) / "sources" if cache else tmp_path_factory.mktemp("sources")
    return heads.load_head_data(acquire("anny", root))


@pytest.mark.sources
def test_hm08_heads_random_pose(head_data):
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.heads import core as heads

    # seed 3: wide blunt nose (the nose frame was 46° off); seed 15 (remeshed): the nose
    # frame was upside down and backward. Both must come out within 2° (the orientation goal).
    for seed in (3, 15):
        h = heads.make_head(head_data, heads.random_spec(seed, remesh=(seed % 2 == 1),
                                                        pose="random",
                                                        modifiers=head_data.modifiers))
        cl = clean_mesh(h.V, h.F)
        o = core.orient(cl.V, cl.F)
        T = h.T_canonical_to_target
        s = np.cbrt(np.linalg.det(T[:3, :3]))
        err = _axis_errors(o.T_target_to_canonical[:3, :3], (T[:3, :3] / s).T)
        assert err.max() < 2.0, err
        assert 0.9 < o.scale * s < 1.1  # template size vs this head's size
        assert np.linalg.norm(o.nose_tip - h.landmarks["nose_tip"]) < 0.01 * s
        assert o.details["model_fit"]["use"]


@pytest.mark.sources
def test_reference_profile_matches_the_neutral_head(head_data):
    from anatomorph.tasks.heads import core as heads

    h = heads.make_head(head_data, heads.NEUTRAL_SPEC)
    Vc = h.canonical()
    Fs = h.F[(h.F < h.n_skin).all(1)]
    # the reference's nose tip is the neutral head's pronasale: its most forward skin vertex
    # on the symmetry plane (the template's nose-tip landmark is the HM08 vertex the rule
    # finds most often over varied heads; on the flat HM08 tip it is a neighbour lying
    # within 0.1 mm of the same depth)
    mid = np.flatnonzero((np.abs(Vc[: h.n_skin, 2]) < 1e-6) & (Vc[: h.n_skin, 1] > h.landmarks["chin"][1])
                         & (Vc[: h.n_skin, 1] < h.landmarks["nose_bridge"][1]))
    tip = Vc[mid[np.argmax(Vc[mid, 0])]]
    assert np.linalg.norm(tip - h.landmarks["nose_tip"]) < 0.004
    ref = core.reference_profile_from_head(Vc, Fs, tip)
    assert np.allclose(ref["nose_tip"], core.REFERENCE_PROFILE["nose_tip"], atol=1e-6)
    assert np.abs(np.asarray(ref["profile"]) - core.REFERENCE_PROFILE["P"]).max() < 1e-5


# ------------------------------------------------------------------ shape model
def test_shape_model_is_symmetric_and_fit_recovers_a_similarity():
    from scipy.spatial import cKDTree

    from anatomorph.tasks.target.orient.shape_model import fit_shape_model, rodrigues

    m = core.SHAPE_MODEL
    assert m is not None and m["M"].shape[1] == 3 and m["B"].shape[1:] == m["M"].shape
    # left/right symmetric: the mirrored mean lies on the mean
    d, _ = cKDTree(m["M"]).query(m["M"] * [1, 1, -1])
    assert np.median(d) < 0.004
    a = np.zeros(len(m["B"]))
    a[:3] = (0.8, -0.5, 0.3)
    R = rodrigues(np.radians(6.0) * np.array([0, 0, 1.0]))
    Y = 1.08 * (m["M"] + np.tensordot(a, m["B"], 1)) @ R.T + [0.004, -0.003, 0]
    r = fit_shape_model(Y, m["Mn"] @ R.T, cKDTree(Y), m, np.eye(3), keep=1.0)
    ang = np.degrees(np.arctan2(r["R"][1, 0], r["R"][0, 0]))
    assert abs(ang - 6.0) < 0.2 and abs(r["s"] - 1.08) < 0.01
    assert r["frac"] > 0.95
