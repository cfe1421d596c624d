"""The blendshape rig of a built model (``anatomorph simulate OUT/<name> --rig``): seconds
per target and in all, CPU seconds, solves that ran or were reused, the .glb's size and
target count. Goal: the whole rig of a default-template model in at most 5 minutes.

Usage::

    nice -n 5 .venv/bin/python bench/rig.py OUT/<name> [--cache DIR] [--jobs 2] \
        [--targets smile,frontalis_left,...] [--out bench/results]

Run it on a model whose solves are not in the cache (a copy of the cache taken before
the first rig), else it measures cache hits. The CPU column is this process's and its
workers' user+sys: on a shared machine wall-clock says little, the CPU seconds divided by
the cores used are what an idle machine of that many cores would take.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _cpu() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--targets", default=None, help="comma-separated target names (default: all)")
    ap.add_argument("--out", default=None, help="results folder (default bench/results)")
    a = ap.parse_args(argv)

    import anatomorph
    from harness import Result

    targets = a.targets.split(",") if a.targets else None
    c0, t0 = _cpu(), time.perf_counter()
    res = anatomorph.rig(a.folder, targets=targets, jobs=a.jobs, cache=a.cache)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    r = res.report
    rows = {t["name"]: t for t in r["targets"]}
    text = [f"{'target':<46} {'status':<28} {'wall s':>7} {'newton':>6} {'max mm':>7}"]
    for name, s in r["solves"].items():
        t = rows[name]
        text.append(f"{name:<46} {s['status']:<28} {s['seconds']:7.1f} "
                    f"{t['newton_iterations'] or 0:6d} "
                    f"{t['skin_max_displacement_mm'] or 0.0:7.2f}")
    ran = [n for n, s in r["solves"].items() if s["status"] == "ran"]
    text += ["", f"{r['n_targets']} targets, {r['n_solves']} solves ({len(ran)} ran), jobs {a.jobs}",
             f"whole rig: {wall:.1f} s wall, {cpu:.1f} s CPU (this process and its workers)",
             f"rig.glb: {r['glb_bytes'] / 1e6:.2f} MB, {r['n_vertices']} vertices, {r['n_faces']} faces"]
    print("\n".join(text))
    fig = {"wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "jobs": a.jobs, "n_targets": r["n_targets"],
           "n_solves": r["n_solves"], "n_ran": len(ran), "glb_bytes": r["glb_bytes"],
           "per_target": {n: {"status": s["status"], "wall_s": s["seconds"]}
                          for n, s in r["solves"].items()}}
    out = Result("rig", figures=fig, text=text)
    if targets is None:  # the goal is for the whole rig, not a subset
        out.goal("whole rig, wall seconds", wall, "<=", 300)
    return out.publish(a.out)


if __name__ == "__main__":
    sys.exit(main())
