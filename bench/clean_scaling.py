"""Time ingest-free clean + level set against mesh size (icospheres 5..7 subdivisions,
~20k..330k faces) and, when present, on the development heads in ../shared/data.

    .venv/bin/python bench/clean_scaling.py

Records bench/results/clean_scaling.json / .md (bench/harness.py).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.levelset import shrinkwrap_levelset  # noqa: E402
from anatomorph.tasks.target.clean.core import clean_mesh  # noqa: E402
from anatomorph.tasks.target.ingest.core import parse_mesh  # noqa: E402


def _time(fn, *a, **k):
    t = time.perf_counter()
    r = fn(*a, **k)
    return r, time.perf_counter() - t


def main(argv=None) -> int:
    import argparse

    from harness import Result

    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)
    res = Result("clean_scaling").tee()
    res.figures["meshes"] = {}
    print(f"{'mesh':<28}{'faces':>10}{'clean s':>10}{'levelset s':>12}")
    rows = []
    for sub in (5, 6, 7):
        m = trimesh.creation.icosphere(subdivisions=sub)
        rows.append((f"icosphere({sub})", np.asarray(m.vertices), np.asarray(m.faces)))
    from _common import SHARED_DATA as data

    for p in sorted(data.glob("*/target.ply")) if data.exists() else []:
        V, F = parse_mesh(p.read_bytes(), "ply")
        rows.append((p.parent.name, V, F))
    for name, V, F in rows:
        r, tc = _time(clean_mesh, V, F)
        _, tl = _time(shrinkwrap_levelset, r.V, r.F, resolution=96)
        print(f"{name:<28}{len(F):>10}{tc:>10.2f}{tl:>12.2f}")
        res.figures["meshes"][name] = {"faces": len(F), "clean_s": round(tc, 3), "levelset_s": round(tl, 3)}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
