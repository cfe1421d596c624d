"""Flesh tets on the real template: time, tet count, quality, asymmetry per setting.

Usage::

    .venv/bin/python bench/template_tets.py [--cache /tmp/tpl/cache] \
        [--runs 16:4e-3:10,10:2e-3:40,7:2e-3:40] [--symmetric auto|true|false|both]

Each run is ``edge_mm:epsilon_rel:num_opt_iter``. The template is taken from the store
(resolve mode: never rebuilt here; build it first with ``anatomorph template build``).
Timings are wall-clock on whatever the machine is doing; the CPU column is process time
(user + sys of this process, fTetWild's threads included).

Measured 2026-12-12 on the 2-core dev box (shared, load 6-9, so wall > CPU / 2); template
skin 34k faces, cranium 40k, jaw 8.3k, head diagonal 0.373 m; ``num_threads=2``:

    edge mm  eps rel  iter  wall s  cpu s    tets  nodes  inv  min dih  p1 dih  med dih  vol err  unlab  asym max  asym med
       16.0    4e-03    10      91     53   14904   4181    0    11.22   18.44    44.05  -0.0011      6   2.7e-02   7.7e-03
       10.0    2e-03    40     339    115   37466   9994    0    11.11   20.71    46.19  -0.0002      0   1.9e-02   5.4e-03
        7.0    2e-03    40     249    119   68548  16685    0    11.55   25.00    48.69   0.0009      4   1.5e-02   5.5e-03
        5.0    2e-03    40     276    230  146566  32865    0    11.57   31.16    50.46   0.0010      0   1.1e-02   4.7e-03
       12.0    1e-03    80     632    251   66544  17309    0    10.61   21.64    46.13        -      -         -         -

(dihedral angles in degrees; ``vol err`` = tet volume / (skin - cranium - jaw volume) - 1;
``unlab`` = boundary faces on no input surface within the tolerance; asymmetry = distance
from each node's mirror image to the nearest node, as a fraction of the head diagonal;
the last row is a raw pytetwild run with its default envelope, before this module.)
Findings: the envelope ``epsilon`` sets the time far more than the edge length (12 mm at
1e-3 costs twice the CPU of 5 mm at 2e-3); no slivers below 10 deg at any setting, so
peeling never triggered. Default (tasks/template/tets/task.py): 7 mm, 2e-3, 40 passes;
the real-template test uses 16 mm, 4e-3, 10 passes.

Mirror-symmetric tets (the default since template_tets v2: the Z >= 0 half clipped with
manifold3d, meshed by fTetWild, cap nodes snapped to Z = 0, mirrored), measured
2026-12-13 ~06:10 UTC on the 2-core box (load ~3, two of these runs sharing it with a
simulation bench), ``--runs 16:4e-3:10,7:2e-3:40 --symmetric both``::

     sym edge mm eps rel iter  wall s   cpu s     tets   nodes  inv min dih p1 dih med dih peeled vol err unlab asym max asym med exact closed nm edg snap mm
     yes    16.0   4e-03   10    26.2    16.6    15960    4436    0   10.56  19.26   44.17      0 -0.0010     6 0.00e+00 0.00e+00   yes    yes     20    1.22
      no    16.0   4e-03   10   102.9    43.9    13859    3950    0   11.16  17.79   43.16      0 -0.0001     4 3.21e-02 7.89e-03    no    yes      7     nan
     yes     7.0   2e-03   40   149.3    55.4    67462   16458    0   12.10  25.42   48.72      0  0.0006     6 0.00e+00 0.00e+00   yes    yes      6    0.58
      no     7.0   2e-03   40   151.7    98.0    65533   16037    0   12.02  23.80   48.19      0  0.0008     4 1.61e-02 5.52e-03    no    yes      0     nan

(``exact``: ``TV[tmirror] == TV * (1, 1, -1)`` in floating point; ``closed``: no face in
more than two tets and the boundary a closed, consistently oriented surface
(core.mesh_checks); ``nm edg``: boundary edges in 4+ boundary faces, which fTetWild
leaves in thin gaps either way; ``snap``: the largest move of a cap node onto Z = 0.)
Half the domain costs about half the CPU; the quality is the same (the snap costs at
most a degree or two of minimum dihedral angle near the cap, none fell below 10 deg).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anatomorph.tasks.steps import resolving  # noqa: E402
from anatomorph.tasks.store import Store  # noqa: E402
from anatomorph.tasks.template.tets import core  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--cache", default="/tmp/tpl/cache")
    ap.add_argument("--runs", default="16:4e-3:10,10:2e-3:40,7:2e-3:40")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default="")
    ap.add_argument("--symmetric", default="auto",
                    help="auto (default: half + mirror, the template is exactly symmetric), "
                         "true, false (one fTetWild run on the whole domain, as before), or "
                         "both (each run twice: symmetric, then whole)")
    a = ap.parse_args(argv)
    from anatomorph.flows.build_template import build_template

    store = Store(a.cache)
    with resolving(store, "template"):
        outs = build_template.fn(params={})
    V, F, _ = store.load_mesh(outs["skin"])
    CV, CF, _ = store.load_mesh(outs["cranium"])
    JV, JF, _ = store.load_mesh(outs["jaw"])
    diag = float(np.linalg.norm(V.max(0) - V.min(0)))
    rows = []
    print(f"skin {len(F)} faces, cranium {len(CF)}, jaw {len(JF)}; head diag {diag:.3f} m", flush=True)
    hdr = (f"{'sym':>4} {'edge mm':>7} {'eps rel':>7} {'iter':>4} {'wall s':>7} {'cpu s':>7} {'tets':>8} "
           f"{'nodes':>7} {'inv':>4} {'min dih':>7} {'p1 dih':>6} {'med dih':>7} {'peeled':>6} "
           f"{'vol err':>7} {'unlab':>5} {'asym max':>8} {'asym med':>8} {'exact':>5} {'closed':>6} "
           f"{'nm edg':>6} {'snap mm':>7}")
    print(hdr, flush=True)
    flesh = sum(s * float(np.einsum("ij,ij->i", X[T[:, 0]], np.cross(X[T[:, 1]], X[T[:, 2]])).sum() / 6)
                for s, (X, T) in ((1, (V, F)), (-1, (CV, CF)), (-1, (JV, JF))))
    modes = {"auto": ["auto"], "true": [True], "false": [False], "both": [True, False]}[a.symmetric]
    for spec, sym in [(sp, m) for sp in a.runs.split(",") for m in modes]:
        e, eps, it = spec.split(":")
        e, eps, it = float(e), float(eps), int(it)
        t0, c0 = time.perf_counter(), time.process_time()
        TV, TT, info = core.flesh_tets((V, F), [(CV, CF), (JV, JF)], edge_length_rel=e * 1e-3 / diag,
                                       epsilon_rel=eps, num_opt_iter=it, num_threads=a.threads,
                                       symmetric=sym)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = info.report
        q = r["quality"]
        by = r["counts"]["boundary_faces_by_label"]
        row = {"edge_mm": e, "epsilon_rel": eps, "num_opt_iter": it, "wall_s": wall, "cpu_s": cpu,
               "tets": q["n_tets"], "nodes": q["n_nodes"], "inverted": q["n_inverted"],
               "min_dihedral": q["min_dihedral_deg"], "peeled": r["counts"]["slivers_peeled"],
               "volume_rel_err": q["volume"] / flesh - 1, "unlabelled_faces": by["0"],
               "faces_by_label": by, "asymmetry": r["asymmetry"], "seconds": r["seconds"],
               "symmetric": info.tmirror is not None, "symmetry": r.get("symmetry")}
        rows.append(row)
        am = r["asymmetry"]["all_nodes"]
        chk = core.mesh_checks(TT)
        exact = info.tmirror is not None and bool((TV[info.tmirror] == TV * [1, 1, -1]).all())
        snap = r.get("symmetry", {}).get("cap_snap_max_m", float("nan")) * 1000
        print(f"{'yes' if info.tmirror is not None else 'no':>4} "
              f"{e:7.1f} {eps:7.0e} {it:4d} {wall:7.1f} {cpu:7.1f} {q['n_tets']:8d} {q['n_nodes']:7d} "
              f"{q['n_inverted']:4d} {q['min_dihedral_deg']['min']:7.2f} {q['min_dihedral_deg']['p1']:6.2f} "
              f"{q['min_dihedral_deg']['median']:7.2f} {r['counts']['slivers_peeled']:6d} "
              f"{row['volume_rel_err']:7.4f} {by['0']:5d} {am['max_rel']:8.2e} {am['median_rel']:8.2e} "
              f"{'yes' if exact else 'no':>5} {'yes' if chk['closed'] and chk['manifold'] else 'no':>6} "
              f"{chk['nonmanifold_boundary_edges']:6d} {snap:7.2f}",
              flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
