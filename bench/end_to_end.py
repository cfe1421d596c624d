"""A model from a scan, end to end, as a user runs it: seconds per step, in all, and the
orchestration's share, per target, with the template warm and the target's cache cold.

    nice -n 10 .venv/bin/python bench/end_to_end.py [SCAN ...] [--template default|coarse]
        [--template-cache DIR] [--orchestrate auto|always] [--out DIR] [--set STEP.PARAM=V ...]
        [--keep-caches DIR]

Default scans: three real heads, the statue and the creature of ``shared/data`` (skipped
when absent). The template is built once into ``--template-cache`` (``anatomorph template
build``; reused when it is there). For each scan the cache is a fresh hard-linked copy of
that template cache (the store writes by rename, so the copy never changes the original),
so every per-target step runs and no template step does. Each run is ``anatomorph run SCAN``
as a fresh process; its ``report.json`` gives the seconds of every step.

Columns: wall seconds of the process (``wall``), the sum of the steps' own seconds
(``steps``), the rest (``orchestration``: interpreter and import start, the flow's
bookkeeping, a temporary Prefect server when one is started, the writing of the output
folder) as seconds and as a share of the wall time; the slowest steps; peak memory of the
run (the child's max RSS).

Goals (issue: a model in 90 seconds): <= 90 s a model, remesh <= 30 s, orchestration
<= 10 % of a model's time. Records bench/results/end_to_end.json / .md (bench/harness.py);
the exit code is 1 when a goal is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

DEFAULT_SCANS = ("ict_dev_0", "ict_dev_1", "ict_dev_2", "statue_igea", "creature_beast")


#: a fresh intermediate process per run, so its children's peak RSS is this run's alone
_WRAP = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
         "print('PEAK_KB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
         "sys.exit(r.returncode)")


def _cli(args: list[str], env: dict) -> tuple[subprocess.CompletedProcess, float, float]:
    """(result, wall seconds, peak RSS in MB) of ``anatomorph ARGS`` as a fresh process."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _WRAP, sys.executable, "-m", "anatomorph.flows.cli", *args],
                       env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak = float("nan")
    for line in r.stderr.splitlines()[::-1]:
        if line.startswith("PEAK_KB "):
            peak = float(line.split()[1]) / 1e3
            break
    return r, wall, peak


def _link_tree(src: Path, dst: Path) -> None:
    """``dst`` holds hard links of every file of ``src`` (symlinks copied as links)."""
    for dirpath, _, files in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            a, b = Path(dirpath) / f, dst / rel / f
            if a.is_symlink():
                b.symlink_to(os.readlink(a))
            else:
                try:
                    os.link(a, b)
                except OSError:
                    shutil.copy2(a, b)


def main(argv=None) -> int:
    from harness import Result
    from _common import SHARED_DATA

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scans", nargs="*", help="mesh files (default: the development set's five)")
    ap.add_argument("--template", default="default")
    ap.add_argument("--template-cache", default=None,
                    help="a cache holding the built template (default: a temporary one, built here)")
    ap.add_argument("--orchestrate", default="auto", choices=("auto", "always"))
    ap.add_argument("--out", default=None, help="keep the output folders here")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--keep-caches", default=None, metavar="DIR",
                    help="move each target's cache to DIR/<name> (for later simulate or bench runs on "
                         "the --out folders) instead of deleting it")
    a = ap.parse_args(argv)
    res = Result("end_to_end").tee()

    scans = [Path(s) for s in a.scans]
    if not scans:
        scans = [SHARED_DATA / n / "target.ply" for n in DEFAULT_SCANS
                 if (SHARED_DATA / n / "target.ply").exists()]
    if not scans:
        print("no scans given and no shared/data: nothing to measure")
        return 0
    work = Path(tempfile.mkdtemp(prefix="anatomorph-e2e-"))
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               ANATOMORPH_STATE=str(work / "state"))
    tpl = Path(a.template_cache) if a.template_cache else work / "template"
    src_cache = ROOT / "cache" / "sources"
    if not (tpl / "sources").exists() and src_cache.exists():
        tpl.mkdir(parents=True, exist_ok=True)
        (tpl / "sources").symlink_to(src_cache, target_is_directory=True)
    r, wall, _ = _cli(["template", "build", "--template", a.template, "--cache", str(tpl)], env)
    if r.returncode != 0:
        print(r.stdout[-2000:], r.stderr[-2000:])
        raise SystemExit(f"template build failed (exit {r.returncode})")
    print(f"template ({a.template}) ready in {wall:.1f} s (cache {tpl})")

    out = Path(a.out) if a.out else work / "out"
    rows = []
    for scan in scans:
        name = scan.parent.name if scan.name == "target.ply" else scan.stem
        cache = work / f"cache_{name}"
        _link_tree(tpl, cache)
        args = ["run", str(scan), "--template", a.template, "--cache", str(cache), "--out", str(out),
                "--name", name, "--orchestrate", a.orchestrate]
        for s in a.sets:
            args += ["--set", s]
        r, wall, peak = _cli(args, env)
        row = {"name": name, "exit": r.returncode, "wall_s": round(wall, 2), "peak_mb": peak}
        rep_path = out / name / "report.json"
        if r.returncode != 0 or not rep_path.exists():
            tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or [""]
            print(f"{name}: exit {r.returncode}: {tail[0]}")
            rows.append(row)
            shutil.rmtree(cache, ignore_errors=True)
            continue
        rep = json.loads(rep_path.read_text())
        per = {}
        for s in rep.get("steps", []):
            if s.get("status") == "ran":
                per[s["step"]] = per.get(s["step"], 0.0) + float(s.get("seconds") or 0.0)
        template_ran = sorted(k for k in per if k.startswith("template_"))
        steps_s = sum(per.values())
        row.update(steps_s=round(steps_s, 2), orchestration_s=round(wall - steps_s, 2),
                   orchestration_frac=round((wall - steps_s) / wall, 4), per_step=per,
                   prefect=bool(rep.get("orchestrated_by_prefect")), template_steps_ran=template_ran)
        rows.append(row)
        top = sorted(per.items(), key=lambda kv: -kv[1])[:5]
        print(f"{name}: wall {wall:.1f} s, steps {steps_s:.1f} s, orchestration {wall - steps_s:.1f} s "
              f"({100 * (wall - steps_s) / wall:.1f} %), peak {peak:.0f} MB, Prefect {row['prefect']}; "
              + ", ".join(f"{k} {v:.1f}" for k, v in top)
              + (f"; template steps ran: {template_ran}" if template_ran else ""))
        if a.keep_caches:
            keep = Path(a.keep_caches) / name
            shutil.rmtree(keep, ignore_errors=True)
            keep.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(cache), str(keep))
        else:
            shutil.rmtree(cache, ignore_errors=True)

    ok = [r for r in rows if r["exit"] == 0 and "per_step" in r]
    names = sorted({k for r in ok for k in r["per_step"]}, key=lambda k: -max(r["per_step"].get(k, 0) for r in ok))
    if ok:
        print("\nseconds per step (steps that ran), per model")
        print(f"{'step':22s}" + "".join(f"{r['name'][:14]:>15s}" for r in ok))
        for k in names:
            print(f"{k:22s}" + "".join(f"{r['per_step'].get(k, 0.0):15.1f}" for r in ok))
        for lab, key in (("steps, sum", "steps_s"), ("orchestration", "orchestration_s"), ("wall", "wall_s")):
            print(f"{lab:22s}" + "".join(f"{r[key]:15.1f}" for r in ok))
    res.figures["models"] = rows
    if ok:
        res.goal("slowest model, wall (s)", max(r["wall_s"] for r in ok), "<=", 90.0)
        res.goal("slowest remesh (s)", max(r["per_step"].get("remesh", 0.0) for r in ok), "<=", 30.0)
        res.goal("largest orchestration share of a model's time", max(r["orchestration_frac"] for r in ok),
                 "<=", 0.10)
    res.goal("models that failed", len(rows) - len(ok), "<=", 0)
    shutil.rmtree(work / "state", ignore_errors=True)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
