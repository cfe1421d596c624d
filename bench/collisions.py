"""The collisions step before and after its speed-up, on the same recorded inputs: seconds
of each and whether every output is the same bytes.

The inputs are the ones a run recorded: every ``collisions`` step record in the store
(``--cache``) whose input objects are there, one per distinct input set, largest cranium
first (run ``anatomorph demo [--template coarse] --cache DIR`` first; the default and the
coarse template give two sizes). Each is run by the step function itself, bypassing the
cache (a fresh :class:`tasks.steps.StepContext`), in a subprocess on the current checkout
(``new``) and on a detached git worktree of ``--old`` (default: the commit before the
one that added ``geometry.MeshTree``), alternating ``--repeat`` times; the figure of
each side is its fastest run (a shared machine's load only adds time). Per input it
prints the seconds, the speed-up and the sha256 of the five outputs (cranium, jaw,
parts, tongue, report) on each side.

Run: ``nice -n 5 .venv/bin/python bench/collisions.py --cache /tmp/cache_demo [--repeat 2] [--old REV]``.
Records bench/results/collisions.json / .md (bench/harness.py). Goals: on the largest
input the new step takes <= 10 s and is >= 4 times faster than the old one; every
output of every input is byte-identical (0 differing outputs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

#: the kind and extension of each input of the step (the record keeps only digests)
KINDS = {"morphed_skin": ("mesh", ".ply"), "cranium": ("mesh", ".ply"), "jaw": ("mesh", ".ply"),
         "tongue": ("mesh", ".ply"), "parts": ("arrays", ".npz")}


def run_one(cache: str, record: str) -> dict:
    """The step function on the record's inputs, in this process (whichever checkout is on
    the path): seconds and output digests."""
    from anatomorph.tasks.steps import StepContext
    from anatomorph.tasks.store import Ref, Store
    from anatomorph.tasks.target.collisions.task import collisions

    store = Store(cache)
    rec = json.loads(Path(record).read_text())
    inputs = {k: Ref(KINDS[k][0], d, KINDS[k][1]) for k, d in rec["components"]["inputs"].items()}
    params = rec["components"].get("params", {})
    ctx = StepContext(collisions, store)
    t0 = time.perf_counter()
    out = collisions.fn(ctx, **inputs, **params)
    sec = time.perf_counter() - t0
    report = store.load_json(out["report"])
    counts = {k: {"across_before": v["before"]["samples_across"], "across_after": v["after"]["samples_across"],
                  "crossings_after": v["after"]["edge_crossings"], "moved": v["moved_vertices"],
                  "max_move_m": v["max_move_m"]} for k, v in report.items()}
    return {"seconds": sec, "digests": {k: r.digest for k, r in sorted(out.items())}, "counts": counts}


def records(cache: Path) -> list[dict]:
    """One collisions record per distinct input set whose inputs are all in the store,
    largest cranium first."""
    from anatomorph.tasks.store import Ref, Store

    store = Store(str(cache))
    seen, out = set(), []
    for p in sorted((cache / "steps").glob("*/*.json")):
        try:
            rec = json.loads(p.read_text())
        except ValueError:
            continue
        if rec.get("step") != "collisions":
            continue
        ins = rec["components"]["inputs"]
        key = json.dumps(ins, sort_keys=True)
        if key in seen:
            continue
        try:
            refs = {k: Ref(KINDS[k][0], d, KINDS[k][1]) for k, d in ins.items()}
            skin_f = len(store.load_mesh(refs["morphed_skin"])[1])
            cran_f = len(store.load_mesh(refs["cranium"])[1])
        except Exception:   # an input object missing from the store
            continue
        seen.add(key)
        out.append({"record": str(p), "skin_triangles": skin_f, "cranium_triangles": cran_f})
    return sorted(out, key=lambda r: -r["cranium_triangles"])


def _git(*args) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()


def default_old() -> str:
    """The commit before the one that added ``geometry.MeshTree``."""
    added = _git("log", "--format=%H", "--reverse", "-S", "class MeshTree", "--", "tasks/geometry.py").split()
    return _git("rev-parse", f"{added[0]}^") if added else "HEAD"


def in_subprocess(checkout: Path, cache: str, record: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(checkout))
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "collisions.py"), "--run-one", cache, record],
                       cwd=checkout, env=env, capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"run in {checkout} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=os.environ.get("ANATOMORPH_CACHE", str(ROOT / "cache")))
    ap.add_argument("--old", default=None, help="git revision of the old step (default: before MeshTree)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--max-inputs", type=int, default=2)
    ap.add_argument("--run-one", nargs=2, metavar=("CACHE", "RECORD"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.run_one:
        print(json.dumps(run_one(*a.run_one)))
        return 0
    res = Result("collisions").tee()
    recs = records(Path(a.cache))[:a.max_inputs]
    if not recs:
        print(f"no collisions step record with its inputs in {a.cache}: run `anatomorph demo --cache {a.cache}` first")
        res.goal("inputs found", 0, ">=", 1)
        return res.publish()
    old = _git("rev-parse", a.old) if a.old else default_old()
    print(f"old: {old[:12]} ({_git('log', '-1', '--format=%s', old)[:70]}...)")
    print(f"new: {_git('rev-parse', 'HEAD')[:12]} (this checkout)")
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-bench-collisions-"))
    wt = tmp / "old"
    _git("worktree", "add", "--detach", str(wt), old)
    rows = []
    try:
        for r in recs:
            runs = {"old": [], "new": []}
            for _ in range(a.repeat):
                for side, checkout in (("old", wt), ("new", ROOT)):
                    runs[side].append(in_subprocess(checkout, a.cache, r["record"]))
            best = {s: min(x["seconds"] for x in v) for s, v in runs.items()}
            dig = {s: v[0]["digests"] for s, v in runs.items()}
            stable = all(x["digests"] == v[0]["digests"] for v in runs.values() for x in v)
            differ = sorted(k for k in dig["old"] if dig["old"][k] != dig["new"].get(k))
            row = dict(r, old_s=round(best["old"], 2), new_s=round(best["new"], 2),
                       speedup=round(best["old"] / best["new"], 1), runs_s={s: [round(x["seconds"], 2) for x in v]
                                                                      for s, v in runs.items()},
                       digests=dig, differing_outputs=differ, repeat_stable=stable,
                       counts_equal=runs["old"][0]["counts"] == runs["new"][0]["counts"],
                       counts=runs["new"][0]["counts"])
            rows.append(row)
            print(f"\nskin {r['skin_triangles']} triangles, cranium {r['cranium_triangles']} triangles "
                  f"({Path(r['record']).name[:12]}):")
            print(f"  old {row['old_s']:7.2f} s  (runs {row['runs_s']['old']})")
            print(f"  new {row['new_s']:7.2f} s  (runs {row['runs_s']['new']})  speed-up x{row['speedup']}")
            for k in dig["old"]:
                same = "same" if dig["old"][k] == dig["new"].get(k) else "DIFFERENT"
                print(f"  {k:<8} old {dig['old'][k][:16]}  new {dig['new'].get(k, '')[:16]}  {same}")
            print(f"  report counts (across, crossings, moved, max move) equal: {row['counts_equal']}; "
                  f"each side's repeats identical: {stable}")
    finally:
        _git("worktree", "remove", "--force", str(wt))
    res.figures = {"old_commit": old, "inputs": rows}
    res.goal("collisions step seconds, largest demo input (new)", rows[0]["new_s"], "<=", 10.0)
    res.goal("speed-up over the old step, largest demo input", rows[0]["speedup"], ">=", 4.0)
    res.goal("outputs differing from the old step's (all inputs)",
             sum(len(r["differing_outputs"]) for r in rows), "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
