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

Measured 2026-12-12 ~20:35 UTC on the 2-core dev box, heavily shared (load average 8-9,
so every wall time is noisy: the same 6 mm load took 0.36 s in one run, 1.67 s in the
next); template skin 17064 vertices / 34124 faces, 64702 flesh tets (15858 nodes), 41
muscles; ``--heads 6``:

    1. grid systems over the template skin, 24 mm exterior band, 3 right-hand sides
      mm  method        shape unknowns outside build+fac  npz MB   load  solve  cached   anew  ratio   live maxrss MB
     6.0    splu     48x56x43    37086   19271      4.51     112   1.67   0.22    1.89   4.62   2.4x   0.11       566
     5.0    splu     57x67x51    67301   36572     13.70     269   2.02   0.34    2.35  13.93   5.9x   0.23      1157
     6.0  cg-amg     48x56x43    37086   19271      6.44      13   0.17  10.81   10.98  11.07   1.0x   4.63      1157
    (previous run, load ~6: 6 mm splu 2.56 / 112 / 0.36 / 0.03 / 0.39 / 2.62 / 6.6x; 5 mm with a
     20 mm band: 8.57 build, 224 MB, load 4.33, cached 4.72, anew 8.90; 4 mm splu: 116k
     unknowns, 57 s build, 885 MB artifact, 3.6 GB peak RSS -- ruled out)

    2. per target (child process: volume_morph step function, cold: loads and verifies
       every input; "anew" builds + factorizes the default system in the same process)
     head skin max mm  wall s anew s  load solve interp  musc maxrss MB inv tets min dih p1 dih <5deg cr flip jaw flip mus rms mm fallback skin off mm p95/max
        0        38.0    6.40   9.50  1.34  0.33   1.36  1.02       295        3    0.05  19.96     5       1        0     0.3045        0      1.48/4.91
        1        27.4    5.05  11.14  1.23  0.11   0.87  1.01       295        2    0.84  20.82     6       0        0     0.2490        0      1.34/4.78
        2        28.6    7.26  11.16  2.83  0.16   1.09  0.85       295        5    0.02  20.55     8       1        0     0.2497        0      1.35/4.74
        3        29.3    5.81  10.14  1.03  0.12   1.22  0.84       295        3    0.41  21.51     6       0        0     0.2612        0      1.24/4.59
        4        27.0    6.53  14.59  1.37  0.13   1.07  1.03       295        2    0.77  20.13     6       1        0     0.2619        0      1.46/4.75
        5        37.9    8.07   7.94  3.15  0.25   1.67  0.90       295        1    0.25  20.31     8       1        0     0.3017        0      1.37/3.99

(template tets before the morph: 0 inverted, min dihedral 9.9 deg, p1 24.8.) ``load`` is
every input of the step (the 112 MB system included); ``skin off`` = distance of the
skin-bound flesh nodes from the morphed skin (median ~0.2 mm); ``fallback`` = points
beyond the exterior band (0: eyes, teeth, tongue all in solved cells).

Choice: **6 mm, splu, 24 mm exterior band** (tasks/template/grid_system/task.py).
The 3D factor fills ~n^(4/3): 5 mm doubles the artifact (269 MB) and its load, 4 mm is
out of reach; the solve itself is 0.03-0.3 s cached against 2.6-4.5 s (6 mm) to build and
factorize anew (10-40x); the whole per-target step is only ~2x faster cached because the
rest of it (loading the inputs, interpolation, muscle refit, quality, writing outputs) is
~5 s on this loaded box. pyamg CG needs no factor artifact (13 MB) but its three solves
take 8-11 s: slower than factorizing. The restored factor is solved by one SuperLU
``gstrs`` call on a factor stored in its own layout (tasks/poisson/linsolve.py): with
``spsolve_triangular`` the restored solve took 2.0 s at 5 mm instead of 0.17 s. A batch
worker keeps the last restored system in memory (``volume_morph.task._SYSTEM_MEMO``).

Quality: every inverted or < 5 deg tet after the morph lies in the ears (|z| > 60 mm: thin
flaps that a 6 mm grid does not resolve; §9.1 replaces them) except one near the neck cap
on head 5; the collision and remesh steps must handle them. A 5 mm grid (20 mm band) gave
0/8/1/1 inverted tets on heads 0-3 -- not better. Snapping the skin-bound nodes onto the
morphed skin (``snap_skin=True``) gave 117-167 inverted tets (the grid field misses the
thin lips/eyelids by up to ~5 mm there), so it is off.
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
        _part1(Store(tmp), V, F, systems)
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
        del S2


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
    out = vm.volume_morph.fn(StepContext(vm.volume_morph, store), **refs)
    wall = time.perf_counter() - t0
    rep = store.load_json(out["report"])
    rep["wall_s"] = wall
    rep["maxrss_mb"] = peak_rss_mb()
    print("RESULT " + json.dumps(rep))


def part2(store, outs, n_heads, cache):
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
            p = subprocess.run([sys.executable, __file__, "--cache", cache, "--child", arg] + extra,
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


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", default=None, help="cache root (default: $ANATOMORPH_CACHE or cache/)")
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--systems", default="6:splu,5:splu,6:cg-amg")
    ap.add_argument("--skip-systems", action="store_true")
    ap.add_argument("--child", default="")
    ap.add_argument("--anew", action="store_true")
    a = ap.parse_args(argv)
    if a.child:
        return child(a)
    store = Store(a.cache)
    outs = template_refs(store)
    if not a.skip_systems:
        part1(store, outs["skin"], [s for s in a.systems.split(",") if s])
    part2(store, outs, a.heads, a.cache)
    print(f"\nparent peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3:.0f} MB")


if __name__ == "__main__":
    main()
