"""Cold template build: ``anatomorph template build`` into an empty cache.

Usage::

    nice -n 5 .venv/bin/python bench/template_build.py [--template default|coarse] [--keep DIR]

Runs the CLI in a fresh process with ``$ANATOMORPH_CACHE`` and ``$ANATOMORPH_STATE`` set to
empty temporary folders (removed afterwards unless ``--keep``), so every step runs. The
two source wheels (anny, myo-sim) come from pip's download cache when it has them, else
from the package registry. Prints each step's seconds (from the CLI's own lines), the
wall time, and the machine's load before and after. Goal: <= 20 minutes on 2 cores (the
wall time, start-up included). Records bench/results/template_build.json / .md
(bench/harness.py); the exit code is 1 when the goal is missed.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
LINE = re.compile(r"^\s+(\S+)\s+ran\s+([0-9.]+) s")


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="default", choices=("default", "coarse"))
    ap.add_argument("--keep", type=Path, help="build into this (empty) folder and keep it")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-cold-"))
    cache = a.keep or tmp / "cache"
    if cache.exists() and any(cache.iterdir()):
        sys.exit(f"bench: {cache} is not empty; a cold build needs an empty cache")
    env = {**os.environ, "ANATOMORPH_CACHE": str(cache), "ANATOMORPH_STATE": str(tmp / "state"),
           "ANATOMORPH_TEMPLATE": a.template}
    exe = Path(sys.executable).with_name("anatomorph")
    res = Result("template_build").tee()
    res.figures = {"template": a.template, "steps_s": {}}
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run([str(exe), "template", "build"], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()[0]
    try:
        if p.returncode != 0:
            sys.stderr.write(p.stdout[-4000:] + p.stderr[-4000:])
            sys.exit(f"bench: template build failed (exit {p.returncode})")
        for line in (p.stdout + p.stderr).splitlines():
            m = LINE.match(line)
            if m:
                print(f"{m.group(1):<26} {float(m.group(2)):7.1f} s")
                st = res.figures["steps_s"]
                st[m.group(1)] = st.get(m.group(1), 0.0) + float(m.group(2))
            elif "template ready in" in line:
                print(line.strip())
        print(f"wall with start-up {wall:.1f} s; load {load0:.1f} -> {load1:.1f}; "
              f"template {a.template}; {os.cpu_count()} cores")
    finally:
        if a.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    res.figures["wall_s"] = round(wall, 1)
    res.goal("cold template build, wall minutes", wall / 60.0, "<=", 20)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
