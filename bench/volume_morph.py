"""Volume morph (§8 end) on the real template: grid system choice, per-target time
(cached vs factorising anew), peak memory, and tet quality after morphing HM08 heads.

    nice -n 10 .venv/bin/python bench/volume_morph.py [--heads 4] [--systems 5:splu,5:cg-amg,6:splu]

The template is taken from the store (resolve mode: build it first with
``anatomorph template build``). Part 1 builds grid systems over the template skin
(``spacing_mm:method``; 24 mm exterior band) and times: build + factorize, the artifact
size, loading it back from the store (read + sha256 verification + decode + restore), the
three solves with the restored factor, and "anew" = build + factorize + solve (what every
target would pay without the cache). Part 2 runs the cached steps
(``template_grid_system`` at the default, then ``volume_morph`` per head) on varied
HM08 heads (tasks/heads, canonical pose) with the exact skin oracle: every template skin
vertex with ``hm08_vid >= 0`` moves by the head's HM08 vertex displacement from the neutral
HM08 base (the shape the template is built from); the refinement and cap vertices get a
harmonic (uniform graph Laplacian) extension of those displacements over the skin. Each
head's morph runs in a fresh child process (the step function itself, not its cache), so
its wall time includes loading and verifying the factor, and its peak RSS is its own.

Columns: ``load`` is every input of the step (the grid system included); ``skin off`` =
distance of the skin-bound flesh nodes from the morphed skin; ``fallback`` = points beyond
the exterior band; ``inv tets`` / ``<5deg`` count the morphed flesh tets inverted / with a
dihedral angle below 5 deg; ``cr flip`` / ``jaw flip`` the bone triangles turned over.
The grid system the template step uses (spacing, method, exterior band) is set in
tasks/template/grid_system/task.py; part 1 is how to compare the alternatives. Records
bench/results/volume_morph.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.steps import StepContext, resolving, run_context  # noqa: E402
from anatomorph.tasks.store import Ref, Store  # noqa: E402


def template_refs(store):
    from anatomorph.flows.build_template import template_steps
    with resolving(store, "template"):
        return template_steps({})


def oracle_skin(V, F, hv, data, spec):
    """Morphed template skin for an HM08 head (module docstring)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla
    from anatomorph.tasks.heads.core import NEUTRAL_SPEC, make_head

    h0 = make_head(data, NEUTRAL_SPEC).V
    h1 = make_head(data, spec).V
    local = data._local
    D = np.zeros_like(V)
    known = hv >= 0
    D[known] = h1[local[hv[known]]] - h0[local[hv[known]]]
    E = np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(len(V),) * 2).tocsr()
    A = ((A + A.T) > 0).astype(float)
    Lap = sp.diags(np.asarray(A.sum(1)).ravel()) - A
    u = ~known
    Luu = Lap[u][:, u].tocsc()
    D[u] = sla.splu(Luu).solve(-(Lap[u][:, known] @ D[known]))
    return V + D


def part1(store, skin_ref, systems):
    import shutil
    import tempfile
    V, F, _ = store.load_mesh(skin_ref)
    tmp = Path(tempfile.mkdtemp(prefix="vm-bench-"))
    try:
        return _part1(Store(tmp), V, F, systems)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _part1(store, V, F, systems):
    from anatomorph.tasks.poisson import grid3d
    U = np.random.default_rng(0).normal(size=(len(V), 3)) * 1e-3
    print(f"\n1. grid systems over the template skin ({len(V)} vertices), 24 mm exterior band, "
          "3 right-hand sides")
    print(f"{'mm':>4} {'method':>7} {'shape':>12} {'unknowns':>8} {'outside':>7} {'build+fac':>9} "
          f"{'npz MB':>7} {'load':>6} {'solve':>6} {'cached':>7} {'anew':>6} {'ratio':>6} "
          f"{'live':>6} {'maxrss MB':>9}")
    rows = []
    for spec in systems:
        mm, meth = spec.split(":")
        mm = float(mm)
        t0 = time.perf_counter()
        from anatomorph.tasks.template.grid_system.task import DEFAULT_EXTERIOR_MM
        S = grid3d.build_grid_system(V, F, spacing=mm * 1e-3, method=meth,
                                     exterior_cells=int(np.ceil(DEFAULT_EXTERIOR_MM / mm)))
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        f_live = grid3d.solve(S, U)
        t_live = time.perf_counter() - t0
        ref = store.put_arrays(**S.to_arrays())
        nbytes = store.path(ref).stat().st_size
        del S
        t0 = time.perf_counter()
        S2 = grid3d.GridSystem.from_arrays(store.load_arrays(ref))
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        f2 = grid3d.solve(S2, U)
        t_solve = time.perf_counter() - t0
        assert np.abs(f2 - f_live).max() <= 1e-8 * np.abs(f_live).max()
        cached = t_load + t_solve
        anew = t_build + t_live
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3
        print(f"{mm:4.1f} {meth:>7} {'x'.join(str(int(x)) for x in S2.shape):>12} {S2.n_inside:8d} "
              f"{S2.n_exterior:7d} {t_build:9.2f} {nbytes / 1e6:7.0f} {t_load:6.2f} {t_solve:6.2f} "
              f"{cached:7.2f} {anew:6.2f} {anew / cached:5.1f}x {t_live:6.2f} {rss:9.0f}", flush=True)
        rows.append({"spacing_mm": mm, "method": meth, "shape": [int(x) for x in S2.shape],
                     "unknowns": int(S2.n_inside), "outside": int(S2.n_exterior), "build_s": t_build,
                     "npz_mb": nbytes / 1e6, "load_s": t_load, "solve_s": t_solve, "cached_s": cached,
                     "anew_s": anew, "live_solve_s": t_live, "maxrss_mb": rss})
        del S2
    return rows


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM: reset by exec, unlike ru_maxrss)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1e3
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def child(args):
    """One head's morph in this (fresh) process: the volume_morph step function."""
    from anatomorph.tasks.target.volume_morph import task as vm
    store = Store(args.cache)
    refs = {k: Ref(**v) for k, v in json.loads(args.child).items()}
    t0 = time.perf_counter()
    if args.anew:   # factorising anew: build the default system here instead of loading it
        from anatomorph.tasks.poisson import grid3d
        from anatomorph.tasks.template.grid_system import task as tg
        V, F, _ = store.load_mesh(refs["skin"])
        h = tg.DEFAULT_SPACING_MM
        vm._SYSTEM_MEMO[refs["system"].digest] = grid3d.build_grid_system(
            V, F, spacing=h * 1e-3, exterior_cells=int(np.ceil(tg.DEFAULT_EXTERIOR_MM / h)),
            method=tg.DEFAULT_METHOD)
    ctx = StepContext(vm.volume_morph, store)
    out = vm.volume_morph.fn(ctx, **refs)
    wall = time.perf_counter() - t0
    rep = store.load_json(out["report"])
    rep["seconds"] = ctx.timings   # the step's timings (not in its artifact)
    rep["wall_s"] = wall
    rep["maxrss_mb"] = peak_rss_mb()
    print("RESULT " + json.dumps(rep))


def part2(store, outs, n_heads, cache, rows=None):
    from anatomorph.tasks.heads.core import load_head_data, random_spec
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks.template.grid_system.task import template_grid_system
    t0 = time.perf_counter()
    with run_context(store, "template", mode="direct"):
        sysref = template_grid_system(skin=outs["skin"])
    print(f"\n2. template_grid_system step (default): {time.perf_counter() - t0:.1f} s "
          f"(a cache hit after the first run); report {store.load_json(sysref['report'])}")
    V, F, fields = store.load_mesh(outs["skin"])
    hv = np.asarray(fields["hm08_vid"]).astype(np.int64)
    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    print(f"{'head':>5} {'skin max mm':>11} {'wall s':>7} {'anew s':>6} {'load':>5} {'solve':>5} {'interp':>6} "
          f"{'musc':>5} {'maxrss MB':>9} {'inv tets':>8} {'min dih':>7} {'p1 dih':>6} {'<5deg':>5} "
          f"{'cr flip':>7} {'jaw flip':>8} {'mus rms mm':>10} {'fallback':>8} {'skin off mm p95/max':>19}")
    for seed in range(n_heads):
        spec = random_spec(seed, pose="identity", modifiers=data.modifiers)
        Vn = oracle_skin(V, F, hv, data, spec)
        mref = store.put_mesh(Vn, F)
        refs = {"skin": outs["skin"], "tets_npz": outs["tets_npz"], "cranium": outs["cranium"],
                "jaw": outs["jaw"], "joint": outs["joint"], "parts": outs["parts"],
                "muscles": outs["muscles"], "morphed_skin": mref, "system": sysref["system"],
                "tongue": outs["tongue"]}
        arg = json.dumps({k: {"kind": r.kind, "digest": r.digest, "ext": r.ext} for k, r in refs.items()})
        res = []
        for extra in ([], ["--anew"]):
            p = subprocess.run([sys.executable, __file__, "--cache", str(store.root), "--child", arg] + extra,
                               capture_output=True, text=True)
            line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
            if not line:
                print(f"{seed:5d} failed: {p.stderr[-2000:]}")
                break
            res.append(json.loads(line[0][7:]))
        if len(res) < 2:
            continue
        r, r_anew = res
        s, qa = r["seconds"], r["tets_after"]
        fb = sum(r["points_outside_band"].values())
        if rows is not None:
            rows.append({"head": seed, "report": r, "anew_wall_s": r_anew["wall_s"]})
        print(f"{seed:5d} {1e3 * r['skin_displacement_m']['max']:11.1f} {r['wall_s']:7.2f} "
              f"{r_anew['wall_s']:6.2f} "
              f"{s['load']:5.2f} {s['solve']:5.2f} {s['interpolate']:6.2f} {s['muscles']:5.2f} "
              f"{r['maxrss_mb']:9.0f} {qa['n_inverted']:8d} {qa['min_dihedral_deg']['min']:7.2f} "
              f"{qa['min_dihedral_deg']['p1']:6.2f} {qa['n_below_5deg']:5d} "
              f"{r['bones']['cranium_triangle_flips']:7d} {r['bones']['jaw_triangle_flips']:8d} "
              f"{1e3 * r['muscle_refit_rms_m']['max']:10.4f} {fb:8d} "
              f"{1e3 * r['skin_nodes_off_morphed_skin_m']['p95']:9.2f}/"
              f"{1e3 * r['skin_nodes_off_morphed_skin_m']['max']:.2f}", flush=True)
    qb = store.load_json(sysref["report"])
    return qb


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=None, help="cache root (default: $ANATOMORPH_CACHE or cache/)")
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--systems", default="6:splu,5:splu,6:cg-amg")
    ap.add_argument("--skip-systems", action="store_true")
    ap.add_argument("--child", default="")
    ap.add_argument("--anew", action="store_true")
    a = ap.parse_args(argv)
    if a.child:
        child(a)
        return 0
    res = Result("volume_morph").tee()
    store = Store(a.cache)
    outs = template_refs(store)
    if not a.skip_systems:
        res.figures["systems"] = part1(store, outs["skin"], [s for s in a.systems.split(",") if s])
    res.figures["heads"] = []
    res.figures["grid_system_report"] = part2(store, outs, a.heads, a.cache, rows=res.figures["heads"])
    print(f"\nparent peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3:.0f} MB")
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
