"""Cold template build (issue 3): ``anatomorph template build`` into an empty cache.

Usage::

    nice -n 5 .venv/bin/python bench/template_build.py [--template default|coarse] [--keep DIR]

Runs the CLI in a fresh process with ``$ANATOMORPH_CACHE`` and ``$ANATOMORPH_STATE`` set to
empty temporary folders (removed afterwards unless ``--keep``), so every step runs. The
two source wheels (anny, myo-sim) come from pip's download cache when it has them, else
from the package registry. Prints each step's seconds (from the CLI's own lines), the
wall time, and the machine's load before and after. Goal: <= 20 minutes on 2 cores.

Last figures (2026-12-13 15:04-15:09 UTC, 2 cores, default template, load 0.7 -> 3.0:
a fresh-clone ``.ci/run`` ran alongside)::

    sources (anny)               1.7 s
    sources (myo-sim)            1.0 s
    template_skin                4.7 s
    template_bones              50.0 s
    template_muscles           147.0 s
    template_tets               65.0 s
    template_embed               4.1 s
    template_grid_system         3.8 s
    template_curves              0.4 s
    template_surface_system      6.2 s
    CLI total                  296.4 s   (wall with start-up 300.8 s)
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
LINE = re.compile(r"^\s+(\S+)\s+ran\s+([0-9.]+) s")


def main(argv=None) -> int:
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
            elif "template ready in" in line:
                print(line.strip())
        print(f"wall with start-up {wall:.1f} s; load {load0:.1f} -> {load1:.1f}; "
              f"template {a.template}; {os.cpu_count()} cores")
    finally:
        if a.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
