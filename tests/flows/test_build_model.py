"""The per-target flow through the CLI: re-runs after a parameter change, Prefect
orchestration, concurrent runs on one cache, and the demo."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from anatomorph.flows.cli import main
from tests._hang import never_ending_pythonpath

ROOT = Path(__file__).resolve().parents[2]


def _scan(path: Path, head_ply: Path) -> Path:
    """A copy of the test head under another name."""
    path.write_bytes(head_ply.read_bytes())
    return path


MODEL = ("ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks")
#: the steps of an ``--until landmarks`` run: the analysis stages and the gate with its models
GATED = MODEL + ("sources", "analysis", "analysis_preview")


def _steps(out: Path, name: str) -> dict[str, dict]:
    rep = json.loads((out / name / "report.json").read_text())
    return {s["step"]: s for s in rep["steps"]}


@pytest.mark.sources
def test_parameter_change_reruns_clean_and_what_follows_only(tmp_path, prefect_server, capsys, head_ply):
    scan = _scan(tmp_path / "blob.ply", head_ply)
    args = ["run", str(scan), "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"), "--until", "landmarks"]
    assert main(args) == 0
    first = _steps(tmp_path / "out", "blob")
    assert [first[s]["status"] for s in MODEL] == ["ran"] * len(MODEL)
    assert main(args) == 0
    again = _steps(tmp_path / "out", "blob")
    assert [again[s]["status"] for s in MODEL] == ["reused"] * len(MODEL)
    capsys.readouterr()
    assert main(args + ["--set", "clean.remove_inner=false"]) == 0
    err = capsys.readouterr().err
    changed = _steps(tmp_path / "out", "blob")
    assert changed["ingest"]["status"] == "reused"
    assert all(changed[s]["status"] == "ran" for s in MODEL[1:])
    assert "parameter 'remove_inner' true -> false" in changed["clean"]["why"]
    assert "input 'mesh' changed" in changed["headcut"]["why"]
    assert "clean      running  (parameter 'remove_inner'" in err
    rep = json.loads((tmp_path / "out" / "blob" / "report.json").read_text())
    assert rep["orchestrated_by_prefect"] is True  # a server is configured: always Prefect
    assert rep["clean"]["inner_faces"] == 0  # the occluded mouth-bag triangles were kept
    lm = json.loads((tmp_path / "out" / "blob" / "landmarks.json").read_text())
    assert len(lm["landmarks"]) == 18


@pytest.mark.sources
def test_cached_steps_are_prefect_tasks_in_state_cached(tmp_path, prefect_server, head_ply):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    from anatomorph.flows.build_model import build_model
    from anatomorph.flows.runner import run_flow
    from anatomorph.tasks.target.ingest.task import scan_input
    from anatomorph.tasks.store import Store

    scan = scan_input(_scan(tmp_path / "b.ply", head_ply))
    store = Store(tmp_path / "cache")
    run_flow(build_model, {"scan": scan, "params": {}, "until": "landmarks"}, store=store, slot="b")
    from anatomorph.flows._runtime import prefect_api
    from anatomorph.tasks.steps import run_context

    import time

    with prefect_api(), run_context(store, "b"):
        state = build_model(scan=scan, params={}, until="landmarks", return_state=True)
        from anatomorph.flows._runtime import flush_prefect

        flush_prefect()  # task runs reach the server as events, asynchronously
        with get_client(sync_client=True) as client:
            for _ in range(300):  # task-run states are recorded asynchronously
                runs = client.read_task_runs(flow_run_filter=FlowRunFilter(
                    id=FlowRunFilterId(any_=[state.state_details.flow_run_id])))
                if len(runs) == len(GATED) and all(r.state is not None and r.state.is_final() for r in runs):
                    break
                time.sleep(0.2)
    assert state.is_completed()
    names = {r.name: r.state.name for r in runs}
    assert names == {s: "Cached" for s in GATED}


@pytest.mark.sources
def test_two_concurrent_runs_same_target_same_cache(tmp_path, prefect_server, head_ply):
    scan = _scan(tmp_path / "c.ply", head_ply)
    cache = tmp_path / "cache"
    cmd = [sys.executable, "-m", "anatomorph.flows.cli", "run", str(scan), "--cache", str(cache), "--until", "landmarks"]
    env = dict(os.environ)
    procs = [subprocess.Popen(cmd + ["--out", str(tmp_path / "out")], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    res = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], res
    # a third, sequential run into another folder reuses everything and agrees byte for byte
    r = subprocess.run(cmd + ["--out", str(tmp_path / "seq")], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    for f in ("clean.ply", "levelset.npz", "landmarks.json", "orientation.json"):
        assert (tmp_path / "out" / "c" / f).read_bytes() == (tmp_path / "seq" / "c" / f).read_bytes()
    assert all(s["status"] == "reused" for s in _steps(tmp_path / "seq", "c").values())


@pytest.mark.sources
@pytest.mark.slow  # the whole demo model (and the coarse template when not built yet)
def test_demo_cold_then_warm_reuses_every_step_without_a_server(tmp_path, sources_dir, monkeypatch, capsys):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    # the whole model (the session store's coarse template, shared with other tests)
    args = ["demo", "--out", str(tmp_path / "out")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert f"outputs: {tmp_path / 'out' / 'demo'}" in out
    assert main(args) == 0
    rep = json.loads((tmp_path / "out" / "demo" / "report.json").read_text())
    assert rep["orchestrated_by_prefect"] is False
    st = {s["step"]: s["status"] for s in rep["steps"]}
    assert set(st.values()) == {"reused"}
    assert set(st) >= {"sources", "head", *MODEL, "curves", "surface_morph", "volume_morph", "collisions",
                       "remesh", "export_model"}
    model = tmp_path / "out" / "demo" / "model"
    for f in ("flesh.vtu", "skin.ply", "cranium.ply", "jaw.ply", "joint.json", "muscles.json", "model.json"):
        assert (model / f).stat().st_size > 0, f
    assert rep["remesh"]["quality"]["n_inverted"] == 0
    # (its landmarks are those of the --until landmarks demo below: the same steps and keys)
    assert len(json.loads((tmp_path / "out" / "demo" / "truth.json").read_text())["landmarks"]) == 18


def _landmark_errors_mm(folder: Path) -> dict[str, float]:
    """Published landmarks against the demo head's truth.json, in mm (both in the head's
    own frame and units)."""
    truth = json.loads((folder / "truth.json").read_text())
    lm = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    assert set(lm) == set(truth["landmarks"]) and len(lm) == 18
    mm = {"m": 1000.0, "cm": 10.0, "mm": 1.0}[truth["spec"]["unit"]]
    return {k: mm * float(np.linalg.norm(np.subtract(lm[k], p))) for k, p in truth["landmarks"].items()}


def _landmarks_within_bounds(err: dict[str, float]) -> bool:
    """The demo's landmark quality. Measured (coarse template; the analysis does not read
    the template): median 1.91 mm, 90th percentile 3.30 mm, worst 4.21 mm (the outer eye
    corners). Bounds: median 2 mm -- the goal, tighter than any margin on the measured
    figure would be; the run is deterministic (fixed seeds), so the figure moves only when
    the code does -- 90th percentile 4 mm and worst 6 mm (about 1.2x and 1.4x), so one
    landmark gone astray fails too."""
    e = np.array(list(err.values()))
    return bool(np.median(e) <= 2.0 and np.percentile(e, 90) <= 4.0 and e.max() <= 6.0)


@pytest.mark.sources
def test_demo_landmarks_against_its_truth(tmp_path, monkeypatch, capsys):
    """``anatomorph demo --until landmarks``: the analysis only (no template, no model)."""
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    assert main(["demo", "--out", str(tmp_path / "out"), "--until", "landmarks", "--template", "coarse"]) == 0
    folder = tmp_path / "out" / "demo"
    st = {s["step"] for s in json.loads((folder / "report.json").read_text())["steps"]}
    assert st == {"sources", "head", *GATED}  # nothing past the analysis ran
    err = _landmark_errors_mm(folder)
    assert _landmarks_within_bounds(err), err
    # the check can fail: the chin 10 mm off, or every landmark 2.5 mm from the truth
    truth = json.loads((folder / "truth.json").read_text())
    lm = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    mm = {"m": 1000.0, "cm": 10.0, "mm": 1.0}[truth["spec"]["unit"]]
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    (bad_dir / "truth.json").write_text(json.dumps(truth))
    for bad in ({**lm, "chin": np.add(lm["chin"], [0.0, -10.0 / mm, 0.0]).tolist()},
                {k: np.add(p, [2.5 / mm, 0.0, 0.0]).tolist() for k, p in truth["landmarks"].items()}):
        (bad_dir / "landmarks.json").write_text(json.dumps({"landmarks": bad}))
        assert not _landmarks_within_bounds(_landmark_errors_mm(bad_dir))


@pytest.mark.sources
def test_killed_run_then_rerun_matches_an_uninterrupted_run(tmp_path, prefect_server, head_ply):
    import signal

    scan = _scan(tmp_path / "k.ply", head_ply)
    base = [sys.executable, "-m", "anatomorph.flows.cli", "run", str(scan), "--until", "landmarks"]
    # the killed run's clean never ends, so the kill lands while clean computes (not after
    # it, had it been quicker than the kill)
    env = dict(os.environ, PYTHONPATH=never_ending_pythonpath(tmp_path / "site"))
    p = subprocess.Popen(base + ["--cache", str(tmp_path / "c1"), "--out", str(tmp_path / "o1")], cwd=ROOT,
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in p.stderr:  # kill while clean is computing
            if line.strip().startswith("clean") and "running" in line:
                p.send_signal(signal.SIGKILL)
                break
        p.wait(timeout=120)
    finally:  # (a run whose clean never ends must not outlive the test)
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == -signal.SIGKILL
    assert not (tmp_path / "o1" / "k").exists()  # nothing published by the killed run
    r1 = subprocess.run(base + ["--cache", str(tmp_path / "c1"), "--out", str(tmp_path / "o1")], cwd=ROOT,
                        env=dict(os.environ), capture_output=True, text=True, timeout=600)
    r2 = subprocess.run(base + ["--cache", str(tmp_path / "c2"), "--out", str(tmp_path / "o2")], cwd=ROOT,
                        env=dict(os.environ), capture_output=True, text=True, timeout=600)
    assert r1.returncode == 0 and r2.returncode == 0, (r1.stderr, r2.stderr)
    st = _steps(tmp_path / "o1", "k")
    assert st["ingest"]["status"] == "reused" and st["clean"]["status"] == "ran"
    for f in ("clean.ply", "levelset.npz", "landmarks.json"):
        assert (tmp_path / "o1" / "k" / f).read_bytes() == (tmp_path / "o2" / "k" / f).read_bytes()
