"""Quasistatic muscle simulation on the default template tets: time per preset, Newton
iterations, CG iterations, residual, inverted tets, mouth-corner and brow motion.

Usage::

    .venv/bin/python bench/simulate.py [--cache cache] [--presets smile,brow_raise] \
        [--sheet /tmp/sheet.png] [--blas-threads 1] [--tet-edge-mm 6]

The template is taken from the store in resolve mode (build it first with
``anatomorph template build``); the embedding is computed here (core, ~4 s) and every
preset is solved by the core directly (no cache), so the times are real. ``--sheet``
also writes the preset sheet PNG through the cached flow (flows/simulate.py, "all").
Wall-clock on a shared machine says little; the CPU column is this process's user+sys.

Columns: ``corner`` = mouth-corner skin vertex displacement (x forward, y up); ``brow dy``
= median vertical displacement of the left brow band; ``asym rel`` = the largest distance
between a skin vertex's displaced position and its mirror vertex's, mirrored, over the head
diagonal.

Goals: every preset within 60 s of CPU (on 2 idle cores wall = CPU with one BLAS thread),
no inverted tet, left/right asymmetry <= 1e-3 of the head size. Records
bench/results/simulate.json / .md (bench/harness.py); the exit code is 1 when a goal is
missed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=None, help="cache root (default: $ANATOMORPH_CACHE or cache/)")
    ap.add_argument("--presets", default="")
    ap.add_argument("--sheet", default="")
    ap.add_argument("--blas-threads", default="1")
    ap.add_argument("--tet-edge-mm", type=float, default=None,
                    help="template tets with this fTetWild edge length (built here if not cached; "
                         "6 mm gives ~100k tets), instead of the default template's")
    a = ap.parse_args(argv)
    result = Result("simulate").tee()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", a.blas_threads)
    os.environ.setdefault("OMP_NUM_THREADS", a.blas_threads)
    import numpy as np

    from anatomorph.flows.simulate import template_refs
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.simulation.simulate import core, task as st
    from anatomorph.tasks.template.embed import core as ec
    from anatomorph.tasks.template.embed.task import embed_all

    store = Store(a.cache)
    if a.tet_edge_mm:
        outs = template_refs(store, {"template_tets": {"edge_length_mm": a.tet_edge_mm}}, mode="direct")
    else:
        outs = template_refs(store)
    A = store.load_arrays(outs["tets_npz"])
    V, F, _ = store.load_mesh(outs["skin"])
    lms = store.load_json(outs["landmarks"])["landmarks"]
    mir = store.load_arrays(outs["mirror"])["mirror"]
    J = store.load_json(outs["joint"])
    ms = ec.muscles_from_json(store.load_json(outs["muscles"]))
    t0 = time.perf_counter()
    E, rep = embed_all(A["TV"], A["TT"], A["bface"], A["bface_label"], ms, V, F,
                       spacing_mm=1.0, max_per_tet=2,
                       tmirror=A["tmirror"] if "tmirror" in A else None,
                       tet_mirror=A["tet_mirror"] if "tet_mirror" in A else None)
    size = float(np.linalg.norm(V.max(0) - V.min(0)))
    print(f"template: {len(A['TT'])} tets, {len(A['TV'])} nodes; head diagonal {size:.3f} m; "
          f"embedding {time.perf_counter() - t0:.1f} s, {rep['tets_with_muscle']} tets hold "
          f"muscle, without tets: {rep['muscles_without_tets'] or 'none'}", flush=True)
    presets = a.presets.split(",") if a.presets else st.list_presets()
    hdr = (f"{'preset':>12} {'wall s':>7} {'cpu s':>7} {'newton':>6} {'cg its':>7} {'rel res':>8} "
           f"{'inv':>4} {'min J':>6} {'max mm':>7} {'asym rel':>8} {'corner L mm (x,y)':>18} "
           f"{'corner R mm (x,y)':>18} {'brow dy mm':>10}")
    print(hdr, flush=True)
    result.figures = {"tets": len(A["TT"]), "nodes": len(A["TV"]), "head_diag_m": size, "presets": {}}
    for p in presets:
        pr = st.load_preset(p)
        t0, c0 = time.perf_counter(), time.process_time()
        res, Us, dmask, act, a_m = st.run(A, E, rep["names"], J, V, activations=pr["activations"],
                                          jaw_deg=pr["jaw_deg"], tol=1e-6, max_iter=30,
                                          fix_neck=True, material=core.Material())
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = res.report
        Vd = V + Us
        asym = np.linalg.norm(Vd - Vd[mir] * [1, 1, -1], axis=1).max() / size
        cl = Us[lms["mouth_corner_left"]["vid"]] * 1000
        cr = Us[lms["mouth_corner_right"]["vid"]] * 1000
        e = 0.5 * (np.asarray(lms["eye_inner_left"]["position"]) + np.asarray(lms["eye_outer_left"]["position"]))
        brow = ((V[:, 1] > e[1] + 0.012) & (V[:, 1] < e[1] + 0.025) & (np.abs(V[:, 2] - e[2]) < 0.015)
                & (V[:, 0] > e[0] - 0.01))
        bdy = float(np.median(Us[brow, 1])) * 1000
        print(f"{p:>12} {wall:7.1f} {cpu:7.1f} {r['newton_iterations']:6d} {sum(r['cg_iterations']):7d} "
              f"{r['rel_residual']:8.1e} {r['n_inverted']:4d} {r['min_J']:6.3f} "
              f"{np.linalg.norm(Us, axis=1).max() * 1000:7.2f} {asym:8.1e} "
              f"{f'({cl[0]:+.2f}, {cl[1]:+.2f})':>18} {f'({cr[0]:+.2f}, {cr[1]:+.2f})':>18} {bdy:10.2f}",
              flush=True)
        result.figures["presets"][p] = {
            "wall_s": wall, "cpu_s": cpu, "newton": r["newton_iterations"], "cg_its": sum(r["cg_iterations"]),
            "rel_residual": r["rel_residual"], "inverted": r["n_inverted"], "min_J": r["min_J"],
            "max_mm": float(np.linalg.norm(Us, axis=1).max() * 1000), "asym_rel": float(asym),
            "corner_left_mm": cl[:2].tolist(), "corner_right_mm": cr[:2].tolist(), "brow_dy_mm": bdy}
    pf = result.figures["presets"].values()
    result.goal("slowest preset, CPU s", max((x["cpu_s"] for x in pf), default=None), "<=", 60)
    result.goal("inverted tets (all presets)", sum(x["inverted"] for x in pf), "<=", 0)
    result.goal("left/right asymmetry / head size", max((x["asym_rel"] for x in pf), default=None), "<=", 1e-3)
    if a.sheet:
        from anatomorph.flows.simulate import simulate_model

        out = simulate_model(store, outs, "all")
        Path(a.sheet).write_bytes(store.get_bytes(out["sheet"]))
        print(f"sheet: {a.sheet}")
    return result.publish()


if __name__ == "__main__":
    sys.exit(main())
