"""A rig of a handful of targets on the coarse template (tests/simulate/test_template.py's
model: four muscles, 16 mm tets): every target is one cached ``simulate`` step (a second
rig solves nothing, a preset run afterwards reuses the rig's solve), targets with the
same load share a solve, the .glb validates and holds the solved shapes, and the
one-sided and jaw targets move the face the way their names say."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from tests.rig.test_core import gltf_validator  # noqa: F401  (the session fixture)

pytestmark = [pytest.mark.slow, pytest.mark.sources]

#: four real solves (smile, brow_raise = frontalis, frontalis_left, jaw_5deg) and the rest
TARGETS = ["smile", "brow_raise", "frontalis", "frontalis_left", "jaw_5deg"]


@pytest.fixture(scope="module")
def built(coarse_template, tmp_path_factory):
    from anatomorph.flows.rig import export_rig, rig_model
    from tests.simulate.test_template import coarse_model

    store, outs = coarse_template
    refs = coarse_model(store)
    lines = []
    res = rig_model(store, refs, targets=TARGETS, say=lines.append)
    out = tmp_path_factory.mktemp("rig")
    written = export_rig(store, res, out)
    return store, refs, outs, res, lines, out, written


def test_one_line_per_target_and_shared_solves(built):
    store, refs, outs, res, lines, out, written = built
    assert len(lines) == len(TARGETS)
    for name, line in zip(TARGETS, lines):
        assert f"] {name}" in line
    assert "same solve as brow_raise" in lines[2]
    assert res["solves"]["frontalis"]["status"] == "same solve as brow_raise"
    rj = store.load_json(res["rig_json"])
    assert rj["n_targets"] == len(TARGETS) and rj["n_solves"] == 4
    rows = {r["name"]: r for r in rj["targets"]}
    assert rows["frontalis"]["same_as"] == "brow_raise"
    for r in rj["targets"]:
        assert r["converged"] and r["n_inverted"] == 0, r["name"]


def test_files_written(built):
    *_, out, written = built
    names = sorted(p.relative_to(out).as_posix() for p in written)
    assert names == sorted(["rig.glb", "rig.json", "preview.png", "obj/neutral.obj"]
                           + [f"obj/{t}.obj" for t in TARGETS])
    assert (out / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_glb_holds_the_solved_shapes(built, gltf_validator):  # noqa: F811
    import trimesh

    from anatomorph.tasks.simulation.rig.core import read_glb

    store, refs, outs, res, lines, out, _ = built
    data = (out / "rig.glb").read_bytes()
    rep = gltf_validator(out / "rig.glb")
    assert rep["issues"]["numErrors"] == 0, rep["issues"]["messages"]
    back = read_glb(data)
    assert back["names"] == TARGETS
    assert back["json"]["meshes"][0]["extras"]["targetNames"] == TARGETS
    V0, F, _ = store.load_mesh(refs["skin"])
    assert np.array_equal(back["F"], F)
    assert np.allclose(back["V"], V0, atol=1e-7)
    sc = trimesh.load(io.BytesIO(data), file_type="glb", process=False)
    g = list(sc.geometry.values())[0]
    assert len(g.vertices) == len(V0) and np.array_equal(np.asarray(g.faces), F)
    rj = json.loads((out / "rig.json").read_text())
    for t in TARGETS:
        src = rj["targets"][TARGETS.index(t)]["same_as"] or t
        Vt = store.load_mesh(_skin_of(store, refs, src))[0]
        assert np.abs(back["V"] + back["targets"][t] - Vt).max() < 1e-6, t
    assert np.array_equal(back["targets"]["frontalis"], back["targets"]["brow_raise"])
    # the OBJ of a target is its shape too
    m = trimesh.load(out / "obj" / "smile.obj", process=False)
    assert np.allclose(np.asarray(m.vertices), back["V"] + back["targets"]["smile"], atol=1e-6)


def _skin_of(store, refs, name):
    """The skin Ref of the cached solve ``name`` (a cache hit: the rig solved it)."""
    from anatomorph.flows.rig import rig_plan
    from anatomorph.flows.simulate import simulate_one
    from anatomorph.tasks.steps import run_context

    t = {p["name"]: p for p in rig_plan(store, refs)}[name]
    emb = {"embed": refs["embed"], "embed_report": refs["embed_report"]}
    with run_context(store, "rig-test", mode="resolve"):  # would raise if not cached
        return simulate_one(refs, emb, name, t["activations"], t["jaw_deg"])["skin"]


def test_left_target_moves_the_left_brow_jaw_moves_the_chin(built):
    from anatomorph.tasks.simulation.rig.core import read_glb

    store, refs, outs, res, lines, out, _ = built
    back = read_glb((out / "rig.glb").read_bytes())
    V = back["V"]
    lms = store.load_json(outs["landmarks"])["landmarks"]
    D = back["targets"]["frontalis_left"]
    up = {}
    for side in ("left", "right"):
        e = 0.5 * (np.asarray(lms[f"eye_inner_{side}"]["position"]) + np.asarray(lms[f"eye_outer_{side}"]["position"]))
        brow = ((V[:, 1] > e[1] + 0.012) & (V[:, 1] < e[1] + 0.025) & (np.abs(V[:, 2] - e[2]) < 0.015)
                & (V[:, 0] > e[0] - 0.01))
        up[side] = float(np.median(D[brow, 1]))
    assert up["left"] > 1e-3 and abs(up["right"]) < 0.25 * up["left"], up
    Dj = back["targets"]["jaw_5deg"][lms["chin"]["vid"]]
    assert Dj[1] < -1e-3, Dj  # the chin goes down


def test_second_rig_and_the_preset_reuse_every_solve(built):
    from anatomorph.flows.rig import rig_model
    from anatomorph.flows.simulate import simulate_steps
    from anatomorph.tasks.steps import run_context

    store, refs, outs, res, *_ = built
    lines = []
    # through the worker pool: the workers find every solve in the store
    again = rig_model(store, refs, targets=TARGETS, jobs=2, say=lines.append)
    assert len(lines) == len(TARGETS)
    assert all(s["status"] in ("reused", "same solve as brow_raise") for s in again["solves"].values())
    assert again["glb"] == res["glb"] and again["preview"] == res["preview"]
    # the preset command's solve is the rig's (same cached step): of the preset's steps
    # only its preview (which the rig does not draw; tests/simulate may have) can run
    with run_context(store, "preset-after-rig", mode="direct") as rc:
        smile = simulate_steps(refs, "smile")
    assert [e.step for e in rc.events] == ["simulate", "simulate_preview"]
    assert rc.events[0].status == "reused"
    assert smile["skin"] == _skin_of(store, refs, "smile")
    assert store.get_bytes(smile["preview"])[:8] == b"\x89PNG\r\n\x1a\n"
