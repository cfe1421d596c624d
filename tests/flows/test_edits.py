"""A person edits OUT/<name>/landmarks.json, runs `anatomorph rerun`: only what follows
the landmarks runs again; a bad edit fails with one line and leaves the folder intact."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flows.cli import main
from tasks.edits import core

BEFORE = ("ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks")
AFTER_CURVES = ("surface_morph", "volume_morph")


def _steps(folder: Path) -> dict[str, str]:
    rep = json.loads((folder / "report.json").read_text())
    return {s["step"]: s["status"] for s in rep["steps"]}


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.sources
def test_landmark_edit_reruns_only_what_follows(tmp_path, prefect_server, capsys, head_ply):
    scan = tmp_path / "edit me.ply"
    scan.write_bytes(head_ply.read_bytes())
    out = tmp_path / "out"
    common = ["--cache", str(tmp_path / "cache")]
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
def test_curve_edit_reruns_only_what_follows_and_bad_edits_leave_the_folder(tmp_path, prefect_server,
                                                                             capsys, head_ply):
    scan = tmp_path / "c.ply"
    scan.write_bytes(head_ply.read_bytes())
    out = tmp_path / "out"
    assert main(["run", str(scan), "--out", str(out)]) == 0
    folder = out / "c"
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
    assert st["curves_edit"] == "ran" and all(st[s] == "ran" for s in AFTER_CURVES), st
    assert json.loads((folder / "report.json").read_text())["edited"] == {"curves": [name]}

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
