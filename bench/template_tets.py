"""Flesh tets on the real template: time, tet count, quality, asymmetry per setting.

Usage::

    .venv/bin/python bench/template_tets.py [--cache /tmp/tpl/cache] \
        [--runs 16:4e-3:10,10:2e-3:40,7:2e-3:40] [--symmetric auto|true|false|both]

Each run is ``edge_mm:epsilon_rel:num_opt_iter``. The template is taken from the store
(resolve mode: never rebuilt here; build it first with ``anatomorph template build``).
Timings are wall-clock on whatever the machine is doing; the CPU column is process time
(user + sys of this process, fTetWild's threads included). ``sym``: the mirror-symmetric
mesher (the Z >= 0 half clipped, meshed by fTetWild, cap nodes snapped to Z = 0,
mirrored) or one fTetWild run on the whole domain.

Columns: dihedral angles in degrees; ``vol err`` = tet volume / (skin - cranium - jaw
volume) - 1; ``unlab`` = boundary faces on no input surface within the tolerance;
asymmetry = distance from each node's mirror image to the nearest node, as a fraction of
the head diagonal; ``exact``: ``TV[tmirror] == TV * (1, 1, -1)`` in floating point;
``closed``: no face in more than two tets and the boundary a closed, consistently oriented
surface (tetmesh.mesh_checks); ``nm edg``: boundary edges in 4+ boundary faces; ``snap``: the
largest move of a cap node onto Z = 0. Records bench/results/template_tets.json / .md
(bench/harness.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from anatomorph.tasks.steps import resolving  # noqa: E402
from anatomorph.tasks.store import Store  # noqa: E402
from anatomorph.tasks import tetmesh  # noqa: E402
from anatomorph.tasks.template.tets import core  # noqa: E402


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="/tmp/tpl/cache")
    ap.add_argument("--runs", default="16:4e-3:10,10:2e-3:40,7:2e-3:40")
    ap.add_argument("--json", default="")
    ap.add_argument("--symmetric", default="auto",
                    help="auto (default: half + mirror, the template is exactly symmetric), "
                         "true, false (one fTetWild run on the whole domain, as before), or "
                         "both (each run twice: symmetric, then whole)")
    a = ap.parse_args(argv)
    res = Result("template_tets").tee()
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
                                       epsilon_rel=eps, num_opt_iter=it,
                                       symmetric=sym)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = info.report
        q = r["quality"]
        by = r["counts"]["boundary_faces_by_label"]
        row = {"edge_mm": e, "epsilon_rel": eps, "num_opt_iter": it, "wall_s": wall, "cpu_s": cpu,
               "tets": q["n_tets"], "nodes": q["n_nodes"], "inverted": q["n_inverted"],
               "min_dihedral": q["min_dihedral_deg"], "peeled": r["counts"]["slivers_peeled"],
               "volume_rel_err": q["volume"] / flesh - 1, "unlabelled_faces": by["0"],
               "faces_by_label": by, "asymmetry": r["asymmetry"], "seconds": info.seconds,
               "symmetric": info.tmirror is not None, "symmetry": r.get("symmetry")}
        rows.append(row)
        am = r["asymmetry"]["all_nodes"]
        chk = tetmesh.mesh_checks(TT)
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
    res.figures = {"skin_faces": len(F), "cranium_faces": len(CF), "jaw_faces": len(JF), "head_diag_m": diag,
                   "runs": rows}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
