"""Cost growth with the target's triangle count: one HM08 head at ~10k, ~100k and ~1M
triangles through the per-target pipeline; seconds per step, peak memory, and the fitted
growth exponent per step (slope of log seconds over log triangles).

    nice -n 10 .venv/bin/python bench/scaling.py [--sizes 1e4 1e5 1e6] [--seed 3000]

The head: ``random_spec(seed, pose="random")`` of tasks/heads (8.8k triangles), midpoint-
subdivided twice (141k) / four times (2.25M) and decimated (pymeshlab quadric edge
collapse) to the requested count; meshes live in a temp folder only. Each size runs in
its own process (so ``peak MB`` = that process's VmHWM) on a fresh store that holds only
the template (bench/_common.py ``template_store``: the shared store's template records
hard-linked in), so every per-target step is computed: ingest -> clean -> headcut ->
levelset -> orient -> curvature -> landmarks -> curves -> surface_morph (the step
functions of flows/build_model.py, direct mode; seconds as ``report.json`` shows them).

The steps after surface_morph (volume_morph, collisions, remesh, export_model) take the
morphed *template* skin (17k vertices, template order) and the template's tets: their
input does not grow with the scan's resolution, so they are constant in this table (see
bench/end_to_end.py for their seconds). They are
not re-run here (``--until surface_morph``).

Records bench/results/scaling.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import TARGET_STEPS, load, peak_mb, step_seconds, target_chain, template_store  # noqa: E402
from anatomorph.tasks.store import Store, encode_ply  # noqa: E402


def make_sized(seed: int, n_tri: float, path: Path) -> int:
    import pymeshlab
    import trimesh
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire

    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    h = make_head(data, random_spec(seed, pose="random", modifiers=data.modifiers))
    V, F = h.V, h.F
    while len(F) < n_tri:
        V, F = trimesh.remesh.subdivide(V, F)
    if len(F) > 1.15 * n_tri:
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=np.asarray(F, np.int32)))
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(n_tri), preservenormal=True,
                                                    preservetopology=True)
        m = ms.current_mesh()
        V, F = m.vertex_matrix(), m.face_matrix()
    path.write_bytes(encode_ply(np.asarray(V, np.float64), np.asarray(F, np.int64)))
    return int(len(F))


def one(scan: str, cache: str) -> dict:
    """One size, in this process: the per-target chain on a template-only store."""
    store = Store(cache)
    t0 = time.perf_counter()
    refs, ev = target_chain(store, scan, slot="bench-scaling")
    wall = time.perf_counter() - t0
    sec = step_seconds(ev)
    ran = [e.step for e in ev if e.status == "ran"]
    Vh, Fh, _ = store.load_mesh(refs["head"])
    rep = store.load_json(refs["surface_report"])
    tpl_ran = [e.step for e in ev if e.status == "ran" and e.step not in TARGET_STEPS]
    return {"steps": sec, "wall": wall, "tpl_ran": tpl_ran, "peak_mb": peak_mb(), "ran": ran, "head_tri": int(len(Fh)),
            "s2t_mean_mm": rep["distance_mm_canonical"]["outer_skin"]["mean"]}


def _records(cache: Path, since: float) -> dict:
    """{step: seconds} of the per-target step records written after ``since`` (a run
    that was stopped: what finished before)."""
    out = {}
    for f in (Path(cache) / "steps").glob("*/*.json"):
        if f.stat().st_mtime < since:
            continue
        try:
            rec = json.loads(f.read_text())
        except ValueError:
            continue
        if rec.get("step") in TARGET_STEPS:
            out[rec["step"]] = out.get(rec["step"], 0.0) + float(rec.get("seconds", 0.0))
    return out


def _hwm_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1e3
    except OSError:
        pass
    return float("nan")


def run_size(p: Path, cache: Path, timeout: float) -> dict:
    """One size in a child process; after ``timeout`` s the child is stopped and the row
    holds the steps that finished plus the running one as a lower bound."""
    t0 = time.time()
    pr = subprocess.Popen([sys.executable, __file__, "--one", str(p), str(cache)], cwd=ROOT,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hwm = 0.0
    while pr.poll() is None and time.time() - t0 < timeout:
        hwm = max(hwm, _hwm_mb(pr.pid) if not np.isnan(_hwm_mb(pr.pid)) else 0.0)
        time.sleep(2.0)
    if pr.poll() is None:
        hwm = max(hwm, _hwm_mb(pr.pid) if not np.isnan(_hwm_mb(pr.pid)) else 0.0)
        pr.kill()
        pr.communicate()
        done = _records(cache, t0)
        running = next((s for s in TARGET_STEPS if s not in done and s not in ("landmarks_edit", "curves_edit")),
                       None)
        last = max((f.stat().st_mtime for f in (Path(cache) / "steps").glob("*/*.json")
                    if f.stat().st_mtime >= t0), default=t0)
        return {"steps": done, "peak_mb": hwm, "partial": running,
                "partial_s": time.time() - last, "wall": time.time() - t0}
    out, err = pr.communicate()
    line = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    if pr.returncode != 0 or not line:
        return {"error": f"exit {pr.returncode}: {err.strip().splitlines()[-1:]}"}
    return json.loads(line[0][7:])


def print_table(rows: list[dict]) -> None:
    steps = [s for s in TARGET_STEPS if any(s in r["steps"] or r.get("partial") == s for r in rows)]
    print(f"\n{'triangles':>10} " + " ".join(f"{s[:9]:>9}" for s in steps) + f" {'total':>8} {'peak MB':>8}")
    for r in rows:
        cells = []
        for s in steps:
            if s in r["steps"]:
                cells.append(f"{r['steps'][s]:9.2f}")
            elif r.get("partial") == s:
                cells.append(f"{'>' + format(r['partial_s'], '.0f'):>9}")
            else:
                cells.append(f"{'-':>9}")
        tot = sum(r["steps"].values()) + (r.get("partial_s", 0.0) if r.get("partial") else 0.0)
        tot_s = (">" if r.get("partial") else "") + f"{tot:.1f}"
        print(f"{r['ntri']:>10} " + " ".join(cells) + f" {tot_s:>8} {r['peak_mb']:8.0f}")
    full = [r for r in rows if not r.get("partial")]
    if len(rows) >= 2:
        cells = []
        for s in steps:
            rs = [r for r in rows if s in r["steps"]]
            if len(rs) < 2:
                cells.append(f"{'-':>9}")
                continue
            x = np.log([r["ntri"] for r in rs])
            y = np.log([max(r["steps"][s], 1e-3) for r in rs])
            cells.append(f"{np.polyfit(x, y, 1)[0]:9.2f}")
        def slope(rs, key):
            if len(rs) < 2:
                return float("nan")
            return np.polyfit(np.log([r["ntri"] for r in rs]), np.log([key(r) for r in rs]), 1)[0]
        print(f"{'exponent':>10} " + " ".join(cells)
              + f" {slope(full, lambda r: sum(r['steps'].values())):8.2f} {slope(rows, lambda r: r['peak_mb']):8.2f}")
        print("(exponent: slope of log seconds over log triangles over the sizes where the step finished;"
              " total: complete rows only)")
        big = full[-1] if full else rows[-1]
        tot = sum(big["steps"].values())
        share = sorted(big["steps"].items(), key=lambda kv: -kv[1])[:4]
        print(f"where the time goes at {big['ntri']} triangles: "
              + ", ".join(f"{k} {100 * v / tot:.0f} %" for k, v in share))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--seed", type=int, default=3000)
    ap.add_argument("--timeout", type=float, default=900.0,
                    help="stop a size after this many seconds (its row: the steps that finished)")
    ap.add_argument("--one", nargs=2, metavar=("SCAN", "CACHE"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.one:
        print("RESULT " + json.dumps(one(*a.one)), flush=True)
        return 0
    result = Result("scaling").tee()
    print(f"start {time.strftime('%H:%M:%S UTC', time.gmtime())}, {load()}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-scaling-"))
    rows = []
    for n in a.sizes:
        p = tmp / f"head_{int(n)}.ply"
        t0 = time.perf_counter()
        ntri = make_sized(a.seed, n, p)
        tmk = time.perf_counter() - t0
        cache = tmp / f"cache_{int(n)}"
        template_store(cache)
        res = run_size(p, cache, a.timeout)
        if "error" in res:
            print(f"{ntri} triangles: failed ({res['error']})", flush=True)
            continue
        res["ntri"] = ntri
        rows.append(res)
        print(f"{ntri:>9} triangles (made in {tmk:.0f} s): peak {res['peak_mb']:.0f} MB, "
              + (f"STOPPED after {a.timeout:.0f} s in {res['partial']} ({res['partial_s']:.0f} s in it), "
                 if res.get("partial") else f"wall {res['wall']:.1f} s, ")
              + f"steps {json.dumps({k: round(v, 2) for k, v in res['steps'].items()})}, {load()}", flush=True)
    if rows:
        print_table(rows)
    print(f"end {time.strftime('%H:%M:%S UTC', time.gmtime())}, {load()}")
    result.figures = {"seed": a.seed, "sizes": rows}
    return result.publish()


if __name__ == "__main__":
    sys.exit(main())
