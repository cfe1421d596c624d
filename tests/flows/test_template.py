"""`anatomorph template build` / `template info` through the CLI (coarse bone grid)."""

from __future__ import annotations

import json

import pytest

from anatomorph.flows.cli import main


@pytest.mark.sources
@pytest.mark.slow
def test_template_build_then_info_then_reuse(tmp_path, sources_dir, monkeypatch, capsys):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    empty = tmp_path / "cache"
    empty.mkdir()
    (empty / "sources").symlink_to(sources_dir, target_is_directory=True)
    assert main(["template", "info", "--template", "coarse", "--cache", str(empty)]) == 2  # not built yet
    assert "run `anatomorph template build`" in capsys.readouterr().err
    # the session store: later tests (the per-target flow) reuse this coarse template
    coarse = ["--template", "coarse"]
    assert main(["template", "build", *coarse]) == 0
    digests = json.loads(capsys.readouterr().out)
    assert set(digests) >= {"skin", "cranium", "jaw", "joint", "landmarks"}
    assert main(["template", "info", "--json", *coarse]) == 0
    info = json.loads(capsys.readouterr().out)
    assert 15000 <= info["skin"]["vertices"] <= 20000
    assert info["skin"]["symmetry_error"] == 0.0
    assert info["bones"]["symmetry_error"]["cranium"] == 0.0 and info["bones"]["symmetry_error"]["jaw"] == 0.0
    assert info["bones"]["watertight"] == {"cranium": True, "jaw": True}
    assert info["digests"]["skin"] == digests["skin"]
    assert info["muscles"]["count"] == 41 and info["muscles"]["symmetry_error_m"] == 0.0
    assert info["tets"]["quality"]["n_inverted"] == 0
    assert info["tets"]["quality"]["min_dihedral_deg"]["min"] >= 5.0
    assert main(["template", "build", *coarse]) == 0
    err = capsys.readouterr().err
    assert "0 steps ran" in err
