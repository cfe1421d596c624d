"""The analysis gate through the CLI: a run it is not sure of stops with exit code 2 and
one line saying why and what to do, publishing nothing; ``analysis.accept_low_confidence``
goes on and marks the result "needs review" in report.json, report.html, on stderr and in
the batch table. The head is a good one; the threshold is raised above its confidence to
stand in for a doubtful head (the confidence itself is tested in tests/analysis)."""

from __future__ import annotations

import json

import pytest

from anatomorph.flows.cli import main


@pytest.mark.sources
def test_low_confidence_stops_the_run_unless_accepted(tmp_path, prefect_server, capsys, head_ply):
    scan = tmp_path / "doubt.ply"
    scan.write_bytes(head_ply.read_bytes())
    out = tmp_path / "out"
    base = ["run", str(scan), "--out", str(out), "--until", "landmarks"]
    assert main(base) == 0
    rep = json.loads((out / "doubt" / "report.json").read_text())
    a = rep["analysis"]
    assert a["needs_review"] is False and a["confidence"] >= a["threshold"]
    assert not any("accepted on request" in w for w in a["warnings"])
    assert set(a["parts"]) == {"face", "margin", "tilt", "agreement"}
    assert (out / "doubt" / "analysis.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "NEEDS REVIEW" not in (out / "doubt" / "report.html").read_text()
    capsys.readouterr()

    out2 = tmp_path / "out2"
    strict = ["run", str(scan), "--out", str(out2), "--until", "landmarks", "--set", "analysis.threshold=0.999"]
    assert main(strict) == 2
    err = capsys.readouterr().err
    line = [x for x in err.splitlines() if "not sure of this head" in x]
    assert len(line) == 1 and "accept_low_confidence" in line[0] and "orient.frame" in line[0], err
    assert not (out2 / "doubt").exists()  # nothing published

    assert main(strict + ["--set", "analysis.accept_low_confidence=true"]) == 0
    err = capsys.readouterr().err
    assert "WARNING: doubt needs review" in err
    rep = json.loads((out2 / "doubt" / "report.json").read_text())
    assert rep["analysis"]["needs_review"] is True and rep["analysis"]["warnings"]
    html = (out2 / "doubt" / "report.html").read_text()
    assert html.index("NEEDS REVIEW") < html.index("analysis.png")
    # only the analysis re-ran: accepting changes no other step's inputs
    steps = {s["step"]: s["status"] for s in rep["steps"]}
    assert steps["analysis"] == "ran" and steps["landmarks"] == "reused"

    d = tmp_path / "scans"
    d.mkdir()
    (d / "doubt.ply").write_bytes(head_ply.read_bytes())
    rc = main(["batch", str(d), "--out", str(tmp_path / "b"), "--until", "landmarks",
               "--set", "analysis.threshold=0.999", "--set", "analysis.accept_low_confidence=true"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    table = cap.out
    row = [x for x in table.splitlines() if x.startswith("doubt")]
    assert row and "NEEDS REVIEW" in row[0], table
    assert "NEEDS REVIEW" in (tmp_path / "b" / "index.html").read_text()
