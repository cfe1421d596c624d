"""Face-only (front-only) scans: the orientation from the face alone.

The head is made in code from the orient step's own shape model (mean + two modes, made
a closed star-shaped surface), posed at random, cut to its front and closed as ``clean``
closes it; the faces hole filling added mark the open back."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from anatomorph.tasks.target.orient import core
from anatomorph.tasks.target.orient.shape_model import rodrigues


def model_head(a=(0.8, -0.6), subdivisions=4):
    """Closed star-shaped surface through the shape model's points (canonical metres):
    V, F. Radii about the model's centroid, averaged over the nearest model directions."""
    import trimesh

    m = core.SHAPE_MODEL
    aa = np.zeros(len(m["B"]))
    aa[: len(a)] = a
    P = m["M"] + np.tensordot(aa, m["B"], 1)
    c = P.mean(0)
    r = np.linalg.norm(P - c, axis=1)
    D = (P - c) / r[:, None]
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    U = np.asarray(ico.vertices)
    d, j = cKDTree(D).query(U, k=4)
    w = 1.0 / (d + 1e-3)
    R = (r[j] * w).sum(1) / w.sum(1)
    return c + U * R[:, None], np.asarray(ico.faces, np.int64)


def _pose(V, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    s = float(np.exp(rng.uniform(np.log(0.5), np.log(40.0))))  # any unit
    t = rng.normal(size=3) * s * 0.3
    return s * V @ R.T + t, R, s


def _front_cut(V, F, frac):
    x = V[:, 0]
    xc = x.max() - frac * (x.max() - x.min())
    keep = (V[F][:, :, 0] > xc).all(1)
    u, inv = np.unique(F[keep], return_inverse=True)
    return u, inv.reshape(-1, 3)


def _axis_err(A, R):
    Rr = A / np.cbrt(np.linalg.det(A))
    return np.degrees(np.arccos(np.clip((Rr * R.T).sum(1), -1, 1))).max()


@pytest.fixture(scope="module")
def face_scan():
    from anatomorph.tasks.target.clean.core import clean_mesh

    Vc, F = model_head()
    u, Fk = _front_cut(Vc, F, 0.55)
    V, R, s = _pose(Vc[u], seed=3)
    cl = clean_mesh(V, Fk)
    return cl.V, cl.F, cl.orig_fid < 0, R, s


def test_face_only_scan_oriented_within_3_degrees(face_scan):
    V, F, filled, R, s = face_scan
    ar = core._areas_normals(V, F)[0]
    assert ar[filled].sum() / ar.sum() > 0.12  # the closed back is a large filled opening
    o = core.orient(V, F, filled=filled, n_samples=20000)
    assert o.details["face_only"] is not None and o.details["model_fit"]["partial"]
    assert _axis_err(o.T_target_to_canonical[:3, :3], R) < 3.0
    assert 0.9 < o.scale * s < 1.1
    assert o.confidence > 0.3
    # the nose tip is the model's front-most point at nose height
    tip_c = o.nose_tip_canonical
    assert tip_c[0] > 0.08 and abs(tip_c[2]) < 0.005


def test_small_fills_keep_the_whole_head_path():
    """A closed whole head with a few small filled faces does not take the face-only path."""
    Vc, F = model_head()
    V, R, s = _pose(Vc, seed=5)
    filled = np.zeros(len(F), bool)
    filled[:20] = True
    o = core.orient(V, F, filled=filled, n_samples=20000)
    assert o.details.get("face_only") is None


def test_task_uses_the_headcut_face_only_flag(face_scan):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.orient.task import orient

    V, F, filled, R, s = face_scan
    store = Store()
    mesh = store.put_mesh(V, F)
    fid = np.where(filled, -1, np.arange(len(F)))
    cmaps = store.put_arrays(orig_vid=np.arange(len(V)), orig_fid=fid)
    hmaps = store.put_arrays(orig_vid=np.arange(len(V)), orig_fid=np.arange(len(F)),
                             kept_faces=np.ones(len(F), bool))
    report = store.put_json({"cut": False, "face_only": {"area_frac": 0.3}})
    with run_context(store, "test-orient-face-only", mode="direct"):
        out = orient(mesh=mesh, clean_maps=cmaps, head_maps=hmaps, headcut_report=report,
                     n_samples=20000)
        o = store.load_json(out["orientation"])
    assert o["details"]["face_only"] is not None
    assert _axis_err(np.asarray(o["T_target_to_canonical"])[:3, :3], R) < 3.0
