"""Fuzz bench: many hostile input meshes through ``anatomorph run`` (in process), and a
few through the whole pipeline (no ``--until``).

The generators are those of the test suite (tests/hardening/meshgen.py); cases are drawn
with numpy from a fixed seed (``--seed``). Every case must end with exit 0 and outputs, or
exit 2 and one ``anatomorph: error:`` line naming the file; no traceback, no step past the
time limit, no corrupted cache object (re-hashed after each case). Prints one line per
case and the counts; failures are listed, not raised, so one run shows them all.

    nice -n 10 .venv/bin/python bench/fuzz.py [--cases 200] [--full 3] [--seed 0]

Goals: 0 contract violations, 0 tracebacks, 0 hangs, 0 corrupted cache objects. Records
bench/results/fuzz.json / .md (bench/harness.py); the exit code is 1 when a goal is missed.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--full", type=int, default=3, help="cases through the whole pipeline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-size", type=int, default=4)
    ap.add_argument("--only-full", action="store_true", help="only the whole-pipeline cases")
    ap.add_argument("--template", default="coarse")
    ap.add_argument("--hm08", type=float, default=0.2,
                    help="fraction of the cases made from a generated HM08 head (needs the pinned sources)")
    a = ap.parse_args(argv)
    res = Result("fuzz").tee()
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-fuzzbench-"))
    os.environ.setdefault("ANATOMORPH_STATE", str(tmp / "state"))
    os.environ["ANATOMORPH_TEMPLATE"] = a.template
    import numpy as np

    from tests.hardening import meshgen

    rng = np.random.default_rng(a.seed)
    cache = tmp / "cache"
    tally: Counter = Counter()
    failures = []
    reasons: Counter = Counter()
    t_all = time.perf_counter()
    plan = []
    for _ in range(a.cases):
        c = meshgen.random_case(rng, a.max_size)
        if a.hm08 and rng.random() < a.hm08:  # a real head (success path), hostile variants
            c["shape"] = str(rng.choice(["hm08", "hm08_partial"]))
            c["defects"] = [d for d in c["defects"] if d != "nan"]
        plan.append((c, "landmarks"))
    # whole pipeline: real heads with defects (they get past the landmarks), one non-head
    full = [{"shape": "hm08", "size": 3, "defects": ["duplicate", "degenerate"], "scale": 1e3,
             "offset": (5.0, -3.0, 100.0), "fmt": "ply", "truncate": None, "seed": 11},
            {"shape": "hm08_partial", "size": 3, "defects": ["holes"], "scale": 1.0, "offset": (0, 0, 0),
             "fmt": "obj", "truncate": None, "seed": 12},
            {"shape": "hm08", "size": 3, "defects": ["inside_out", "many_components"], "scale": 1e-2,
             "offset": (0, 0, 0), "fmt": "stl", "truncate": None, "seed": 13},
            {"shape": "blob", "size": 3, "defects": ["duplicate", "nonmanifold"], "scale": 1e-6,
             "offset": (0, 0, 0), "fmt": "stl", "truncate": None, "seed": 14}]
    plan = [] if a.only_full else plan
    plan += [(c, None) for c in full[: a.full]]
    if a.full:  # the whole pipeline needs the template: build (or reuse) it in this cache
        rc, so, se = meshgen.run_cli(["template", "build", "--cache", str(cache), "--template", a.template])
        if rc != 0:
            print(se[-2000:])
            res.goal("template build for the whole-pipeline cases (exit code)", rc, "<=", 0)
            return res.publish()
    for i, (case, until) in enumerate(plan):
        data, ext = meshgen.make_case(case)
        d = tmp / f"c{i:04d}"
        d.mkdir()
        scan = d / f"{meshgen.case_name(i, case)}.{ext}"
        scan.write_bytes(data)
        t0 = time.perf_counter()
        try:
            r = meshgen.check_case(scan, d / "out", cache, until=until,
                                   extra=meshgen.FUZZ_SET if until else (),
                                   timeout=meshgen.FUZZ_TIMEOUT if until else 1800)
        except AssertionError as e:
            tally["violations"] += 1
            tally["tracebacks"] += "Traceback" in str(e) or "internal error" in str(e)
            failures.append((case, str(e)[-1500:]))
            print(f"{i:4d} {'full' if until is None else 'lm':4s} VIOLATION {case}", flush=True)
            continue
        dt = time.perf_counter() - t0
        tally["cases"] += 1
        tally["full" if until is None else "landmarks"] += 1
        tally["ok" if r["rc"] == 0 else "error"] += 1
        tally["hangs"] += r["hang"]
        if r["error"]:
            reasons[r["error"].split(": ", 3)[-1][:60]] += 1
        print(f"{i:4d} {'full' if until is None else 'lm':4s} rc={r['rc']} {dt:6.1f} s {case['shape']:<13} "
              f"{','.join(case['defects']) or '-':<30} {case['fmt']:<9} scale {case['scale']:g} "
              f"{'trunc' if case['truncate'] is not None else ''} {r['error'][-90:]}", flush=True)
    n, bad = __import__("anatomorph.tasks.store", fromlist=["Store"]).Store(cache).verify_objects()
    total = time.perf_counter() - t_all
    print(f"\n{tally['cases'] + tally['violations']} fuzz cases ({tally['landmarks']} --until landmarks, "
          f"{tally['full']} whole pipeline): {tally['ok']} ran, {tally['error']} one-line errors, "
          f"{tally['violations']} contract violations, {tally['tracebacks']} tracebacks, {tally['hangs']} hangs, "
          f"{len(bad)} corrupted objects of {n}; {total:.0f} s")
    print("most common errors:")
    for k, v in reasons.most_common(12):
        print(f"  {v:4d}  {k}")
    for case, msg in failures:
        print(f"\nVIOLATION {case}\n{msg}")
    res.figures = {"seed": a.seed, "seconds": round(total, 1), "objects": n, "corrupted": len(bad),
                   "tally": dict(tally), "errors": dict(reasons.most_common(12))}
    res.goal("contract violations", tally["violations"], "<=", 0)
    res.goal("tracebacks", tally["tracebacks"], "<=", 0)
    res.goal("hangs", tally["hangs"], "<=", 0)
    res.goal("corrupted cache objects", len(bad), "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
