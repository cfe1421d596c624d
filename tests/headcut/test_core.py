"""anatomorph.tasks.target.headcut: find the head on a body/bust and cut at the neck."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.headcut import core


def _revolve(profile, sections=48):
    """Closed surface of revolution about +Z from (radius, z) points (ends on the axis)."""
    m = trimesh.creation.revolve(np.asarray(profile, dtype=np.float64), sections=sections)
    V = np.asarray(m.vertices, dtype=np.float64)
    F = np.asarray(m.faces, dtype=np.int64)
    if m.volume < 0:
        F = F[:, ::-1]
    return V, F


def _head_neck_torso(neck_top=0.09, neck_bottom=0.0):
    # torso (r 0.18) from z -0.6 to -0.05, shoulders to the neck (r 0.05), head sphere r 0.1
    prof = [(0.0, -0.6), (0.18, -0.6), (0.18, -0.08), (0.12, -0.03), (0.05, neck_bottom)]
    prof += [(0.05, neck_top)]
    c = neck_top + np.sqrt(0.1 ** 2 - 0.05 ** 2)
    # sphere arc from the neck join (angle below the equator) to the top
    a0 = -np.arccos(0.05 / 0.1)
    for a in np.linspace(a0, np.pi / 2, 30)[1:]:
        prof.append((max(0.1 * np.cos(a), 0.0), c + 0.1 * np.sin(a)))
    prof[-1] = (0.0, prof[-1][1])
    return _revolve(prof), c


def _random_rigid(V, seed, scale=1.0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    t = rng.uniform(-1, 1, 3)
    return scale * V @ R.T + t, R, t


def test_cut_lies_on_the_neck_any_pose():
    (V, F), c = _head_neck_torso()
    for seed, s in ((0, 1.0), (1, 37.0), (2, 0.01)):
        Vt, R, t = _random_rigid(V, seed, s)
        r = core.extract_head(Vt, F)
        assert r.cut
        z = R.T @ ((r.plane_point - t) / s)  # back to the model frame
        nz = R.T @ r.plane_normal
        assert -0.005 <= z[2] <= 0.1, z
        assert nz[2] > 0.99  # normal toward the head (+Z)
        Vk = ((r.V - t) / s) @ R
        assert Vk[:, 2].min() > -0.01 and Vk[:, 2].max() == pytest.approx(c + 0.1, abs=1e-3)
        assert 0.5 < r.area_removed_frac < 0.95 and "cut" in r.description
        # closed, index maps consistent
        E = np.sort(np.concatenate([r.F[:, [0, 1]], r.F[:, [1, 2]], r.F[:, [2, 0]]]), 1)
        _, cnt = np.unique(E, axis=0, return_counts=True)
        assert (cnt == 2).all()
        ok = r.orig_vid >= 0
        assert np.array_equal(r.V[ok], Vt[r.orig_vid[ok]])
        assert r.kept_faces.sum() == (r.orig_fid >= 0).sum()


def test_head_only_is_unchanged():
    # sphere on a short neck stub, nothing below: already a head
    a0 = -np.arccos(0.05 / 0.1)
    c = 0.09 + np.sqrt(0.1 ** 2 - 0.05 ** 2)
    prof = [(0.0, 0.0), (0.05, 0.0), (0.05, 0.09)]
    prof += [(max(0.1 * np.cos(a), 0.0), c + 0.1 * np.sin(a)) for a in np.linspace(a0, np.pi / 2, 30)[1:]]
    prof[-1] = (0.0, prof[-1][1])
    V, F = _revolve(prof)
    r = core.extract_head(V, F)
    assert not r.cut and r.area_removed_frac == 0.0 and "nothing cut" in r.description
    assert np.array_equal(r.V, V) and np.array_equal(r.F, F)


def test_shoulder_stub_is_cut():
    # a bust cut just below the shoulders: a steep, short cone (less area per length than
    # the head, but wider than it) below the neck, closed by a disk
    a0 = -np.arccos(0.05 / 0.1)
    c = 0.09 + np.sqrt(0.1 ** 2 - 0.05 ** 2)
    prof = [(0.0, -0.15), (0.11, -0.15), (0.05, 0.0), (0.05, 0.09)]
    prof += [(max(0.1 * np.cos(a), 0.0), c + 0.1 * np.sin(a))
             for a in np.linspace(a0, np.pi / 2, 30)[1:]]
    prof[-1] = (0.0, prof[-1][1])
    V, F = _revolve(prof)
    Vt, R, t = _random_rigid(V, 3, 2.0)
    r = core.extract_head(Vt, F)
    assert r.cut, r.details  # (the closing disk alone may count as shoulders: rule 3)
    z = R.T @ ((r.plane_point - t) / 2.0)
    assert -0.03 <= z[2] <= 0.09, z  # on the neck
    assert (R.T @ r.plane_normal)[2] > 0.99


def test_stub_rule_on_profiles():
    # from the head end: a head (girth up to 10, width up to 1.0), a neck (girth 5, width
    # 0.5), then a stub wider than the head (1.2) with less girth (8), then the closing cap
    g = np.array([2, 6, 9, 10, 10, 9, 8, 6, 5, 5, 6, 7, 8, 8, 8, 30.0])
    wd = np.array([.3, .7, .9, 1., 1., .95, .8, .6, .5, .5, .7, .9, 1.1, 1.2, 1.2, 1.2])
    opts = dict(stub_neck_ratio=0.75, stub_width_ratio=1.05, min_head_frac=0.35,
                max_head_frac=0.8)
    assert core._stub_candidate(g, wd, **opts) == 8
    # nothing below the neck wider than the head: no stub (a head on a neck stub)
    assert core._stub_candidate(g, np.minimum(wd, 0.9), **opts) is None
    # no narrowing (a neck stub read from its capped end): no stub
    assert core._stub_candidate(g, np.maximum(wd, 0.95), **opts) is None


def test_sphere_and_errors(make_sphere):
    V, F = make_sphere(3)
    assert not core.extract_head(V, F).cut
    with pytest.raises(MeshError):
        core.extract_head(V, F[:2])


@pytest.fixture(scope="module")
def anny_tree(tmp_path_factory):
    from anatomorph.tasks.sources.core import acquire

    cache = os.environ.get("ANATOMORPH_CACHE")
    root = Path(cache) / "sources" if cache else tmp_path_factory.mktemp("sources")
    return acquire("anny", root)


@pytest.mark.sources
def test_hm08_head_nothing_big_cut(anny_tree):
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.heads import core as heads

    data = heads.load_head_data(anny_tree)
    # 8: a near-neck slab of two pieces must stay rejected; 2008: a wide neck, where the
    # narrowest section runs through the face (rule 4b: what lies beyond is no body)
    for seed in (3, 4, 8, 2008):
        h = heads.make_head(data, heads.random_spec(seed, pose="random", modifiers=data.modifiers))
        cl = clean_mesh(h.V, h.F)
        r = core.extract_head(cl.V, cl.F)
        assert r.area_removed_frac < 0.05, r.description


def test_face_only_scan_is_not_cut():
    """The front half of a head on shoulders, its open back closed by hole filling: the
    filled opening faces sideways of the long axis, so nothing is cut (rule 0); a whole
    bust with its open bottom filled is still cut at the neck."""
    from anatomorph.tasks.target.clean.core import clean_mesh

    (V, F), _ = _head_neck_torso()
    front = F[V[F].mean(1)[:, 0] > 0.0]
    c = clean_mesh(V, front)
    filled = c.orig_fid < 0
    assert filled.any()
    r = core.extract_head(c.V, c.F, filled=filled)
    assert not r.cut and "face-only" in r.description
    assert r.details["face_only"]["area_frac"] > 0.12
    bust = F[V[F].mean(1)[:, 2] > -0.55]            # open at the bottom of the torso
    c2 = clean_mesh(V, bust)
    r2 = core.extract_head(c2.V, c2.F, filled=c2.orig_fid < 0)
    assert r2.cut and "face_only" not in r2.details
