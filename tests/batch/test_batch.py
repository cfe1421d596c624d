"""``anatomorph batch``: discovery and naming, failures that stay one line, the summary,
and a re-run that reuses everything."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest

from anatomorph.flows.batch import discover, run_target, target_names
from anatomorph.flows.cli import build_parser, main
from anatomorph.tasks.store import encode_ply

MODEL = ("ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks")
NAN_OBJ = b"v 0 0 0\nv nan 1 0\nv 0 1 0\nf 1 2 3\n"


def _obj(V, F) -> bytes:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F.tolist()]
    return ("\n".join(lines) + "\n").encode()


# -- fast: discovery, names, failures --------------------------------------------------

def test_discover_skips_hidden_partial_unsupported_and_subfolders(tmp_path):
    for n in ("b.ply", "A.OBJ", "c.stl", "d.off", "e.glb", ".hidden.ply", "x.ply.part", "y.obj.tmp",
              "notes.txt", "mesh.xyz", "z.ply~"):
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "f.ply").write_bytes(b"x")
    (tmp_path / ".git").mkdir()
    (tmp_path / ".git" / "g.ply").write_bytes(b"x")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "clean.ply").write_bytes(b"x")
    (tmp_path / "dir.ply").mkdir()
    assert [p.name for p in discover(tmp_path)] == ["A.OBJ", "b.ply", "c.stl", "d.off", "e.glb"]
    rec = discover(tmp_path, recursive=True, exclude=[tmp_path / "out"])
    assert [str(p.relative_to(tmp_path)) for p in rec] == ["A.OBJ", "b.ply", "c.stl", "d.off", "e.glb",
                                                          "sub/f.ply"]


def test_names_are_safe_unique_and_deterministic():
    from anatomorph.tasks.target.export.publish import safe_name

    paths = [Path(p) for p in ("head.obj", "head.ply", "a b.ply", "a_b.ply", "tête.ply", "index.html.ply",
                               "x.error.log.stl", "summary.json.off", "....ply", "Case.ply", "case.stl",
                               "head_ply.stl", "sub/head.ply")]
    names = target_names(paths)
    assert names == target_names(paths)
    assert len({n.lower() for n in names}) == len(names)
    for n in names:
        assert safe_name(n) == n and "/" not in n and not n.startswith(".") and ".." not in n
        assert n.lower() not in ("index.html", "summary.json") and not n.endswith(".error.log")
    assert names[:2] == ["head_obj", "head_ply"]
    assert names[2:4] == ["a_b_ply", "a_b_ply_2"]
    assert names[4] == "t_te"
    assert names[5] == "index.html_2"


def test_unexpected_exception_is_one_line_and_its_traceback_goes_to_a_log(tmp_path, monkeypatch):
    import anatomorph.flows.api

    def boom(*args, **kwargs):
        print("some step output")
        raise ZeroDivisionError("division by zero\nsecond line")

    monkeypatch.setattr(anatomorph.flows.api, "build_model", boom)
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    r = run_target({"index": 1, "name": "x", "path": str(tmp_path / "x.ply"), "out": str(tmp_path / "out")})
    assert r["status"] == "failed"
    assert r["reason"] == "ZeroDivisionError: division by zero second line"
    log = (tmp_path / "out" / "x.error.log").read_text()
    assert "Traceback" in log and "some step output" in log and "ZeroDivisionError" in log
    assert not (tmp_path / "out" / "x").exists()


def test_bad_folder_and_empty_folder_exit_2(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "no such folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".x.ply").write_bytes(b"x")
    assert main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "no mesh files" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "empty"), "--set", "clean.nope=1"]) == 2
    assert "has no parameter 'nope'" in capsys.readouterr().err


def test_help_documents_the_exit_codes():
    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["batch"]
    text = sub.format_help()
    for code in ("0  every target succeeded", "3  some targets failed", "4  every target failed"):
        assert code in text


def test_every_target_broken_exits_4(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    d = tmp_path / "scans"
    d.mkdir()
    (d / "nan.obj").write_bytes(NAN_OBJ)
    (d / "empty.ply").write_bytes(b"")
    out = tmp_path / "out"
    rc = main(["batch", str(d), "--out", str(out), "--cache", str(tmp_path / "cache"), "--until", "landmarks"])
    cap = capsys.readouterr()
    assert rc == 4
    assert "starting a temporary Prefect" not in cap.err  # bad files fail before Prefect
    s = json.loads((out / "summary.json").read_text())
    assert s["counts"] == {"total": 2, "done": 0, "failed": 2} and s["exit_code"] == 4
    assert [t["name"] for t in s["targets"]] == ["empty", "nan"]
    assert "empty" in s["targets"][0]["reason"] and "NaN" in s["targets"][1]["reason"]
    assert "Traceback" not in cap.err + cap.out
    assert sorted(p.name for p in out.iterdir()) == ["empty.error.log", "index.html", "nan.error.log",
                                                     "summary.json"]


# -- real heads ------------------------------------------------------------------------

def _reports(out: Path, names) -> dict[str, dict]:
    return {n: json.loads((out / n / "report.json").read_text()) for n in names}


def _write_scans(d: Path, batch_heads) -> None:
    """The 6 + 1 batch: 5 small HM08 heads and 1 broken file (plus files
    the batch must skip)."""
    d.mkdir()
    files = {"head a.ply": "a", "tête b.ply": "b", "head_c.ply": "c", "head_d.ply": "d", "head_e.ply": "e"}
    for fname, k in files.items():
        (d / fname).write_bytes(encode_ply(*batch_heads[k]))
    (d / "head_c.obj").write_bytes(NAN_OBJ)  # broken, and shares its stem with head_c.ply
    (d / ".hidden.ply").write_bytes(encode_ply(*batch_heads["a"]))  # all skipped
    (d / "e.ply.part").write_bytes(encode_ply(*batch_heads["e"]))
    (d / "notes.txt").write_text("not a mesh")
    (d / "sub").mkdir()
    (d / "sub" / "f.ply").write_bytes(encode_ply(*batch_heads["e"]))


ALL = ["head_a", "head_c_obj", "head_c_ply", "head_d", "head_e", "t_te_b"]
GOOD = ["head_a", "head_c_ply", "head_d", "head_e", "t_te_b"]


@pytest.mark.slow
@pytest.mark.sources
def test_batch_6_with_1_broken_summary_and_rerun_reuses_everything(tmp_path, batch_heads, capsys, monkeypatch):
    """A batch of 6 heads, 1 broken: 5 succeed, 1 fails with a clear reason, exit code 3,
    the summary is right; the second run reuses everything. Its own cache: every head
    must compute here whatever ran before it in the session."""
    monkeypatch.delenv("PREFECT_API_URL", raising=False)  # the batch starts its own server
    d = tmp_path / "scans dir"
    _write_scans(d, batch_heads)
    out = tmp_path / "out"
    args = ["batch", str(d), "--out", str(out), "--jobs", "2", "--until", "landmarks",  # orchestration, not geometry
            "--cache", str(tmp_path / "cache")]

    t0 = time.perf_counter()
    rc = main(args)
    cold = time.perf_counter() - t0
    cap = capsys.readouterr()
    assert rc == 3, cap.err
    assert cap.err.count("starting a temporary Prefect API server") == 1  # one for the batch
    assert "Traceback" not in cap.err + cap.out
    assert re.search(r"\[2/6\] head_c_obj … failed: .*head_c\.obj: .*NaN", cap.err), cap.err
    assert re.search(r"\[1/6\] head_a … done in [\d.]+ s \([1-9]\d* ran, \d+ reused\)", cap.err), cap.err
    for i, n in enumerate(ALL, 1):
        assert f"[{i}/6] {n} … started" in cap.err
    assert re.search(r"batch: \d/6 done, [01] failed, ETA ", cap.err)  # overall progress
    assert "batch: 5/6 done, 1 failed, finished in" in cap.err
    assert re.search(r"^head_c_obj\s+failed\s", cap.out, re.M) and f"index:   {out / 'index.html'}" in cap.out

    s = json.loads((out / "summary.json").read_text())
    assert s["exit_code"] == 3 and s["counts"] == {"total": 6, "done": 5, "failed": 1} and s["jobs"] == 2
    by = {t["name"]: t for t in s["targets"]}
    assert list(by) == ALL
    bad = by["head_c_obj"]
    assert bad["status"] == "failed" and "head_c.obj" in bad["reason"] and "NaN" in bad["reason"]
    assert "\n" not in bad["reason"]
    assert bad["log"] == "head_c_obj.error.log" and (out / bad["log"]).exists()
    assert not (out / "head_c_obj").exists()  # nothing published for the failed target
    assert by["t_te_b"]["input"] == str(d / "tête b.ply")
    for n in GOOD:
        t = by[n]
        # its own steps ran (template steps in the DAG may be reused from another target)
        listed = _reports(out, [n])[n]["steps"]  # ("sources" is listed once per pinned source)
        steps = {st["step"]: st["status"] for st in listed}
        assert t["status"] == "done" and all(steps[m] == "ran" for m in MODEL if m in steps), steps
        assert t["steps_ran"] >= len(MODEL) and t["steps_ran"] + t["steps_reused"] == len(listed)
        assert t["report"] == f"{n}/report.html" and (out / t["report"]).exists()
        q = t["quality"]
        assert 0 < q["orientation_confidence"] <= 1
        assert isinstance(q["low_confidence_landmarks"], list)
        assert q["clean_watertight"] is True and q["head_cut"] is False
        assert _reports(out, [n])[n]["orchestrated_by_prefect"] is True
    page = (out / "index.html").read_text()
    for n in GOOD:
        assert f"href='{n}/report.html'" in page
    assert "href='head_c_obj/report.html'" not in page and "head_c_obj.error.log" in page
    assert "NaN" in page
    # nothing outside OUT, nothing unexpected inside it
    assert sorted(p.name for p in out.iterdir()) == sorted(GOOD + ["head_c_obj.error.log", "index.html",
                                                                  "summary.json"])

    # second run: everything is answered from the cache, no Prefect server needed
    t0 = time.perf_counter()
    rc = main(args)
    warm = time.perf_counter() - t0
    cap = capsys.readouterr()
    with capsys.disabled():  # shown with -s
        print(f"\nbatch of 6 (5 heads + 1 broken), 2 jobs: cold {cold:.1f} s, warm re-run {warm:.1f} s")
    assert rc == 3
    assert "starting a temporary Prefect" not in cap.err
    for n, rep in _reports(out, GOOD).items():
        assert {st["status"] for st in rep["steps"]} == {"reused"} and set(MODEL) <= {st["step"] for st in rep["steps"]}, n
    s2 = json.loads((out / "summary.json").read_text())
    assert [(t["name"], t["status"], t.get("reason")) for t in s2["targets"]] == \
        [(t["name"], t["status"], t.get("reason")) for t in s["targets"]]
    assert all(t["steps_ran"] == 0 for t in s2["targets"] if t["status"] == "done")

    # the broken scan is replaced by a good one (head e's geometry, as OBJ): only it runs,
    # and only its ingest — the ingested mesh is head_e's, so every later step is a hit
    (d / "head_c.obj").write_bytes(_obj(*batch_heads["e"]))
    t0 = time.perf_counter()
    rc = main(args)
    fixed = time.perf_counter() - t0
    cap = capsys.readouterr()
    s3 = json.loads((out / "summary.json").read_text())
    by3 = {t["name"]: t for t in s3["targets"]}
    with capsys.disabled():
        print(f"after fixing the broken scan: {fixed:.1f} s (head_c_obj: {by3['head_c_obj'].get('steps_ran')} "
              f"ran, {by3['head_c_obj'].get('steps_reused')} reused; 5 targets reused)")
    assert rc == 0, cap.err
    assert by3["head_c_obj"]["status"] == "done" and by3["head_c_obj"]["steps_ran"] >= 1
    assert all(by3[n]["steps_ran"] == 0 and by3[n]["steps_reused"] >= len(MODEL) for n in GOOD)
    assert not (out / "head_c_obj.error.log").exists()
    assert "[2/6] head_c_obj … done in" in cap.err and "batch: 6/6 done, 0 failed" in cap.err


_FILES = ("clean.ply", "head.ply", "levelset.npz", "landmarks.json", "orientation.json")


@pytest.mark.slow
@pytest.mark.sources
def test_dask_local_cluster_of_2_workers_gives_the_local_digests(tmp_path, batch_heads, capsys, monkeypatch):
    """``--dask local --jobs 2``, with a fresh cache: a good head computed in a Dask
    worker (the broken file fails on the other) has byte-identical outputs to the local
    run's (session store: computed by the test above, else here)."""
    from anatomorph.tasks.store import sha256_file

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    d = tmp_path / "scans"
    d.mkdir()
    (d / "head a.ply").write_bytes(encode_ply(*batch_heads["a"]))
    (d / "head_c.obj").write_bytes(NAN_OBJ)
    # the local run (in this process; answered from the session store when the test above ran)
    assert main(["run", str(d / "head a.ply"), "--out", str(tmp_path / "local"), "--until", "landmarks"]) == 0
    capsys.readouterr()
    t0 = time.perf_counter()
    rc = main(["batch", str(d), "--out", str(tmp_path / "dask"), "--cache", str(tmp_path / "dask-cache"), "--until", "landmarks",
               "--dask", "local", "--jobs", "2"])
    dt = time.perf_counter() - t0
    cap = capsys.readouterr()
    with capsys.disabled():
        print(f"\nDask local cluster, 2 workers, 1 head + 1 broken, fresh cache: {dt:.1f} s")
    assert rc == 3, cap.err
    assert "2 Dask workers" in cap.err and "[1/2] head_a … started" in cap.err
    assert re.search(r"\[2/2\] head_c … failed: .*NaN", cap.err), cap.err
    s = json.loads((tmp_path / "dask" / "summary.json").read_text())
    assert s["dask"] == "local" and s["counts"] == {"total": 2, "done": 1, "failed": 1}
    t = s["targets"][0]
    assert t["name"] == "head_a" and t["steps_ran"] >= len(MODEL)  # computed in the cluster
    assert (tmp_path / "dask-cache" / "steps").is_dir()  # the cache the workers were given
    for f in _FILES:
        assert sha256_file(tmp_path / "dask" / "head_a" / f) == sha256_file(tmp_path / "local" / "head_a" / f), f
    rep_l, rep_d = (json.loads((tmp_path / w / "head_a" / "report.json").read_text()) for w in ("local", "dask"))
    assert [st["outputs"] for st in rep_l["steps"]] == [st["outputs"] for st in rep_d["steps"]]
