"""A person edits OUT/<name>/landmarks.json, runs `anatomorph rerun`: only what follows
the landmarks runs again; a bad edit fails with one line and leaves the folder intact."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from anatomorph.flows.cli import main

BEFORE = ("ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks")
AFTER_CURVES = ("surface_morph", "volume_morph")


def _steps(folder: Path) -> dict[str, str]:
    rep = json.loads((folder / "report.json").read_text())
    return {s["step"]: s["status"] for s in rep["steps"]}


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.sources
@pytest.mark.slow  # the whole model of the test head (and the coarse template when not built yet)
def test_landmark_edit_reruns_only_what_follows(tmp_path, prefect_server, capsys, head_ply):
    scan = tmp_path / "edit me.ply"
    scan.write_bytes(head_ply.read_bytes())
    out = tmp_path / "out"
    # the session store: the coarse template and the model of this head are shared with the
    # curve-edit test below (the same scan bytes give the same keys); what the edit re-runs
    # is this test's own
    common = []
    assert main(["run", str(scan), "--out", str(out), *common]) == 0
    folder = out / "edit_me"
    rec = json.loads((folder / "run.json").read_text())
    assert rec["scan"] == str(scan.resolve()) and rec["edited"] == {}

    lm = json.loads((folder / "landmarks.json").read_text())
    o = json.loads((folder / "orientation.json").read_text())
    scale = np.linalg.norm(np.asarray(o["T_canonical_to_target"])[:3, 0])  # target units per metre
    chin = np.asarray(lm["landmarks"]["chin"])
    lm["landmarks"]["chin"] = (chin + [0, -0.003 * scale, 0]).tolist()  # 3 mm down
    (folder / "landmarks.json").write_text(json.dumps(lm, indent=1))
    edited_bytes = (folder / "landmarks.json").read_bytes()

    assert main(["rerun", str(folder), *common]) == 0
    st = _steps(folder)
    assert all(st[s] == "reused" for s in BEFORE), st
    assert st["landmarks_edit"] == "ran"
    assert all(st[s] == "ran" for s in ("curves",) + AFTER_CURVES), st
    rep = json.loads((folder / "report.json").read_text())
    assert rep["edited"] == {"landmarks": ["chin"]}
    assert (folder / "landmarks.json").read_bytes() == edited_bytes  # the person's file is kept
    assert json.loads((folder / "run.json").read_text())["edited"] == {"landmarks.json": True}

    # the edit stays in force: a plain `run` of the same scan reuses everything, edit included
    assert main(["run", str(scan), "--out", str(out), *common]) == 0
    st = _steps(folder)
    assert set(st.values()) == {"reused"} and "landmarks_edit" in st

    # a bad edit: one line naming the file and the landmark; nothing in the folder changes
    bad = json.loads(edited_bytes)
    bad["landmarks"]["nose_tipp"] = [0, 0, 0]
    (folder / "landmarks.json").write_text(json.dumps(bad))
    before = _snapshot(folder)
    capsys.readouterr()
    assert main(["rerun", str(folder), *common]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "landmarks.json" in err and "unknown landmark 'nose_tipp'" in err
    assert _snapshot(folder) == before

    (folder / "landmarks.json").write_text("{ not json")
    assert main(["rerun", str(folder), *common]) == 2
    assert "not valid JSON" in capsys.readouterr().err

    # deleting the file brings the detected landmarks back
    (folder / "landmarks.json").unlink()
    assert main(["rerun", str(folder), *common]) == 0
    assert "landmarks_edit" not in _steps(folder)
    assert json.loads((folder / "landmarks.json").read_text())["rule"]["chin"] != "user edit"


def test_rerun_of_a_folder_without_run_record_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    assert main(["rerun", str(tmp_path / "x")]) == 2
    assert "no readable run.json" in capsys.readouterr().err


@pytest.mark.sources
@pytest.mark.slow  # the whole model of the test head
def test_curve_edit_reruns_only_what_follows_and_bad_edits_leave_the_folder(tmp_path, prefect_server,
                                                                             capsys, head_ply):
    """A save that changes nothing re-runs nothing; a 2 mm move re-runs the surface morph
    and what follows, never the analysis; bad edits fail with one line and leave the
    folder; a point deleted from ``points`` alone is accepted."""
    scan = tmp_path / "c.ply"
    scan.write_bytes(head_ply.read_bytes())
    out = tmp_path / "out"
    assert main(["run", str(scan), "--out", str(out)]) == 0
    folder = out / "c"
    model = _published(folder)
    assert "surface.ply" in model and any(k.startswith("model/") for k in model)

    # both files saved as a JSON editor saves them (other indentation and key order): the
    # edit steps run (their input changed) and hand on the detected artifacts, nothing
    # after them runs, and the published model is byte-identical
    for fname in ("landmarks.json", "curves.json"):
        d = json.loads((folder / fname).read_text())
        (folder / fname).write_text(json.dumps(_reversed_keys(d), indent=4) + "\n")
    capsys.readouterr()
    assert main(["rerun", str(folder)]) == 0
    err = capsys.readouterr().err
    st = _steps(folder)
    assert [s for s, v in st.items() if v == "ran"] == ["landmarks_edit", "curves_edit"], st
    rep = json.loads((folder / "report.json").read_text())
    assert rep["edited"] == {"curves": [], "landmarks": []}
    assert "edited: nothing, nothing re-run" in rep["edit_notes"]["curves"]
    assert "curves: edited: nothing, nothing re-run" in err
    assert _published(folder) == model
    # a file that changed nothing is no edit: a later run is answered from the cache alone
    assert json.loads((folder / "run.json").read_text())["edited"] == {}
    assert main(["run", str(scan), "--out", str(out)]) == 0
    assert "landmarks_edit" not in _steps(folder) and set(_steps(folder).values()) == {"reused"}

    cj = json.loads((folder / "curves.json").read_text())
    name = "jaw_left" if "jaw_left" in cj["curves"] else sorted(cj["curves"])[0]
    c = cj["curves"][name]
    o = json.loads((folder / "orientation.json").read_text())
    scale = np.linalg.norm(np.asarray(o["T_canonical_to_target"])[:3, 0])
    mid = len(c["points"]) // 2
    c["points"][mid] = (np.asarray(c["points"][mid]) + [0, 0.002 * scale, 0]).tolist()  # 2 mm up
    del c["face"], c["bary"]  # a person edits xyz only
    (folder / "curves.json").write_text(json.dumps(cj, indent=1))

    assert main(["rerun", str(folder)]) == 0
    st = _steps(folder)
    assert all(st[s] == "reused" for s in BEFORE + ("curves",)), st
    assert st["curves_edit"] == "ran" and all(st[s] == "ran" for s in AFTER_CURVES + ("export_model",)), st
    assert json.loads((folder / "report.json").read_text())["edited"] == {"curves": [name]}
    assert _published(folder)["surface.ply"] != model["surface.ply"]

    good = (folder / "curves.json").read_bytes()
    for mutate, expect in (
            (lambda d: d["curves"].__setitem__("no_such_curve", d["curves"][name]), "no_such_curve"),
            (lambda d: d["curves"][name].__setitem__("face", [10 ** 9] * len(d["curves"][name]["points"])),
             "out of range"),
            (lambda d: d["curves"][name]["points"].__setitem__(1, [1e6, 1e6, 1e6]), f"curve '{name}' point 1")):
        d = json.loads(good)
        if "face" not in d["curves"][name]:
            d["curves"][name]["bary"] = [[1, 0, 0]] * len(d["curves"][name]["points"])
        mutate(d)
        (folder / "curves.json").write_text(json.dumps(d))
        before = _snapshot(folder)
        capsys.readouterr()
        assert main(["rerun", str(folder)]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert "curves.json" in err and expect in err, err
        assert _snapshot(folder) == before


    # one entry of another curve's `points` deleted, its face/bary/canonical left as they
    # were: `points` wins, the other lists are recomputed and the report says so (a plain
    # run picks the edit up as a rerun does; it stops after the morph to keep this short)
    (folder / "curves.json").write_bytes(good)
    cj = json.loads(good)
    other = sorted(k for k in cj["curves"] if k != name and len(cj["curves"][k]["points"]) > 3)[0]
    n = len(cj["curves"][other]["points"])
    assert len(cj["curves"][other]["face"]) == n
    del cj["curves"][other]["points"][1]
    (folder / "curves.json").write_text(json.dumps(cj, indent=1))
    capsys.readouterr()
    assert main(["run", str(scan), "--out", str(out), "--until", "surface_morph"]) == 0, capsys.readouterr().err
    rep = json.loads((folder / "report.json").read_text())
    assert rep["edited"] == {"curves": sorted([name, other])}
    note = " ".join(rep["edit_notes"]["curves"])
    assert f"curve '{other}' has {n - 1} points" in note and "recomputed from the points" in note
    st = _steps(folder)
    assert all(st[s] == "reused" for s in BEFORE + ("curves",)) and st["surface_morph"] == "ran", st


def _published(folder: Path) -> dict[str, bytes]:
    """The model files a rerun must leave alone when nothing changed."""
    files = [folder / "surface.ply", *sorted((folder / "model").rglob("*"))]
    return {str(p.relative_to(folder)): p.read_bytes() for p in files if p.is_file()}


def _reversed_keys(x):
    return {k: _reversed_keys(x[k]) for k in reversed(list(x))} if isinstance(x, dict) else x
