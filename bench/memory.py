"""Peak memory of ``anatomorph run`` on a ~2M-triangle input.

The input: a generated HM08 head (tasks/heads, cm) subdivided ``--levels`` times
(midpoint subdivision, every triangle into 4), written as a binary
PLY into a temporary folder (never committed). Each configuration runs in its own
process with its own fresh cache (everything computed), ``--until landmarks`` (the whole
pipeline on a 2M-triangle scan takes far more than the ~10 minutes this bench may use on
the shared 2-core machine; from ``curves`` on the cost no longer depends on the scan's
size, because the template is morphed onto the head-cut mesh). Peak RSS is the process's
``ru_maxrss`` from ``os.wait4`` (the run process; its temporary Prefect server is a
separate, smaller process); the per-step seconds come from ``OUT/<name>/report.json``.

Configurations:

- ``default``: ``ingest.max_faces`` = 2,000,000 (the default): the scan is decimated to
  2M triangles first (quadric edge collapse), with a warning;
- ``raised``: ``--set ingest.max_faces=3000000``: the subdivided scan goes through as it is;
- ``refuse``: ``--set ingest.oversize=refuse``: refused with one line (exit 2).

    nice -n 10 .venv/bin/python bench/memory.py [--configs default,raised,refuse]

Records bench/results/memory.json / .md (bench/harness.py).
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
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

CONFIGS = {
    "default": [],
    "raised": ["--set", "ingest.max_faces=3000000"],
    "500k": ["--set", "ingest.max_faces=500000"],
    "refuse": ["--set", "ingest.oversize=refuse"],
}


def make_input(path: Path, levels: int = 4) -> int:
    import numpy as np
    import trimesh

    from anatomorph.tasks.store import encode_ply
    from anatomorph.tasks.heads.core import Spec, load_head_data, make_head
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks.store import default_root

    data = load_head_data(acquire("anny", default_root() / "sources"))
    h = make_head(data, Spec(gender=0.5, age=0.5, unit="cm"))
    V, F = np.asarray(h.V, float), np.asarray(h.F, np.int64)
    for _ in range(levels):
        V, F = trimesh.remesh.subdivide(V, F)
    path.write_bytes(encode_ply(np.asarray(V, float), np.asarray(F, np.int64)))
    return len(F)


def _rss_gb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for ln in f:
                if ln.startswith("VmRSS:"):
                    return int(ln.split()[1]) / 2 ** 20
    except OSError:
        pass
    return 0.0


def run(cfg: str, scan: Path, tmp: Path, until: str | None, max_memory: float | None) -> dict:
    """One configuration in its own process and cache: exit code, wall time, peak RSS
    (``ru_maxrss``) and the peak RSS sampled (0.2 s) during each step."""
    import threading

    out, cache = tmp / f"out-{cfg}", tmp / f"cache-{cfg}"
    cmd = [sys.executable, "-m", "anatomorph.flows.cli", "run", str(scan), "--out", str(out), "--cache", str(cache),
           "--name", "big", *CONFIGS[cfg]]
    if until:
        cmd += ["--until", until]
    if max_memory:
        cmd += ["--max-memory", str(max_memory)]
    env = dict(os.environ)
    env.setdefault("ANATOMORPH_STATE", str(tmp / "state"))
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    cur = {"step": "start-up"}
    peak: dict[str, float] = {}

    def read() -> None:
        for ln in p.stderr:
            lines.append(ln)
            parts = ln.split()
            if len(parts) >= 2 and parts[1] == "running":
                cur["step"] = parts[0]

    th = threading.Thread(target=read, daemon=True)
    th.start()
    while True:
        pid, status, ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            break
        r = _rss_gb(p.pid)
        peak[cur["step"]] = max(peak.get(cur["step"], 0.0), r)
        time.sleep(0.2)
    p.returncode = os.waitstatus_to_exitcode(status)
    th.join(timeout=10)
    wall = time.perf_counter() - t0
    ru_children = ru.ru_maxrss / 2 ** 20  # this run's process (and what it waited for)
    err = "".join(lines)
    (tmp / f"{cfg}.stderr").write_text(err)
    res = {"config": cfg, "rc": p.returncode, "wall_s": round(wall, 1),
           "peak_rss_gb": round(max(max(peak.values(), default=0.0), ru_children), 2),
           "ru_maxrss_gb": round(ru_children, 2),
           "step_peak_rss_gb": {k: round(v, 2) for k, v in peak.items()},
           "steps": {}, "warning": "", "error": ""}
    for ln in err.splitlines():
        if ln.startswith("anatomorph: warning"):
            res["warning"] = ln
        if ln.startswith("anatomorph: error"):
            res["error"] = ln
        parts = ln.split()
        if len(parts) >= 3 and parts[1] == "ran":  # "  clean      ran   91.473 s"
            res["steps"][parts[0]] = float(parts[2])
    rep = out / "big" / "report.json"
    res["faces_after_ingest"] = None
    if rep.exists():
        r = json.loads(rep.read_text())
        try:
            from anatomorph.tasks.store import decode_ply

            ing = next(s for s in r["steps"] if s["step"] == "ingest")["outputs"]["mesh"].split(":")[1]
            obj = next((cache / "objects" / ing[:2]).glob(ing + "*"))
            res["faces_after_ingest"] = len(decode_ply(obj.read_bytes())[1])
        except Exception:
            pass
    return res


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="refuse,500k,default,raised")
    ap.add_argument("--until", default="landmarks")
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--max-memory", type=float, default=8.0,
                    help="--max-memory GB of every run (guards the shared machine; 0: none)")
    a = ap.parse_args(argv)
    res = Result("memory").tee()
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-membench-"))
    scan = tmp / "big.ply"
    t0 = time.perf_counter()
    n = make_input(scan, a.levels)
    print(f"input: {n:,} triangles, {scan.stat().st_size / 2 ** 20:.0f} MB ({time.perf_counter() - t0:.0f} s to make)",
          flush=True)
    rows = []
    for cfg in a.configs.split(","):
        r = run(cfg, scan, tmp, a.until or None, a.max_memory or None)
        rows.append(r)
        print(json.dumps(r), flush=True)
    order = ["start-up", "ingest", "clean", "headcut", "levelset", "orient", "curvature", "landmarks"]
    print(f"\n{'config':<8} {'exit':>4} {'faces in':>10} {'peak RSS GB':>11} {'wall s':>7}  per step: seconds / peak RSS GB")
    for r in rows:
        fa = r.get("faces_after_ingest")
        cells = [f"{s} {r['steps'].get(s, float('nan')):.1f}/{r['step_peak_rss_gb'].get(s, float('nan')):.2f}"
                 for s in order if s in r["steps"] or s in r["step_peak_rss_gb"]]
        print(f"{r['config']:<8} {r['rc']:>4} {fa if fa is not None else '-':>10} {r['peak_rss_gb']:>11.2f} "
              f"{r['wall_s']:>7.1f}  " + ", ".join(cells))
    for r in rows:
        if r["warning"] or r["error"]:
            print(f"{r['config']}: {(r['error'] or r['warning'])[:400]}")
    res.figures = {"input_triangles": n, "until": a.until, "runs": rows}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
