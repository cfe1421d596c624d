"""``anatomorph dashboard`` (a Prefect server + UI, artifacts per target run, a headless
Chromium look at the flow run page) and ``anatomorph serve`` (a cron deployment)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from anatomorph.flows.cli import main
from anatomorph.flows.dashboard import artifact_key, preview_png, steps_table, summary_markdown
from anatomorph.tasks.store import encode_ply

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

REPORT = {
    "name": "head_a", "input": "/x/head a.ply", "seconds": 12.5,
    "steps": [{"step": "ingest", "status": "reused", "seconds": 0.01, "why": ""},
              {"step": "clean", "status": "ran", "seconds": 1.5, "why": "input 'mesh' changed"}],
    "clean": {"watertight": True, "components": 1, "holes_closed": 3, "faces": 100},
    "headcut": {"cut": False},
    "orientation": {"confidence": 0.85, "scale_to_template": 0.01},
    "landmark_confidence": {"nose_tip": 0.9, "alar_left": 0.1},
}


# -- fast ------------------------------------------------------------------------------

def test_artifact_keys_follow_prefect_rules():
    for name in ("head_a", "Tête B", "x.error", "__", "a" * 200):
        k = artifact_key(name, "summary")
        assert re.fullmatch(r"[a-z0-9-]+", k) and k.endswith("-summary") and len(k) < 80
    assert artifact_key("head_a", "steps") == "head-a-steps"


def test_summary_markdown_has_the_quality_figures_and_the_preview(make_sphere):
    V, F = make_sphere(2)
    png = preview_png(V, F, {"p": [0.0, 0.0, 1.0]})
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 150_000
    md = summary_markdown(REPORT, png)
    assert md.startswith("# anatomorph: head_a")
    assert "2 steps, 1 ran, 1 reused" in md
    assert "| orientation confidence | 0.85 |" in md
    assert "| landmarks below confidence 0.3 | 1: alar_left |" in md
    assert "| watertight after clean-up | yes |" in md and "| head cut below the neck | no |" in md
    assert "| clean-up: holes closed | 3 |" in md
    assert "![preview of head_a](data:image/png;base64," in md
    assert steps_table(REPORT) == [{"step": "ingest", "status": "reused", "seconds": 0.01, "why": ""},
                                   {"step": "clean", "status": "ran", "seconds": 1.5,
                                    "why": "input 'mesh' changed"}]


def test_serve_rejects_a_bad_cron_and_a_bad_folder(tmp_path, capsys):
    assert main(["serve", str(tmp_path), "--cron", "every night"]) == 2
    assert "not a valid cron expression" in capsys.readouterr().err
    assert main(["serve", str(tmp_path / "nope"), "--cron", "0 2 * * *"]) == 2
    assert "no such folder" in capsys.readouterr().err


# -- serve: a deployment with its schedule ---------------------------------------------

def _client_for(url):
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, temporary_settings

    class _C:
        def __enter__(self):
            self.ts = temporary_settings(updates={PREFECT_API_URL: url})
            self.ts.__enter__()
            self.c = get_client(sync_client=True).__enter__()
            return self.c

        def __exit__(self, *exc):
            self.c.__exit__(*exc)
            self.ts.__exit__(*exc)

    return _C()


def _gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.slow
def test_serve_creates_a_cron_deployment_and_stops_cleanly(tmp_path, prefect_server):
    scans = tmp_path / "scans"
    scans.mkdir()
    env = {**os.environ, "PREFECT_API_URL": prefect_server}
    log = open(tmp_path / "serve.log", "wb")
    p = subprocess.Popen([sys.executable, "-m", "anatomorph.flows.cli", "serve", str(scans), "--out", str(tmp_path / "out"),
                          "--cron", "0 2 * * *", "--timezone", "Europe/Paris", "--jobs", "1"],
                         cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                         start_new_session=True)
    try:
        dep = None
        with _client_for(prefect_server) as c:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 180 and p.poll() is None:
                try:
                    dep = c.read_deployment_by_name("batch/nightly-scans")
                    break
                except Exception:  # not registered yet
                    time.sleep(0.5)
            assert dep is not None, (tmp_path / "serve.log").read_text()
            assert dep.entrypoint == "anatomorph.flows.serve.batch_flow"
            assert dep.parameters["dir"] == str(scans.resolve()) and dep.parameters["jobs"] == 1
            assert not dep.paused
            [sch] = dep.schedules
            assert sch.active and sch.schedule.cron == "0 2 * * *" and sch.schedule.timezone == "Europe/Paris"
            t0 = time.monotonic()  # the runner is in its loop once it has polled: status READY
            while c.read_deployment(dep.id).status.value != "READY" and time.monotonic() - t0 < 90:
                time.sleep(0.5)
            assert c.read_deployment(dep.id).status.value == "READY", (tmp_path / "serve.log").read_text()
            p.send_signal(signal.SIGTERM)
            assert p.wait(timeout=60) == 0, (tmp_path / "serve.log").read_text()
            assert c.read_deployment(dep.id).paused  # the schedule stops with serve
        t0 = time.monotonic()
        while not _gone(p.pid) and time.monotonic() - t0 < 10:
            time.sleep(0.2)
        assert _gone(p.pid), "serve left processes behind"
        assert "serving deployment 'batch/nightly-scans'" in (tmp_path / "serve.log").read_text()
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        log.close()


# -- the dashboard in a browser ---------------------------------------------------------

def _chromium(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                           "--no-first-run", "--disable-extensions", *args],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
@pytest.mark.sources
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs Debian's chromium)")
def test_dashboard_shows_the_flow_run_and_its_artifacts_in_chromium(tmp_path, batch_heads, monkeypatch, capsys):
    """Start `anatomorph dashboard`, run one target against it, and look at the flow run's
    Artifacts tab in headless Chromium: the page must name the flow run and list the
    artifacts; a screenshot is kept (ANATOMORPH_SCREENSHOT=path copies it there)."""
    from anatomorph.flows._runtime import state_dir

    dash_log = open(tmp_path / "dashboard.log", "w+")
    port = _free_port()
    p = subprocess.Popen([sys.executable, "-m", "anatomorph.flows.cli", "dashboard", "--port", str(port)], cwd=ROOT,
                         env={k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"},
                         stdout=dash_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        text = ""
        while "Ctrl-C stops" not in text and time.monotonic() - t0 < 180 and p.poll() is None:
            time.sleep(0.5)
            text = (tmp_path / "dashboard.log").read_text()
        ui = f"http://127.0.0.1:{port}"
        assert f"dashboard: {ui}" in text and f"export PREFECT_API_URL={ui}/api" in text, text
        db = state_dir() / "dashboard" / "prefect.db"
        assert db.exists() and ROOT not in db.resolve().parents  # state outside the source tree

        scan = tmp_path / "head a.ply"
        scan.write_bytes(encode_ply(*batch_heads["a"]))
        # in a process of its own: Prefect's process-wide event and log workers would stay
        # bound to this dashboard (gone after the test) and lose later tests' task runs
        env = {**os.environ, "PREFECT_API_URL": f"{ui}/api"}
        r = subprocess.run([sys.executable, "-m", "anatomorph.flows.cli", "run", str(scan), "--out", str(tmp_path / "out"),
                            "--until", "landmarks"], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]

        with _client_for(f"{ui}/api") as c:
            from prefect.client.schemas.filters import FlowFilter, FlowFilterName

            [fr] = c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=["build-model"])))
            arts = {a.key: a for a in c.read_artifacts() if a.flow_run_id == fr.id}
        assert fr.state_name == "Completed"
        assert set(arts) == {"head-a-summary", "head-a-steps", "head-a-preview"}
        md = arts["head-a-summary"].data
        assert "orientation confidence" in md and "data:image/png;base64," in md
        steps = [r["step"] for r in json.loads(arts["head-a-steps"].data)]
        assert {"ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks"} <= set(steps)

        url = f"{ui}/v2/runs/flow-run/{fr.id}?tab=Artifacts"
        dom = ""
        for budget in (10000, 20000, 40000):  # the UI is a JS app: let it load its data
            dom = _chromium(f"--virtual-time-budget={budget}", "--dump-dom", url).stdout
            if fr.name in dom and "head-a-summary" in dom:
                break
        assert fr.name in dom, dom[-2000:]
        for key in arts:
            assert key in dom
        shot = tmp_path / "flow-run.png"
        _chromium("--virtual-time-budget=20000", "--window-size=1400,900", f"--screenshot={shot}", url)
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000
        if os.environ.get("ANATOMORPH_SCREENSHOT"):
            shutil.copy(shot, os.environ["ANATOMORPH_SCREENSHOT"])

        p.send_signal(signal.SIGINT)  # Ctrl-C
        assert p.wait(timeout=60) == 0
        assert "dashboard: stopping" in (tmp_path / "dashboard.log").read_text()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        dash_log.close()
    # the server process went with it
    import httpx

    with pytest.raises(httpx.HTTPError):
        httpx.get(f"{ui}/api/health", timeout=2)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
