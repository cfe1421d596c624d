"""export_model on tiny synthetic shapes: every file opens (meshio / trimesh / json), and a
known similarity maps the canonical model onto the target exactly (also a mirror)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from anatomorph.tasks.steps import run_context
from anatomorph.tasks.store import Store
from anatomorph.tasks.target.export import model as em
from anatomorph.tasks.template.muscles import core as mcore
from anatomorph.tasks import geometry, tetmesh

from tests.remesh.shapes import similarity, sphere, tet_block
from tests.volume_morph import test_core as vm_test


def _inputs(store, T):
    TV, TT = tet_block(3, 0.1)
    BF, _, _ = tetmesh.boundary_faces(TT)
    skin_nodes = np.unique(BF.ravel())
    # skin mesh = the block's boundary (node ids compacted)
    remap = -np.ones(len(TV), np.int64)
    remap[skin_nodes] = np.arange(len(skin_nodes))
    SF = remap[BF]
    face_of = {}
    for f, tri in enumerate(SF):
        for v in tri:
            face_of.setdefault(int(v), f)
    sface = np.array([face_of[int(remap[n])] for n in skin_nodes])
    sbary = np.zeros((len(skin_nodes), 3))
    for i, n in enumerate(skin_nodes):
        sbary[i, list(SF[sface[i]]).index(remap[n])] = 1.0
    nT = len(TT)
    rng = np.random.default_rng(0)
    fib = rng.normal(size=(nT, 2, 3))
    fib /= np.linalg.norm(fib, axis=-1, keepdims=True)
    mid = np.stack([np.arange(nT) % 2, -np.ones(nT, np.int64)], 1)
    embed = store.put_arrays(muscle_id=mid, weight=np.full((nT, 2), 0.5), fibre=fib)
    ms = []
    for i, (L, deg, per, _kn) in enumerate(vm_test.muscles()):
        ms.append(mcore.Muscle(name=f"m{i}", side="midline", shape="sphincter" if per else "sheet",
                               lattice=L, degree=deg, periodic_u=per, table=f"m{i}"))
    surf = {}
    for m in ms:
        surf[f"{m.name}_V"], surf[f"{m.name}_F"] = mcore.surface_mesh(m, (8, 3, 2))
    CV, CF = sphere(0.02, 1)
    EV, EF = sphere(0.005, 1, (0.03, 0.02, 0.02))
    refs = dict(
        tets_npz=store.put_arrays(TV=TV, TT=TT, TV_template=TV, bface=BF,
                                  bface_label=np.ones(len(BF), np.int64), skin_nodes=skin_nodes,
                                  skin_face=sface, skin_bary=sbary),
        skin=store.put_mesh(TV[skin_nodes], SF),
        cranium=store.put_mesh(CV, CF), jaw=store.put_mesh(CV * 0.5 + 0.01, CF),
        joint=store.put_json({"condyle_left": [0.0, -0.01, -0.02], "condyle_right": [0.0, -0.01, 0.02],
                              "axis": [0.0, 0.0, 1.0], "range_deg": [0, 30],
                              "slide": {"start_deg": 10.0, "direction": [0.8, -0.6, 0.0], "length": 0.01}}),
        parts=store.put_arrays(eye_l_V=EV, eye_l_F=EF, eye_r_V=EV * [1, 1, -1], eye_r_F=EF[:, ::-1]),
        muscles=store.put_json({"frame": "canonical, metres", "muscles": [m.to_json() for m in ms]}),
        muscle_surfaces=store.put_arrays(**surf),
        orientation=store.put_json({"T_canonical_to_target": T.tolist(),
                                    "T_target_to_canonical": np.linalg.inv(T).tolist()}),
        embed=embed)
    return refs, dict(TV=TV, TT=TT, fib=fib, mid=mid, CV=CV, CF=CF, EV=EV, ms=ms, surf=surf)


@pytest.mark.parametrize("mirror", [False, True])
def test_export_roundtrip(tmp_path, mirror):
    import meshio
    import trimesh

    T = similarity(mirror=mirror)
    store = Store(tmp_path / "cache")
    refs, g = _inputs(store, T)
    with run_context(store, "t", mode="direct") as rc:
        files = em.export_model(**refs, template={"skin": refs["skin"]}, name="block")
        again = em.export_model(**refs, template={"skin": refs["skin"]}, name="block")
    assert again == files and rc.events[-1].status == "reused"
    for k in ("model/flesh.vtu", "model/cranium.ply", "model/jaw.ply", "model/skin.ply",
              "model/eye_left.ply", "model/eye_right.ply", "model/joint.json", "model/muscles.json",
              "model/muscles/m0.ply", "model/muscles/m1.ply", "model/model.json",
              "model/report.json"):
        assert k in files, k
    assert "model/preview.png" not in files   # drawn by the model_preview step
    out = tmp_path / "out"
    for k, r in files.items():
        p = out / k
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(store.get_bytes(r))
    m = meshio.read(out / "model/flesh.vtu")
    TVt = g["TV"] @ T[:3, :3].T + T[:3, 3]
    assert np.abs(m.points - TVt).max() < 1e-12
    TTt = m.cells_dict["tetra"]
    assert (tetmesh.tet_volumes(m.points, TTt) > 0).all()   # orientation kept / repaired
    vol = m.cell_data["volume"][0]
    s = 10.0
    assert np.allclose(vol, tetmesh.tet_volumes(g["TV"], g["TT"]) * s ** 3)
    # fibres: rotated (no deformation: TV_template == TV), unit, zero where no muscle
    R = T[:3, :3] / s
    f1 = m.cell_data["fibre"][0]
    assert np.abs(f1 - g["fib"][:, 0] @ R.T).max() < 1e-12
    assert np.array_equal(m.cell_data["muscle_id"][0], g["mid"][:, 0])
    assert (m.cell_data["fibre_2"][0] == 0).all() and (m.cell_data["muscle_id_2"][0] == -1).all()
    # skin mapping: bary @ skin triangle == node position, in the target frame
    sk = trimesh.load(out / "model/skin.ply", process=False)
    sf, sb = m.point_data["skin_face"], m.point_data["skin_bary"]
    on = sf >= 0
    P = np.einsum("ki,kij->kj", sb[on], np.asarray(sk.vertices)[np.asarray(sk.faces)[sf[on]]])
    assert np.abs(P - m.points[on]).max() < 1e-12
    assert (m.point_data["surface_label"][on] == 1).all()
    # bones and eyes: exact positions, outward orientation (positive volume) kept
    cr = trimesh.load(out / "model/cranium.ply", process=False)
    assert np.abs(np.asarray(cr.vertices) - (g["CV"] @ T[:3, :3].T + T[:3, 3])).max() < 1e-12
    assert cr.volume > 0 and cr.is_watertight
    ey = trimesh.load(out / "model/eye_left.ply", process=False)
    assert ey.volume > 0
    # muscles: control points mapped, surface meshes open
    M = json.loads((out / "model/muscles.json").read_text())
    L0 = np.asarray(g["ms"][0].to_json()["control_points"])
    L1 = np.asarray(M["muscles"][0]["control_points"])
    assert np.abs(L1 - (L0 @ T[:3, :3].T + T[:3, 3])).max() < 1e-12
    mu = trimesh.load(out / "model/muscles/m1.ply", process=False)
    assert len(mu.faces) == len(g["surf"]["m1_F"])
    J = json.loads((out / "model/joint.json").read_text())
    assert np.allclose(J["condyle_right"], np.array([0.0, -0.01, 0.02]) @ T[:3, :3].T + T[:3, 3])
    assert abs(np.linalg.norm(J["axis"]) - 1) < 1e-12
    # the slide: its direction mapped, its length in the target's units, its angle kept
    d = np.array([0.8, -0.6, 0.0]) @ T[:3, :3].T
    np.testing.assert_allclose(J["slide"]["direction"], d / np.linalg.norm(d), atol=1e-12)
    assert J["slide"]["length"] == pytest.approx(0.1) and J["slide"]["start_deg"] == 10.0
    mj = json.loads((out / "model/model.json").read_text())
    assert mj["scale"] == pytest.approx(10.0) and mj["muscles"] == ["m0", "m1"]
    assert mj["template"] == {"skin": refs["skin"].digest}
    assert np.allclose(mj["T_canonical_to_target"], T)
    assert bool(mj["warnings"]) == mirror
    rep = json.loads((out / "model/report.json").read_text())
    assert rep["skin_self_intersecting_triangles"] == 0      # the block's boundary
    from PIL import Image

    from anatomorph.tasks.previews.model import model_preview
    with run_context(store, "t", mode="direct"):
        pv = model_preview(**{k: refs[k] for k in ("cranium", "jaw", "parts", "muscles", "muscle_surfaces",
                                                   "skin")}, name="block")
    im = np.asarray(Image.open(io.BytesIO(store.get_bytes(pv["preview"]))).convert("L"), np.float64)
    assert im.shape[1] > 500 and im.std() > 10   # a picture of the layers, not a blank canvas


def test_deformed_fibres_linear():
    TV, TT = tet_block(2, 0.1)
    A = np.array([[1.2, 0.3, 0.0], [0.0, 0.9, 0.1], [0.2, 0.0, 1.1]])
    d = np.tile(np.array([[1.0, 0.0, 0.0]]), (len(TT), 1))
    out = tetmesh.deformed_fibres(TV, TV @ A.T, TT, d)
    want = A[:, 0] / np.linalg.norm(A[:, 0])
    assert np.abs(out - want).max() < 1e-12


def test_bad_orientation(tmp_path):
    from anatomorph.tasks.errors import InputError
    store = Store(tmp_path / "cache")
    T = similarity()
    refs, _ = _inputs(store, T)
    refs["orientation"] = store.put_json({"T_canonical_to_target": np.zeros((4, 4)).tolist()})
    with run_context(store, "t", mode="direct"), pytest.raises(InputError, match="singular"):
        em.export_model(**refs)


def test_self_intersecting_faces():
    """A closed sphere crosses nothing; one vertex pulled through to the far side makes its
    fan cross the far side's triangles (and only triangles there or in the fan)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2)
    V, F = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    assert not geometry.self_intersecting_faces(V, F).any()
    i = int(np.argmax(V[:, 0]))
    W = V.copy()
    W[i] = (-1.3, 0.0, 0.0)                    # through the sphere and out of the far side
    bad = geometry.self_intersecting_faces(W, F)
    fan = (F == i).any(1)
    far = V[F].mean(1)[:, 0] < -0.5
    assert bad[fan].any() and bad[far].any()
    assert not bad[~fan & ~far].any()
