"""Cold template build: ``anatomorph template build`` into an empty cache.

Usage::

    nice -n 5 .venv/bin/python bench/template_build.py [--template default|coarse] [--keep DIR]

Runs the CLI in a fresh process with ``$ANATOMORPH_CACHE`` and ``$ANATOMORPH_STATE`` set to
empty temporary folders (removed afterwards unless ``--keep``), so every step runs. The
two source wheels (anny, myo-sim) come from pip's download cache when it has them, else
from the package registry. Prints each step's seconds (from the CLI's own lines), the
wall time, and the machine's load before and after. Goal: <= 20 minutes on 2 cores.

Last figures (2026-12-13 16:39-16:42 UTC, 2 cores, default template, box otherwise idle,
load 0.0 -> 1.4): ``nice -n 5 .venv/bin/python bench/template_build.py``::

    sources (anny)               1.7 s
    sources (myo-sim)            0.9 s
    template_skin                3.9 s
    template_bones              32.8 s
    template_muscles            87.4 s
    template_tets               33.8 s
    template_embed               4.0 s
    template_grid_system         3.8 s
    template_curves              0.4 s
    template_surface_system      5.2 s
    CLI total                  191.4 s   (wall with start-up 196.8 s)

The same build by hand (``ANATOMORPH_CACHE=<empty> anatomorph template build``, 15:04 UTC)
with a fresh-clone ``.ci/run`` alongside (load 0.7 -> 3.0): 296.4 s.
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
