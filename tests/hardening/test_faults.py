"""Faults: a batch killed at random points and re-run gives the digests of an
uninterrupted batch; disk full / read-only output folder give one clear line and leave
the published folder as it was; a tampered cache object is detected and recomputed;
the per-step time limit and the memory guard end a step with one line."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from anatomorph.flows.cli import main
from anatomorph.tasks.store import Store, encode_ply
from tests.hardening.meshgen import run_cli
from tests._hang import never_ending_pythonpath

ROOT = Path(__file__).resolve().parents[2]
LM = ["--until", "landmarks"]


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _digests(out: Path) -> dict[str, dict]:
    """What must not depend on interruptions: per target, run.json (its scan digest,
    parameters and the digests of what it wrote), the outputs of every step in
    report.json, and the bytes of every published file but the report."""
    res = {}
    for rj in sorted(out.glob("*/run.json")):
        d = rj.parent
        rep = json.loads((d / "report.json").read_text())
        res[d.name] = {"run": json.loads(rj.read_text()),
                       "steps": {s["step"]: s["outputs"] for s in rep["steps"]},
                       "files": {k: v for k, v in _snapshot(d).items()
                                 if k not in ("report.json", "report.html", "run.json")}}
    return res


def _batch_cmd(scans: Path, out: Path, cache: Path) -> list[str]:
    return [sys.executable, "-m", "anatomorph.flows.cli", "batch", str(scans), "--out", str(out), "--cache", str(cache),
            "--jobs", "2", *LM, "--set", "levelset.resolution=32", "--set", "orient.n_samples=10000"]


def _kill_batch_when(cmd, when) -> str:
    """Start the batch in its own process group and SIGKILL the whole group (parent and
    workers) ``when[1]`` seconds after the first stderr line holding ``when[0]``.
    Returns the stderr seen."""
    p = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, start_new_session=True)
    seen: list[str] = []
    hit = threading.Event()

    def read() -> None:
        for line in p.stderr:
            seen.append(line)
            if when[0] in line:
                hit.set()
        hit.set()  # (also when the batch ended by itself)

    th = threading.Thread(target=read, daemon=True)
    th.start()
    hit.wait(300)
    time.sleep(when[1])
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=60)
    th.join(timeout=10)
    return "".join(seen)


@pytest.mark.slow
@pytest.mark.sources
def test_batch_killed_at_random_points_then_rerun_gives_the_uninterrupted_digests(
        tmp_path, hardening_heads, prefect_server):
    scans = tmp_path / "scans"
    scans.mkdir()
    for k in ("a", "b"):                # two targets keep the test short; jobs 2 runs both at once
        (scans / f"head_{k}.ply").write_bytes(hardening_heads[k])
    # the uninterrupted batch: its own cache and OUT
    r = subprocess.run(_batch_cmd(scans, tmp_path / "ref", tmp_path / "ref-cache"), cwd=ROOT,
                       env=dict(os.environ), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    ref = _digests(tmp_path / "ref")
    assert sorted(ref) == ["head_a", "head_b"]

    # the interrupted one: killed (parent and workers, SIGKILL) at seeded random moments
    # and right after the first target finished, then re-run to the end
    rng = random.Random(9)
    cmd = _batch_cmd(scans, tmp_path / "out", tmp_path / "cache")
    points = [(" started", round(rng.uniform(0.5, 4.0), 2)), (" done in ", 0.0)]
    cut = 0  # kills that hit a target between its start and its end
    for when in points:
        seen = _kill_batch_when(cmd, when)
        started = {ln.split("]")[0] for ln in seen.splitlines() if ln.rstrip().endswith("started")}
        ended = {ln.split("]")[0] for ln in seen.splitlines() if " done in " in ln or " failed: " in ln}
        cut += bool(started - ended)
    assert cut >= 1  # at least one kill interrupted a target mid-way
    r = subprocess.run(cmd, cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    got = _digests(tmp_path / "out")
    assert sorted(got) == sorted(ref)
    for name in ref:
        assert got[name]["steps"] == ref[name]["steps"], name
        assert got[name]["files"] == ref[name]["files"], name
        a, b = dict(got[name]["run"]), dict(ref[name]["run"])
        assert a == b, name
    n, bad = Store(tmp_path / "cache").verify_objects()
    assert n > 0 and not bad
    sys.__stderr__.write(f"\nkill-and-resume: {len(points)} kills at {points} ({cut} mid-target); digests of "
                         f"{len(ref)} targets identical to the uninterrupted batch; {n} objects verified\n")


# -- one real target in the session store (computed once, then answered from the cache)

@pytest.fixture(scope="module")
def head_scan(hardening_heads, tmp_path_factory):
    d = tmp_path_factory.mktemp("head")
    scan = d / "head.ply"
    scan.write_bytes(hardening_heads["e"])
    return scan


def _published(tmp_path: Path, scan: Path) -> tuple[Path, dict]:
    out = tmp_path / "out"
    rc, so, se = run_cli(["run", str(scan), "--out", str(out), *LM])
    assert rc == 0, se
    return out, _snapshot(out / "head")


def _under(path, folder: Path) -> bool:
    try:
        Path(os.path.abspath(path)).relative_to(folder)
        return True
    except ValueError:
        return False


@pytest.mark.sources
@pytest.mark.parametrize("fault", ["ENOSPC", "EROFS"])
def test_disk_full_or_read_only_output_one_line_and_published_folder_untouched(
        fault, tmp_path, head_scan, monkeypatch):
    import tempfile as tf

    out, before = _published(tmp_path, head_scan)
    folder = (out / "head").resolve()
    real_mkstemp, real_fsync, real_mkdir = tf.mkstemp, os.fsync, os.mkdir

    def mkstemp(*a, **k):  # read-only: nothing can be created under OUT
        d = k.get("dir") or (a[2] if len(a) > 2 else None)
        if fault == "EROFS" and d is not None and _under(d, out.resolve()):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(d))
        return real_mkstemp(*a, **k)

    def fsync(fd):  # disk full: the data of a new file under OUT does not fit
        if fault == "ENOSPC" and _under(os.readlink(f"/proc/self/fd/{fd}"), out.resolve()):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    def mkdir(path, *a, **k):
        if fault == "EROFS" and _under(path, out.resolve()):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_mkdir(path, *a, **k)

    monkeypatch.setattr(tf, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "mkdir", mkdir)
    # a new target into the same OUT, and the published one again (a new report)
    rc, so, se = run_cli(["run", str(head_scan), "--out", str(out), *LM])
    monkeypatch.undo()
    errs = [ln for ln in se.splitlines() if ln.startswith("anatomorph: error:")]
    assert rc == 2 and len(errs) == 1, se
    assert "Traceback" not in se and "internal error" not in se
    assert os.strerror(errno.ENOSPC if fault == "ENOSPC" else errno.EROFS) in errs[0], errs
    assert str(folder) in errs[0], errs  # names the file it could not write
    assert _snapshot(out / "head") == before  # untouched, no temporary files left
    sys.__stderr__.write(f"\n{fault}: {errs[0]}\n")


@pytest.mark.sources
def test_output_folder_under_a_regular_file_is_one_line(tmp_path, head_scan):
    (tmp_path / "afile").write_text("x")
    rc, so, se = run_cli(["run", str(head_scan), "--out", str(tmp_path / "afile" / "out"), *LM])
    errs = [ln for ln in se.splitlines() if ln.startswith("anatomorph: error:")]
    assert rc == 2 and len(errs) == 1 and "Traceback" not in se, se
    assert str(tmp_path / "afile") in errs[0]


@pytest.mark.sources
def test_tampered_cache_object_is_detected_and_recomputed(tmp_path, head_scan):
    cache = Store().root  # the session store: the head is in it (other tests), clean is recomputed
    base = ["run", str(head_scan), "--cache", str(cache), *LM]
    assert run_cli(base + ["--out", str(tmp_path / "o1")])[0] == 0
    rep = json.loads((tmp_path / "o1" / "head" / "report.json").read_text())
    short = {s["step"]: s["outputs"] for s in rep["steps"]}["clean"]["mesh"].split(":")[1]
    obj = next((cache / "objects" / short[:2]).glob(short + "*"))
    data = bytearray(obj.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    obj.write_bytes(bytes(data))
    assert obj in Store(cache).verify_objects()[1]
    rc, so, se = run_cli(base + ["--out", str(tmp_path / "o2")])
    assert rc == 0, se
    st = {s["step"]: s for s in json.loads((tmp_path / "o2" / "head" / "report.json").read_text())["steps"]}
    assert st["clean"]["status"] == "ran" and "missing or corrupt" in st["clean"]["why"]
    assert st["ingest"]["status"] == "reused"
    assert Store(cache).verify_objects()[1] == []  # recomputed: the same bytes again
    for f in ("clean.ply", "landmarks.json", "levelset.npz"):
        assert (tmp_path / "o1" / "head" / f).read_bytes() == (tmp_path / "o2" / "head" / f).read_bytes()


# -- limits ----------------------------------------------------------------------------

def _sphere_scan(path: Path, sub: int = 3) -> Path:
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=sub)
    path.write_bytes(encode_ply(np.asarray(m.vertices), np.asarray(m.faces)))
    return path


def test_step_time_limit_one_line_nothing_kept(tmp_path, monkeypatch):
    import anatomorph.tasks.target.clean.core as cc

    def hang(*a, **k):
        while True:
            time.sleep(0.01)

    monkeypatch.setattr(cc, "clean_mesh", hang)
    scan = _sphere_scan(tmp_path / "ball.ply")
    cache = tmp_path / "cache"
    rc, so, se = run_cli(["run", str(scan), "--out", str(tmp_path / "out"), "--cache", str(cache), *LM,
                          "--step-timeout", "1"])
    errs = [ln for ln in se.splitlines() if ln.startswith("anatomorph: error:")]
    assert rc == 2 and len(errs) == 1 and "Traceback" not in se, se
    assert "step clean exceeded the time limit of 1 s" in errs[0] and str(scan) in errs[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    recs = [json.loads(p.read_text())["step"] for p in (cache / "steps").rglob("*.json")]
    assert recs == ["ingest"]  # no record of clean: nothing half-done is trusted
    assert Store(cache).verify_objects()[1] == []
    assert os.environ.get("ANATOMORPH_STEP_TIMEOUT") is None  # not left behind


_NATIVE_HANG = """
import sys, time
import anatomorph.tasks.target.clean.core as cc
cc.clean_mesh = lambda *a, **k: time.sleep(600)  # stuck outside Python bytecode
from anatomorph.flows.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_step_stuck_in_native_code_is_ended_by_the_watchdog(tmp_path, prefect_server):
    scan = _sphere_scan(tmp_path / "ball.ply")
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-c", _NATIVE_HANG, "run", str(scan), "--out", str(tmp_path / "out"),
                        "--cache", str(tmp_path / "cache"), *LM, "--step-timeout", "1"],
                       cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=300)
    dt = time.monotonic() - t0
    errs = [ln for ln in r.stderr.splitlines() if ln.startswith("anatomorph: error:")]
    assert r.returncode == 2 and len(errs) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "step clean exceeded the time limit of 1 s" in errs[0]
    assert dt < 200  # not the 600 s of the stuck call
    assert not (tmp_path / "out").exists()


_MEMORY = """
import resource, sys
import numpy as np
import anatomorph.tasks.target.clean.core as cc
def greedy(*a, **k):
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    if soft == resource.RLIM_INFINITY or soft > 3 * 2**30:
        raise RuntimeError(f"no address-space limit set ({soft})")
    return np.ones(2 * soft // 8)  # twice the limit: refused at once
cc.clean_mesh = greedy
from anatomorph.flows.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_memory_guard_one_line(tmp_path, prefect_server):
    scan = _sphere_scan(tmp_path / "ball.ply")
    r = subprocess.run([sys.executable, "-c", _MEMORY, "run", str(scan), "--out", str(tmp_path / "out"),
                        "--cache", str(tmp_path / "cache"), *LM, "--max-memory", "3"],
                       cwd=ROOT, env=dict(os.environ), capture_output=True, text=True, timeout=300)
    errs = [ln for ln in r.stderr.splitlines() if ln.startswith("anatomorph: error:")]
    assert r.returncode == 2 and len(errs) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "step clean ran out of memory (the limit is 3.0 GB" in errs[0], errs


@pytest.mark.sources
def test_batch_target_over_its_time_limit_fails_and_the_batch_goes_on(tmp_path, head_scan, monkeypatch):
    """The cached head is done (hits are not timed); a fresh ball, whose clean never ends
    in the workers (not a mesh big enough to take longer than the limit, which depends on
    the machine), fails with the time-limit line; the bad file fails."""
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    # the head into the session store first (cache hits from here on)
    assert run_cli(["run", str(head_scan), "--out", str(tmp_path / "o0"), *LM])[0] == 0
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "head.ply").write_bytes(head_scan.read_bytes())
    _sphere_scan(scans / "ball.ply")
    # (the workers are spawned processes: they take it from their PYTHONPATH)
    monkeypatch.setenv("PYTHONPATH", never_ending_pythonpath(tmp_path / "site"))
    (scans / "bad.obj").write_bytes(b"v 0 0 0\nv nan 1 0\nv 0 1 0\nf 1 2 3\n")
    out = tmp_path / "out"
    rc, so, se = run_cli(["batch", str(scans), "--out", str(out), *LM, "--jobs", "2", "--step-timeout", "0.5"])
    assert rc == 3, se
    s = json.loads((out / "summary.json").read_text())
    by = {t["name"]: t for t in s["targets"]}
    assert by["head"]["status"] == "done"
    assert by["bad"]["status"] == "failed" and "NaN" in by["bad"]["reason"]
    assert by["ball"]["status"] == "failed" and "exceeded the time limit of 0.5 s" in by["ball"]["reason"], by
    assert not (out / "ball").exists() and (out / "ball.error.log").exists()
    assert "Traceback" not in se
