"""Same inputs, same bytes? The whole pipeline twice, each into an empty cache.

Runs ``anatomorph demo`` (or ``run SCAN``) twice in separate processes, each with its own
empty cache (the pinned sources linked in, so nothing is downloaded twice), and compares
the digest of every output of every step (report.json lists them). A step whose outputs
differ between the two runs is not deterministic, and every step after it re-runs whenever
it re-runs, on another machine sharing the cache or after a cache clean.

For each output that differs, the first difference is printed: the first differing key
path of a JSON object, the first differing array (shape or first differing element) of an
NPZ, the vertex / face counts or first differing vertex of a PLY, else the sizes and first
differing byte.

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


def _object(cache: Path, short: str) -> Path | None:
    """The stored object of a report's output ``kind:digest12`` in the cache ``cache``."""
    digest = short.split(":", 1)[-1]
    hits = sorted((cache / "objects" / digest[:2]).glob(digest + "*"))
    return hits[0] if hits else None


def _json_diffs(x, y, path=""):
    """Every differing leaf (or shape) of two JSON values, as ``path: a vs b`` lines."""
    if type(x) is not type(y):
        yield f"{path or '/'}: {x!r:.60} vs {y!r:.60}"
    elif isinstance(x, dict):
        for k in sorted(set(x) | set(y)):
            if k not in x or k not in y:
                yield f"{path}/{k}: only in run {'a' if k in x else 'b'}"
            else:
                yield from _json_diffs(x[k], y[k], f"{path}/{k}")
    elif isinstance(x, list):
        if len(x) != len(y):
            yield f"{path or '/'}: length {len(x)} vs {len(y)}"
        else:
            for i, (u, v) in enumerate(zip(x, y)):
                yield from _json_diffs(u, v, f"{path}/{i}")
    elif x != y:
        yield f"{path or '/'}: {x!r:.60} vs {y!r:.60}"


def _first_json(x, y, show: int = 3) -> str | None:
    """The number of differing leaves and the first ``show`` of them."""
    d = list(_json_diffs(x, y))
    if not d:
        return None
    return f"{len(d)} differing: " + "; ".join(d[:show]) + ("; ..." if len(d) > show else "")


def _first_arrays(x: dict, y: dict) -> str | None:
    import numpy as np

    for k in sorted(set(x) | set(y)):
        if k not in x or k not in y:
            return f"{k}: only in run {'a' if k in x else 'b'}"
        u, v = np.asarray(x[k]), np.asarray(y[k])
        if u.shape != v.shape or u.dtype != v.dtype:
            return f"{k}: {u.dtype}{list(u.shape)} vs {v.dtype}{list(v.shape)}"
        ne = np.flatnonzero(~((u == v) | ((u != u) & (v != v))).ravel()) if u.size else []
        if len(ne):
            i = int(ne[0])
            return (f"{k}: {len(ne)} of {u.size} elements differ, the first at flat index {i}: "
                    f"{u.ravel()[i]!r} vs {v.ravel()[i]!r}")
    return None


def first_difference(pa: Path | None, pb: Path | None) -> str:
    """One line: where the stored objects ``pa`` and ``pb`` first differ."""
    if pa is None or pb is None:
        return "object not in the cache"
    ba, bb = pa.read_bytes(), pb.read_bytes()
    try:
        if pa.suffix == ".json":
            d = _first_json(json.loads(ba), json.loads(bb))
            if d:
                return d
        elif pa.suffix == ".npz":
            import io

            import numpy as np

            with np.load(io.BytesIO(ba)) as x, np.load(io.BytesIO(bb)) as y:
                d = _first_arrays(dict(x), dict(y))
            if d:
                return d
        elif pa.suffix == ".ply":
            from anatomorph.tasks.store import decode_ply

            (Va, Fa, fa), (Vb, Fb, fb) = decode_ply(ba), decode_ply(bb)
            d = _first_arrays({"V": Va, "F": Fa, **fa}, {"V": Vb, "F": Fb, **fb})
            if d:
                return d
        elif pa.suffix == ".vtu":
            import meshio

            ma, mb = meshio.read(pa), meshio.read(pb)
            x = {"points": ma.points, **{f"cells/{c.type}": c.data for c in ma.cells},
                 **{f"point/{k}": v for k, v in ma.point_data.items()}}
            y = {"points": mb.points, **{f"cells/{c.type}": c.data for c in mb.cells},
                 **{f"point/{k}": v for k, v in mb.point_data.items()}}
            d = _first_arrays(x, y)
            if d:
                return d
    except Exception as e:  # a description only: fall back to the bytes
        return f"(not parsed: {type(e).__name__}) {len(ba)} vs {len(bb)} bytes"
    n = min(len(ba), len(bb))
    i = next((k for k in range(n) if ba[k] != bb[k]), n)
    return f"{len(ba)} vs {len(bb)} bytes, the first differing byte at {i}"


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
        differ, firsts = [], []
        for step in A:
            oa, ob = A[step], B.get(step, {})
            same = oa == ob
            if not same:
                differ.append(step)
            bad = [k for k in oa if oa.get(k) != ob.get(k)]
            lines.append(f"{step:<24} {len(oa):7d}  {'yes' if same else 'NO: ' + ', '.join(bad)}")
            for k in bad:
                firsts.append(f"{step}.{k}: " + first_difference(
                    _object(work / "cache_a", oa[k]), _object(work / "cache_b", ob.get(k, ""))))
    if firsts:
        lines += ["", "first difference of each differing output (run a vs run b):"] + firsts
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
