"""Same inputs, same bytes? The whole pipeline twice, each into an empty cache.

Runs ``anatomorph demo`` (or ``run SCAN``) twice in separate processes, each with its own
empty cache (the pinned sources linked in, so nothing is downloaded twice), and compares
the digest of every output of every step (report.json lists them). A step whose outputs
differ between the two runs is not deterministic, and every step after it re-runs whenever
it re-runs, on another machine sharing the cache or after a cache clean.

Goal: no step differs (``steps differing`` = 0).

Run: ``nice -n 10 .venv/bin/python bench/determinism.py [--template coarse] [--scan FILE]
[--until STAGE]``. Records bench/results/determinism.json / .md (bench/harness.py).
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


def one_run(work: Path, tag: str, a) -> tuple[dict, float]:
    """(step -> {output: digest}, seconds) of one run into an empty cache."""
    cache = work / f"cache_{tag}"
    cache.mkdir()
    from _common import sources_dir

    sources = sources_dir()
    if sources.is_dir():
        (cache / "sources").symlink_to(sources, target_is_directory=True)
    out = work / f"out_{tag}"
    cmd = [sys.executable, "-m", "anatomorph.flows.cli"]
    cmd += ["run", a.scan] if a.scan else ["demo"]
    cmd += ["--out", str(out), "--cache", str(cache), "--template", a.template]
    if a.until:
        cmd += ["--until", a.until]
    env = {**os.environ, "ANATOMORPH_STATE": str(work / f"state_{tag}")}
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=work)
    sec = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"run {tag} failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
    name = Path(a.scan).stem if a.scan else "demo"
    rep = json.loads((out / name / "report.json").read_text())
    return {s["step"]: s["outputs"] for s in rep["steps"]}, sec


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="coarse")
    ap.add_argument("--scan", default=None, help="a head mesh (default: the built-in demo head)")
    ap.add_argument("--until", default=None)
    a = ap.parse_args(argv)
    res = Result("determinism")
    with tempfile.TemporaryDirectory(prefix="anatomorph-determinism-") as d:
        work = Path(d)
        A, ta = one_run(work, "a", a)
        B, tb = one_run(work, "b", a)
    lines = [f"two runs ({a.scan or 'demo'}, template {a.template}, until {a.until or 'the end'}): "
             f"{ta:.0f} s and {tb:.0f} s", "", f"{'step':<24} outputs  same"]
    differ = []
    for step in A:
        oa, ob = A[step], B.get(step, {})
        same = oa == ob
        if not same:
            differ.append(step)
        bad = [k for k in oa if oa.get(k) != ob.get(k)]
        lines.append(f"{step:<24} {len(oa):7d}  {'yes' if same else 'NO: ' + ', '.join(bad)}")
    first = differ[0] if differ else None
    lines += ["", f"steps differing: {len(differ)} of {len(A)}"
              + (f"; the first in DAG order: {first} (the steps after it then see other inputs)" if first else "")]
    print("\n".join(lines))
    res.text = lines
    res.figures = {"steps": len(A), "differing": differ, "seconds": [round(ta, 1), round(tb, 1)],
                   "template": a.template, "scan": a.scan, "until": a.until}
    res.goal("steps differing", len(differ), "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
