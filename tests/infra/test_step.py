"""The cached-step recipe: keys, hits, misses, explanations, corruption, concurrency,
and a killed writer."""

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from anatomorph.tasks.steps import NeedsCompute, explain, resolving, run_context, step
from anatomorph.tasks.store import Store

CALLS = {"n": 0}


@step("scale", 1)
def scale(ctx, x, *, k: float = 2.0):
    CALLS["n"] += 1
    a = ctx.store.load_arrays(x)["a"]
    return {"y": ctx.store.put_arrays(a=a * k)}


@step("shift", 1)
def shift(ctx, y, *, d: float = 1.0):
    CALLS["n"] += 1
    a = ctx.store.load_arrays(y)["a"]
    return {"z": ctx.store.put_arrays(a=a + d)}


def chain(store, k=2.0, d=1.0, slot="t"):
    with run_context(store, slot=slot, mode="direct") as rc:
        x = store.put_arrays(a=np.arange(4.0))
        z = shift(y=scale(x=x, k=k)["y"], d=d)["z"]
    return z, {e.step: e for e in rc.events}


@pytest.fixture
def store(tmp_path):
    return Store(tmp_path / "c")


def test_second_run_reuses_everything(store):
    z1, ev1 = chain(store)
    z2, ev2 = chain(store)
    assert z1 == z2
    assert [ev1[s].status for s in ("scale", "shift")] == ["ran", "ran"]
    assert [ev2[s].status for s in ("scale", "shift")] == ["reused", "reused"]
    assert np.array_equal(store.load_arrays(z1)["a"], np.arange(4.0) * 2 + 1)


@step("timed", 1)
def timed(ctx, x):
    t0 = time.perf_counter()
    a = ctx.store.load_arrays(x)["a"]
    ctx.time("load", time.perf_counter() - t0 + CALLS["n"])  # differs from call to call
    CALLS["n"] += 1
    return {"y": ctx.store.put_arrays(a=a + 1)}


def test_timings_go_to_the_record_and_events_never_the_artifacts(tmp_path):
    """Two cold runs into two empty stores: the timings differ, the artifact does not; a
    cache hit reports the timings of the run that computed it."""
    outs, evs = [], []
    for i in range(2):
        st = Store(tmp_path / f"c{i}")
        with run_context(st, slot="t", mode="direct") as rc:
            outs.append(timed(x=st.put_arrays(a=np.arange(3.0)))["y"])
            again = timed(x=st.put_arrays(a=np.arange(3.0)))["y"]
        assert again == outs[-1]
        ran, hit = rc.events
        assert (ran.status, hit.status) == ("ran", "reused")
        assert set(ran.timings) == {"load"} and hit.timings == ran.timings
        assert st.read_record(ran.key)["timings"] == ran.timings
        evs.append(ran)
    assert outs[0].digest == outs[1].digest
    assert evs[0].timings != evs[1].timings


def test_param_change_reruns_that_step_and_downstream_only(store):
    chain(store)
    _, ev = chain(store, d=5.0)
    assert ev["scale"].status == "reused" and ev["shift"].status == "ran"
    assert "parameter 'd' 1.0 -> 5.0" in ev["shift"].why
    _, ev = chain(store, k=3.0, d=5.0)
    assert ev["scale"].status == "ran" and ev["shift"].status == "ran"
    assert "parameter 'k'" in ev["scale"].why and "input 'y' changed" in ev["shift"].why


def test_default_and_explicit_parameter_share_a_key(store):
    chain(store)
    _, ev = chain(store, k=2.0)
    assert ev["scale"].status == "reused"


def test_missing_output_is_recomputed(store):
    z, _ = chain(store)
    store.path(z).unlink()
    _, ev = chain(store)
    assert ev["shift"].status == "ran" and ev["scale"].status == "reused"
    assert store.verify(z)


def test_tampered_output_is_detected_and_recomputed(store):
    z, _ = chain(store)
    p = store.path(z)
    raw = bytearray(p.read_bytes())
    raw[-1] ^= 0xFF
    p.write_bytes(bytes(raw))
    _, ev = chain(store)
    assert ev["shift"].status == "ran"
    assert store.verify(z)


def test_resolve_mode_raises_on_first_miss_and_never_computes(store):
    chain(store)
    n = CALLS["n"]
    with resolving(store, "t"):
        x = store.put_arrays(a=np.arange(4.0))
        y = scale(x=x)["y"]
        with pytest.raises(NeedsCompute) as ei:
            shift(y=y, d=9.0)
    assert ei.value.step == "shift" and CALLS["n"] == n


def test_code_version_is_in_the_key(store):
    comps = scale.components({"x": store.put_json(1), "k": 2.0})
    assert comps["version"] == 1 and len(comps["code"]) == 64
    assert set(comps["libs"]) >= {"numpy", "scipy", "trimesh"}
    other = dict(comps, version=2)
    assert scale.key_of(other) != scale.key_of(comps)
    assert "step version 1 -> 2" in explain(comps, other)


def test_explain_first_run():
    assert "no earlier run" in explain(None, {"inputs": {}})


# --------------------------------------------------------------- processes ---------

SCRIPT = textwrap.dedent("""
    import contextlib, sys, time, os
    from pathlib import Path
    sys.path.insert(0, {root!r})
    import numpy as np
    from anatomorph.tasks.steps import step, run_context
    from anatomorph.tasks.store import Store
    mode = sys.argv[2]
    arrived = Path(sys.argv[1]).parent / "arrived"

    if mode == "contend":  # each process marks that it missed the key and goes for its lock
        real_lock = Store.lock

        @contextlib.contextmanager
        def lock(self, name):
            if not name.startswith("slot-"):
                arrived.mkdir(exist_ok=True)
                (arrived / str(os.getpid())).touch()
            with real_lock(self, name):
                yield
        Store.lock = lock

    @step("slow", 1)
    def slow(ctx, *, n: int):
        if mode == "contend":  # hold the key until the other process has missed it too
            t0 = time.monotonic()
            while len(list(arrived.iterdir())) < 2:
                if time.monotonic() - t0 > 120:
                    sys.exit("the other process never reached the key")
                time.sleep(0.01)
        ref = ctx.store.put_arrays(a=np.arange(n, dtype=float))
        if mode == "hang-after-write":
            print("WROTE", flush=True)
            time.sleep(60)
        return {{"out": ref}}

    if mode == "hang-in-write":
        import anatomorph.tasks.store as st
        real = os.fsync
        def stall(fd):
            print("WRITING", flush=True)
            time.sleep(60)
        st.os.fsync = stall
    store = Store(sys.argv[1])
    with run_context(store, slot="p", mode="direct") as rc:
        out = slow(n=100000)["out"]
    print("DONE", out.digest, rc.events[0].status, flush=True)
    if mode == "contend":
        print(rc.events[0].why, flush=True)
""")


def _script(tmp_path):
    p = tmp_path / "slow_step.py"
    p.write_text(SCRIPT.format(root=str(Path(__file__).resolve().parents[2])))
    return p


def test_two_processes_same_key_compute_once_and_agree(tmp_path):
    """Whichever process computes holds the key until the other has missed it too (not for
    a fixed time, which a slow start of the second interpreter could outlast): the other
    then waits on the lock and takes the first one's result."""
    script = _script(tmp_path)
    cache = tmp_path / "shared"
    procs = [subprocess.Popen([sys.executable, str(script), str(cache), "contend"], env=dict(os.environ),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    lines = [o[0].strip().splitlines() for o in outs]
    done = [ln[0].split() for ln in lines]
    assert done[0][1] == done[1][1]  # same digest
    by = {d[2]: ln[1] for d, ln in zip(done, lines)}
    assert sorted(by) == ["ran", "reused"]  # computed once
    assert by["reused"] == "computed by a concurrent run"  # it missed the key, then the lock made it wait


@pytest.mark.parametrize("mode,marker", [("hang-after-write", "WROTE"), ("hang-in-write", "WRITING")])
def test_killed_run_leaves_nothing_trusted(tmp_path, mode, marker):
    script = _script(tmp_path)
    cache = tmp_path / "c"
    p = subprocess.Popen([sys.executable, str(script), str(cache), mode], env=dict(os.environ),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line.strip() == marker
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    # no step record was written, so the next run computes (and may reuse the lock at once)
    assert not list((cache / "steps").rglob("*.json")) if (cache / "steps").exists() else True
    done = subprocess.run([sys.executable, str(script), str(cache), "normal"], env=dict(os.environ),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    _, digest, status = done.stdout.split()
    assert status == "ran"
    store = Store(cache)
    obj = next(store.objects.rglob(f"{digest}.npz"))
    import hashlib
    assert hashlib.sha256(obj.read_bytes()).hexdigest() == digest
    # a temp file of the killed writer is never named like an object
    for f in store.objects.rglob("*"):
        if f.is_file() and not f.name.startswith("."):
            assert hashlib.sha256(f.read_bytes()).hexdigest() == f.name.split(".")[0]


def test_code_hash_follows_project_imports():
    """A step's key covers the project modules its folder imports (here landmarks ->
    curvature, orient), not only its own folder; infrastructure modules stay out."""
    from anatomorph.tasks.target.landmarks.task import landmarks

    files = {Path(f).relative_to(Path(__file__).resolve().parents[2]).as_posix() for f in landmarks.code}
    assert {"tasks/target/landmarks/core.py", "tasks/target/curvature/core.py", "tasks/target/orient/core.py"} <= files
    assert not files & {"tasks/store.py", "tasks/steps.py", "tasks/errors.py"}


def test_untimed_moves_every_seconds_entry_to_the_timings(store):
    from anatomorph.tasks.steps import StepContext

    ctx = StepContext(scale, store)
    rep = {"quality": {"n": 3}, "seconds": {"total": 2.5, "open": 1.0},
           "attempts": [{"n_tets": 5, "seconds": 1.25}, {"n_tets": 6, "seconds": 0.5}], "flag": True}
    assert ctx.untimed(rep) == {"quality": {"n": 3}, "attempts": [{"n_tets": 5}, {"n_tets": 6}], "flag": True}
    assert ctx.timings == {"seconds.total": 2.5, "seconds.open": 1.0, "attempts.0.seconds": 1.25,
                           "attempts.1.seconds": 0.5}
    assert rep["seconds"]["total"] == 2.5   # the core's report is left as it was
