"""The Python API (``import anatomorph``): the same runs as the CLI, results as a
``Result``, user errors as one-line ``AnatomorphError`` naming the file."""

from __future__ import annotations

import json

import pytest

import anatomorph
from anatomorph.tasks.errors import AnatomorphError


@pytest.mark.sources
def test_build_model_returns_what_it_published_and_rerun_reuses_it(tmp_path, head_ply, capsys):
    cache = tmp_path / "cache"
    res = anatomorph.build_model(head_ply, tmp_path / "out", until="landmarks", name="api_head", cache=cache)
    assert isinstance(res, anatomorph.Result)
    assert res.folder == tmp_path / "out" / "api_head" and res.name == "api_head"
    on_disk = json.loads((res.folder / "report.json").read_text())
    assert res.report["name"] == on_disk["name"] == "api_head"
    assert res.report["analysis"]["confidence"] == on_disk["analysis"]["confidence"] > 0.5
    assert res.warnings == on_disk["analysis"].get("warnings", []) and res.needs_review is False
    for f in ("landmarks.json", "orientation.json", "head.ply", "report.html", "run.json"):
        assert res.paths[f] == res.folder / f and res.paths[f].is_file()
    assert len(json.loads(res.paths["landmarks.json"].read_text())["landmarks"]) == 18
    # progress goes to stderr, one line per step, as on the command line
    assert "landmarks" in capsys.readouterr().err
    again = anatomorph.rerun(res.folder, cache=cache)
    assert {s["status"] for s in again.report["steps"]} == {"reused"}
    assert (again.folder / "landmarks.json").read_bytes() == res.paths["landmarks.json"].read_bytes()


def test_api_errors_name_the_file_and_what_is_wrong(tmp_path):
    bad = tmp_path / "broken.ply"
    bad.write_text("not a mesh")
    with pytest.raises(AnatomorphError, match="broken.ply"):
        anatomorph.build_model(bad, tmp_path / "out", until="landmarks", cache=tmp_path / "cache")
    assert not (tmp_path / "out" / "broken").exists()
    with pytest.raises(AnatomorphError, match="until='nose'"):
        anatomorph.build_model(bad, tmp_path / "out", until="nose")
    with pytest.raises(AnatomorphError, match="unknown step 'cleen'"):
        anatomorph.build_model(bad, tmp_path / "out", params={"cleen": {"x": 1}})
    with pytest.raises(AnatomorphError, match="no readable run.json"):
        anatomorph.rerun(tmp_path)
    with pytest.raises(AnatomorphError, match="no readable run.json"):
        anatomorph.simulate(tmp_path, "smile")
