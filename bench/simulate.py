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

Last figures (2026-12-12 ~21:00 UTC, the 2-core dev box shared by ~6 engineers, load
average 9-12, so wall >> CPU; template 64,702 tets / 15,858 nodes / ~33k free dofs,
AMG(smoothed aggregation, rigid-body modes)-preconditioned CG, one BLAS thread;
head diagonal 0.373 m; corner = mouth-corner skin vertex displacement (x forward,
y up); brow dy = median vertical displacement of the left brow band)::

      preset  wall s   cpu s newton  cg its  rel res  inv  min J  max mm asym rel  corner L mm (x,y)  corner R mm (x,y) brow dy mm
     neutral    26.9     4.3      0       0  0.0e+00    0  1.000    0.00  0.0e+00     (+0.00, +0.00)     (+0.00, +0.00)       0.00
   eyes_open    92.6    13.9      3      52  2.4e-09    0  0.804    1.25  2.2e-03     (-0.00, +0.00)     (-0.00, +0.00)      -0.02
 eyes_closed    74.1    18.5      4      87  1.6e-09    0  0.711    4.92  2.0e-03     (+0.01, +0.03)     (+0.01, +0.03)      -0.43
       smile    57.4    17.5      3      80  3.4e-07    0  0.702    7.73  3.3e-03     (-3.19, +3.92)     (-3.11, +3.63)      -0.67
  brow_raise   138.1    27.4      6     132  3.1e-08    0  0.449    8.14  7.7e-03     (+0.00, +0.00)     (+0.00, +0.00)       3.29
       frown   112.9    16.0      3      62  8.5e-09    0  0.667    4.96  5.3e-03     (+0.01, +0.02)     (+0.01, +0.02)      -0.38

(before the fix that frees the bone nodes of tets touching both bones; pucker and
jaw_open from the cached flow afterwards: pucker 5 Newton iterations, rel residual
4.4e-7, 0 inverted, max 12.9 mm, 153 s wall; jaw_open 15 deg needs load-step halving
near 12.5 deg and is slow.) The 1e-3 symmetry goal was not met:
2e-3 to 8e-3 of the head size (fTetWild's tets are 1.5e-2 asymmetric at 7 mm).

With exactly mirror-symmetric tets (template_tets v2: half meshed and mirrored; the
embedding and skin binding mirrored, template_embed v2) and the inversion barrier
(Material.barrier_j = 0.1), 2026-12-13 ~06:27 UTC, same box, load ~2; template 68,926
tets / 16,769 nodes (the final build in the cache)::

      preset  wall s   cpu s newton  cg its  rel res  inv  min J  max mm asym rel  corner L mm (x,y)  corner R mm (x,y) brow dy mm
     neutral     5.7     5.5      0       0  0.0e+00    0  1.000    0.00  0.0e+00     (+0.00, +0.00)     (+0.00, +0.00)       0.00
   eyes_open    10.6    10.4      3      65  8.6e-12    0  0.777    1.01  1.4e-15     (-0.00, +0.00)     (-0.00, +0.00)      -0.01
 eyes_closed     9.7     9.6      4      97  7.9e-10    0  0.587    4.89  2.4e-13     (+0.01, +0.04)     (+0.01, +0.04)      -0.41
       smile     6.6     6.5      3      86  1.5e-07    0  0.524    8.30  5.9e-10     (-3.08, +4.09)     (-3.08, +4.09)      -0.67
  brow_raise    14.0    12.7      4      95  2.7e-08    0  0.386    6.85  3.8e-11     (+0.00, +0.00)     (+0.00, +0.00)       3.76
       frown     8.8     8.3      3      67  1.5e-08    0  0.657    4.42  4.9e-12     (+0.00, +0.01)     (+0.00, +0.01)      -0.25
      pucker    18.5    17.4      5     180  8.0e-07    0  0.719   13.35  9.1e-11     (-1.07, -0.10)     (-1.07, -0.10)      -0.00
    jaw_open    61.8    59.4     19     667  2.6e-09    0  0.014   28.82  6.7e-14    (-11.93, -6.28)    (-11.93, -6.28)      -0.00

(the same day on main's cache, old asymmetric 67,279-tet mesh: smile asym 3.8e-3,
brow_raise 7.3e-3, jaw_open 9.5e-3.) The left/right asymmetry is now the solver's
round-off (<= 6e-10 of the head size; the node displacements themselves are mirrored to
~5e-15 at rel residual 1e-10). fTetWild differs from run to run: here the jaw squeezes
one mirror pair of tets to J = 0.014, held off J = 0 by the barrier. On an earlier
symmetric mesh (67,448 tets) jaw_open without the barrier stalled in the line search at
rel residual 4.2e-3 with one mirror pair of tets at J ~ 1e-13 (a small tet on the mouth
bag next to the upper teeth, squeezed by the jaw); with the barrier it converged (18
Newton iterations, rel residual 9.8e-10, min J 0.050).

Main's cache after this session's template (bones refitted, teeth clipped, symmetric tets:
64,902 tets / 15,959 nodes), 2026-12-13 06:48-06:51 UTC, load ~4 (the test suite running
alongside)::

      preset  wall s   cpu s newton  cg its  rel res  inv  min J  max mm asym rel  corner L mm (x,y)  corner R mm (x,y) brow dy mm
     neutral     6.6     4.5      0       0  0.0e+00    0  1.000    0.00  0.0e+00     (+0.00, +0.00)     (+0.00, +0.00)       0.00
   eyes_open     9.7     8.5      3      59  2.1e-11    0  0.763    1.11  4.5e-15     (-0.00, +0.00)     (-0.00, +0.00)       0.00
 eyes_closed    10.2     9.6      4      88  6.7e-11    0  0.459    5.11  2.3e-14     (-0.00, +0.01)     (-0.00, +0.01)      -0.46
       smile    13.6    12.2      3      89  1.9e-07    0  0.676    8.22  2.6e-09     (-3.15, +3.67)     (-3.15, +3.67)      -0.75
  brow_raise    18.9    10.4      4      89  1.4e-07    0  0.507    7.70  5.6e-11     (+0.00, +0.00)     (+0.00, +0.00)       3.52
       frown    12.1    10.9      3      58  2.7e-08    0  0.686    3.70  7.7e-12     (+0.00, +0.00)     (+0.00, +0.00)      -0.38
      pucker    45.0    19.0      6     172  5.3e-09    0  0.639   13.94  3.3e-13     (-0.68, +0.31)     (-0.68, +0.31)      -0.00
    jaw_open    74.4    35.1     10     365  5.9e-07    0  0.262   28.98  2.1e-11    (-13.21, -6.69)    (-13.21, -6.69)      -0.00

``--tet-edge-mm 6`` (a ~100k-tet template: 92576 tets, 21737 nodes), the same
template otherwise, 2026-12-13 06:55-07:04 UTC, load ~5 (the test suite and target runs
alongside, so wall is 2-3x the CPU seconds; one BLAS thread, one process)::

          preset  wall s   cpu s newton  cg its  rel res  inv  min J  max mm asym rel  corner L mm (x,y)  corner R mm (x,y) brow dy mm
         neutral    11.2     3.4      0       0  0.0e+00    0  1.000    0.00  0.0e+00     (+0.00, +0.00)     (+0.00, +0.00)       0.00
       eyes_open    23.5    12.0      3      56  5.8e-11    0  0.836    1.29  3.1e-14     (-0.00, +0.00)     (-0.00, +0.00)      -0.01
     eyes_closed    31.0    15.1      4      93  1.5e-11    0  0.709    5.19  3.5e-15     (-0.00, +0.01)     (-0.00, +0.01)      -0.44
           smile    27.7    12.8      3      90  1.7e-07    0  0.634    8.00  2.4e-09     (-3.11, +3.78)     (-3.11, +3.78)      -0.74
      brow_raise    29.6    13.8      4      89  1.4e-07    0  0.301    7.99  6.7e-11     (-0.00, +0.00)     (-0.00, +0.00)       3.80
           frown    24.6    10.2      3      58  5.1e-09    0  0.732    3.25  1.3e-12     (+0.00, +0.00)     (+0.00, +0.00)      -0.22
          pucker    77.1    25.4      6     205  6.5e-10    0  0.644   13.16  5.0e-13     (-0.31, +0.26)     (-0.31, +0.26)      -0.00
        jaw_open   131.3    43.2     10     339  3.6e-07    0  0.378   28.85  1.2e-11    (-13.27, -6.55)    (-13.27, -6.55)      -0.00

The same ``--tet-edge-mm 6`` run on a quiet box (2026-12-13 08:35-08:37 UTC, load 0.6-1.1,
nothing else running; simulate step v1, before the frontalis origin anchor, which changes
only brow_raise)::

          preset  wall s   cpu s newton  cg its  rel res  inv  min J  max mm asym rel  corner L mm (x,y)  corner R mm (x,y) brow dy mm
         neutral     7.5     7.4      0       0  0.0e+00    0  1.000    0.00  0.0e+00     (+0.00, +0.00)     (+0.00, +0.00)       0.00
       eyes_open    11.9    11.7      3      56  5.8e-11    0  0.836    1.29  3.1e-14     (-0.00, +0.00)     (-0.00, +0.00)      -0.01
     eyes_closed    15.0    14.8      4      93  1.5e-11    0  0.709    5.19  3.5e-15     (-0.00, +0.01)     (-0.00, +0.01)      -0.44
           smile    12.8    12.6      3      90  1.7e-07    0  0.634    8.00  2.4e-09     (-3.11, +3.78)     (-3.11, +3.78)      -0.74
      brow_raise    10.5    10.3      4      89  1.4e-07    0  0.301    7.99  6.7e-11     (-0.00, +0.00)     (-0.00, +0.00)       3.80
           frown     9.9     9.8      3      58  5.1e-09    0  0.732    3.25  1.3e-12     (+0.00, +0.00)     (+0.00, +0.00)      -0.22
          pucker    20.8    20.5      6     205  6.5e-10    0  0.644   13.16  5.0e-13     (-0.31, +0.26)     (-0.31, +0.26)      -0.00
        jaw_open    34.9    34.6     10     339  3.6e-07    0  0.378   28.85  1.2e-11    (-13.27, -6.55)    (-13.27, -6.55)      -0.00

So on 2 idle cores a ~100k-tet model takes 7.5-35 s per preset (jaw_open the longest,
10 Newton iterations), within the 60 s goal; wall = CPU (one BLAS thread).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", default=str(Path(__file__).resolve().parents[1] / "cache"))
    ap.add_argument("--presets", default="")
    ap.add_argument("--sheet", default="")
    ap.add_argument("--blas-threads", default="1")
    ap.add_argument("--tet-edge-mm", type=float, default=None,
                    help="template tets with this fTetWild edge length (built here if not cached; "
                         "6 mm gives ~100k tets), instead of the default template's")
    a = ap.parse_args(argv)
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
    if a.sheet:
        from anatomorph.flows.simulate import simulate_model

        out = simulate_model(store, outs, "all")
        Path(a.sheet).write_bytes(store.get_bytes(out["sheet"]))
        print(f"sheet: {a.sheet}")


if __name__ == "__main__":
    main()
