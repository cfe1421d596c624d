"""Batch throughput: targets per hour for ``anatomorph batch --jobs 1`` vs ``--jobs 2``.

The same N small HM08 heads (8.8k triangles; gender/age, cm/mm and pose variations) are
run as a real ``anatomorph batch`` subprocess, each job count with a fresh cache and output
folder, no ``PREFECT_API_URL`` (so the figure includes the batch's one temporary Prefect
server and the worker processes' start-up). Then a warm re-run of the last one.

    .venv/bin/python bench/batch.py [--heads N] [--jobs 1 2] [--dask]

The wall seconds are dominated by the machine's load; ratios measured in the same run are
comparable. Each job count's fresh cache also builds the template once (build-model
contains the template steps): to measure target throughput alone, pre-build the template
into each cache. Records bench/results/batch.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def _rot(axis: str, deg: float):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {"x": [[1, 0, 0], [0, c, -s], [0, s, c]],
            "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
            "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis]


SPECS = [
    dict(gender=0.3, age=0.4, unit="cm", rotation=_rot("y", 30), offset=[3.0, -40.0, 12.0]),
    dict(gender=0.8, age=0.5, unit="mm", rotation=_rot("y", -20)),
    dict(gender=0.5, age=0.7, unit="cm", rotation=_rot("x", 10)),
    dict(gender=0.1, age=0.3, unit="mm", rotation=_rot("z", 15), offset=[10.0, 5.0, -3.0]),
    dict(gender=0.6, age=0.6, unit="cm"),
    dict(gender=0.4, age=0.5, unit="mm", rotation=_rot("y", 10)),
]


def make_heads(folder: Path, n: int) -> None:
    from anatomorph.tasks.store import default_root, encode_ply
    from anatomorph.tasks.heads.core import Spec, load_head_data, make_head
    from anatomorph.tasks.sources.core import acquire

    data = load_head_data(acquire("anny", default_root() / "sources"))
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        h = make_head(data, Spec(**SPECS[i % len(SPECS)], seed=i))
        (folder / f"head_{i:02d}.ply").write_bytes(encode_ply(h.V, h.F))


def run_batch(scans: Path, work: Path, jobs: int, dask: str | None = None) -> tuple[float, dict]:
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["ANATOMORPH_STATE"] = str(work / "state")
    cmd = [sys.executable, "-m", "anatomorph.flows.cli", "batch", str(scans), "--out", str(work / "out"),
           "--cache", str(work / "cache"), "--jobs", str(jobs)] + (["--dask", dask] if dask else [])
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"batch --jobs {jobs} exited {r.returncode}:\n{r.stderr}")
    return dt, json.loads((work / "out" / "summary.json").read_text())


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dask", action="store_true", help="also --dask local with the last --jobs workers")
    a = ap.parse_args(argv)
    res = Result("batch").tee()
    res.figures = {"heads": a.heads, "runs": []}
    with tempfile.TemporaryDirectory(prefix="anatomorph-bench-batch-") as tmp:
        tmp = Path(tmp)
        make_heads(tmp / "scans", a.heads)
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = float("nan")
        print(f"{a.heads} HM08 heads (8.8k triangles), {os.cpu_count()} CPUs, load average {load:.1f} at start")
        print(f"{'jobs':>4}  {'wall s':>7}  {'targets/h':>9}  {'mean s/target (in worker)':>26}")
        rows = {}
        for j in a.jobs:
            dt, s = run_batch(tmp / "scans", tmp / f"j{j}", j)
            per = sum(t["seconds"] for t in s["targets"]) / len(s["targets"])
            rows[j] = dt
            res.figures["runs"].append({"jobs": j, "wall_s": round(dt, 1), "targets_per_h": a.heads / dt * 3600,
                                        "mean_s_per_target_in_worker": per})
            print(f"{j:>4}  {dt:7.1f}  {a.heads / dt * 3600:9.0f}  {per:26.1f}", flush=True)
        if a.dask:
            j = a.jobs[-1]
            dt, s = run_batch(tmp / "scans", tmp / f"dask{j}", j, dask="local")
            per = sum(t["seconds"] for t in s["targets"]) / len(s["targets"])
            res.figures["runs"].append({"jobs": j, "dask": "local", "wall_s": round(dt, 1),
                                        "targets_per_h": a.heads / dt * 3600, "mean_s_per_target_in_worker": per})
            print(f"{'dask':>4}  {dt:7.1f}  {a.heads / dt * 3600:9.0f}  {per:26.1f}   (--dask local, {j} workers)",
                  flush=True)
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = float("nan")
        print(f"load average {load:.1f} after the cold runs")
        j = a.jobs[-1]
        dt, s = run_batch(tmp / "scans", tmp / f"j{j}", j)
        ran = {t["name"]: [(st["step"], st["why"]) for st in json.loads(
            (tmp / f"j{j}" / "out" / t["name"] / "report.json").read_text())["steps"] if st["status"] == "ran"]
            for t in s["targets"]}
        ran = {k: v for k, v in ran.items() if v}
        res.figures["warm_rerun"] = {"jobs": j, "wall_s": round(dt, 1), "ran_again": ran}
        print(f"warm re-run (--jobs {j}): {dt:.1f} s, "
              + (f"steps that ran again: {ran}" if ran else "every step reused"))
        if len(rows) > 1:
            j0, j1 = a.jobs[0], a.jobs[-1]
            print(f"speed-up --jobs {j1} vs --jobs {j0}: {rows[j0] / rows[j1]:.2f}x")
            res.figures["speed_up"] = rows[j0] / rows[j1]
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
