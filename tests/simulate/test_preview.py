"""The simulation's pictures are steps of their own (``tasks/previews/``): the
``simulate_preview`` step draws one result from the ``simulate`` step's stored skin, the
rest skin and the report, the same picture in a target's frame as in the canonical one;
no file of ``tasks/previews/`` is in the code of ``simulate`` or ``rig``, and an edit of a
preview module changes the keys of preview steps only."""

from __future__ import annotations

import ast
import io
from pathlib import Path

import numpy as np
import pytest

from tests._steps import all_steps

PREVIEWS = (Path(__file__).resolve().parents[2] / "tasks" / "previews").resolve()


def _sphere():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    V0, F = np.asarray(m.vertices), np.asarray(m.faces, np.int64)
    V1 = V0 + np.where(V0[:, :1] > 0.05, [[0.0, 0.01, 0.0]], [[0.0, 0.0, 0.0]])
    return V0, F, V1


def _similarity():
    c, s_ = np.cos(0.7), np.sin(0.7)
    T = np.eye(4)
    T[:3, :3] = 1000.0 * np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [5.0, -3.0, 2.0]
    return T, (lambda X: X @ T[:3, :3].T + T[:3, 3])


def _report(label="x"):
    return {"label": label, "skin_max_displacement_mm": 10.0, "newton_iterations": 4,
            "rel_residual": 3.2e-7}


def test_simulate_preview_draws_the_stored_skin_against_the_rest_skin(tmp_path):
    """Canonical outputs: the step's PNG is the drawing of the stored skin over the rest
    skin with the report's title; outputs written with ``to_target`` give the same
    picture (drawn back in the canonical frame), without it a different one."""
    import matplotlib.image as mpimg

    from anatomorph.tasks.previews.simulate import preview_png, preview_title, simulate_preview
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store

    V0, F, V1 = _sphere()
    T, tgt = _similarity()
    store = Store(tmp_path / "cache")
    rest, rep = store.put_mesh(V0, F), store.put_json(_report())
    with run_context(store, "preview", mode="direct"):
        a = simulate_preview(skin=store.put_mesh(V1, F), rest=rest, report=rep)["preview"]
        b = simulate_preview(skin=store.put_mesh(tgt(V1), F), rest=rest, report=rep,
                             to_target=T.tolist())["preview"]
        raw = simulate_preview(skin=store.put_mesh(tgt(V1), F), rest=rest, report=rep)["preview"]
    title = preview_title(_report())
    assert title == "x: max skin displacement 10.0 mm, 4 Newton its, rel residual 3.2e-07"
    assert store.get_bytes(a) == preview_png(V1, F, V0, title=title)
    A, B, R = (mpimg.imread(io.BytesIO(store.get_bytes(r))) for r in (a, b, raw))
    assert A.shape == B.shape
    assert np.abs(A - B).mean() < 1e-3
    assert np.abs(A - R).mean() > 1e-2  # without to_target the picture differs


def test_preset_sheet_draws_target_frame_skins_in_the_canonical_frame(tmp_path):
    """Skins written in a target frame (rotated, x 1000, shifted) and given with their
    ``to_target`` give the same sheet as the canonical skins (a --preset all sheet of a
    target was drawn in the scan's pose with target units read as metres)."""
    import matplotlib.image as mpimg

    from anatomorph.tasks.previews.simulate import preset_sheet
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.store import Store

    V0, F, V1 = _sphere()
    T, tgt = _similarity()
    store = Store(tmp_path / "cache")
    with run_context(store, "sheet", mode="direct"):
        a = preset_sheet(skins={"neutral": store.put_mesh(V0, F), "x": store.put_mesh(V1, F)},
                         rest=store.put_mesh(V0, F), order=["neutral", "x"])["sheet"]
        b = preset_sheet(skins={"neutral": store.put_mesh(tgt(V0), F), "x": store.put_mesh(tgt(V1), F)},
                         rest=store.put_mesh(tgt(V0), F), order=["neutral", "x"],
                         to_target=T.tolist())["sheet"]
        raw = preset_sheet(skins={"neutral": store.put_mesh(tgt(V0), F), "x": store.put_mesh(tgt(V1), F)},
                           rest=store.put_mesh(tgt(V0), F), order=["neutral", "x"])["sheet"]
    A, B, R = (mpimg.imread(io.BytesIO(store.get_bytes(r))) for r in (a, b, raw))
    assert A.shape == B.shape
    assert np.abs(A - B).mean() < 1e-3
    assert np.abs(A - R).mean() > 1e-2  # without to_target the picture differs


def _defined_in_previews(s) -> bool:
    import inspect

    return Path(inspect.getsourcefile(s.fn)).resolve().parent == PREVIEWS


def test_simulate_and_rig_hash_no_preview_file_and_import_no_drawing():
    from anatomorph.tasks.previews.rig import rig_preview
    from anatomorph.tasks.previews.simulate import preset_sheet, simulate_preview
    from anatomorph.tasks.simulation.rig.task import rig
    from anatomorph.tasks.simulation.simulate.task import simulate

    for s in (simulate, rig):
        files = [Path(f).resolve() for f in s.code if f.endswith(".py")]
        assert not [f for f in files if PREVIEWS in f.parents], s.name
        assert not [f for f in files if "preview" in f.name], s.name
        for f in files:  # nor anything they import draws
            mods = set()
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    mods |= {a.name for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.module:
                    mods.add(node.module)
            assert not [m for m in mods if m.split(".")[0] == "matplotlib"], (s.name, f)
        assert not [p for p in s.signature.parameters if "preview" in p], s.name
    for s in (simulate_preview, preset_sheet, rig_preview):
        assert _defined_in_previews(s)
        assert PREVIEWS / "simulate.py" in {Path(f).resolve() for f in s.code}
        assert PREVIEWS / "rig.py" in {Path(f).resolve() for f in s.code}


@pytest.mark.parametrize("module", ["simulate.py", "rig.py"])
def test_editing_a_preview_module_changes_only_preview_steps_keys(monkeypatch, module):
    """An edit of ``tasks/previews/<module>`` (its bytes read with one more line) changes
    the cache keys of the steps defined in ``tasks/previews/`` (among them the three of
    the simulation) and of no other step: ``simulate`` and ``rig`` keep theirs."""
    from anatomorph.tasks import steps as st
    from anatomorph.tasks.store import Ref

    by_name = all_steps()
    dummy = Ref("mesh", "0" * 64, ".ply")

    def keys():
        out = {n: st._code_hash(s.code) for n, s in by_name.items()}
        # whole keys of the four steps the brief is about, inputs and parameters fixed
        out["key:simulate"] = st.Step.key_of(by_name["simulate"].components(dict(
            tets_npz=dummy, embed=dummy, embed_report=dummy, joint=dummy, skin=dummy)))
        out["key:simulate_preview"] = st.Step.key_of(by_name["simulate_preview"].components(
            dict(skin=dummy, rest=dummy, report=dummy)))
        out["key:rig"] = st.Step.key_of(by_name["rig"].components(dict(
            neutral=dummy, skins={"a": dummy}, reports={"a": dummy}, order=["a"], targets=[])))
        out["key:rig_preview"] = st.Step.key_of(by_name["rig_preview"].components(dict(glb=dummy)))
        return out

    monkeypatch.setattr(st, "_CODE_HASHES", {})
    before = keys()
    edited = PREVIEWS / module
    real = Path.read_bytes

    def read_bytes(self):
        data = real(self)
        return data + b"\n# a plot edited\n" if Path(self).resolve() == edited else data

    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    monkeypatch.setattr(st, "_CODE_HASHES", {})
    after = keys()
    changed = {n for n in before if before[n] != after[n]}
    expect = {n for n, s in by_name.items() if _defined_in_previews(s)}
    assert {"simulate_preview", "preset_sheet", "rig_preview"} <= expect
    assert changed == expect | {"key:simulate_preview", "key:rig_preview"}
    assert "simulate" not in changed and "rig" not in changed
    assert before["key:simulate"] == after["key:simulate"] and before["key:rig"] == after["key:rig"]
