"""Every preset on finished models, with and without contact: self-intersecting skin
triangles, skin vertices inside the teeth or the eyeballs, Newton iterations, seconds.

Usage::

    nice -n 5 .venv/bin/python bench/expressions.py --cache CACHE MODEL_DIR [MODEL_DIR ...] \
        [--presets smile,jaw_open] [--contact both|on|off]

``MODEL_DIR`` is an ``out/<name>`` folder of a complete run whose steps are in ``CACHE``
(``anatomorph demo --template coarse --cache CACHE``, ``anatomorph run SCAN --cache CACHE``).
Each preset is solved by the core directly (no cache, so the seconds are real: the
solve alone, one BLAS thread), on the model's exported flesh with its morphed muscles,
skin, joint and parts (the eyeballs as obstacles, the lid targets), as ``anatomorph
simulate`` does; the muscle embedding is the cached ``template_embed`` step's. Contact
(:mod:`tasks.simulation.simulate.contact`, ``--contact on``) keeps the skin off itself and
off the teeth and eyeballs.

Columns: ``self-x`` = skin triangles that cross another skin triangle
(:func:`tasks.geometry.self_intersecting_faces`, the count the model export reports);
``in parts`` = skin vertices inside a tooth or an eyeball (winding number > 1/2), with
the rest state's count alongside (what the model starts with); ``newton``, ``s`` the
solve's Newton iterations and seconds; ``pairs`` the contact pairs active at the end and
the smallest skin distance (mm).

Goals (contact on): 0 self-intersecting skin triangles in every preset of every model;
no preset adds skin vertices inside the parts beyond the rest state's; every preset's
solve <= 20 s. Records bench/results/expressions.json / .md (bench/harness.py); exit
code 1 when a goal is missed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def load_model(folder: Path, cache: str):
    """(arrays for task.run, part meshes in the canonical frame, label)."""
    from anatomorph.flows.api import _model_refs
    from anatomorph.flows.simulate import embedding
    from anatomorph.tasks.simulation.simulate import task as st
    from anatomorph.tasks.steps import run_context

    store, refs, _ = _model_refs(folder, cache)
    with run_context(store, "simulate", mode="direct"):
        emb = embedding(refs)
    A = dict(store.load_arrays(refs["tets_npz"]))
    if "cap_skin" in refs:
        _, CF, cf = store.load_mesh(refs["cap_skin"])
        A["skin_on_cap"] = st.neck_cap_nodes(A, cf["is_cap"], CF)
    E = store.load_arrays(emb["embed"])
    names = store.load_json(emb["embed_report"])["names"]
    J = store.load_json(refs["joint"])
    V, F, _ = store.load_mesh(refs["skin"])
    muscles = store.load_json(refs["muscles"])
    parts = []  # the collisions step's parts (canonical frame), as the simulate step reads them
    P = store.load_arrays(refs["parts"]) if "parts" in refs else {}
    for key in sorted(st.CONTACT_PARTS):
        if f"{key}_V" in P and f"{key}_F" in P:
            parts.append((key, P[f"{key}_V"], P[f"{key}_F"], st.CONTACT_PARTS[key]))
    return {"A": A, "E": E, "names": names, "J": J, "V": V, "F": F, "muscles": muscles, "parts": parts}


def inside_parts(Y, parts, jaw_fn) -> int:
    """Skin vertices ``Y`` inside any part (winding number > 1/2); the jaw's parts turned."""
    import numpy as np

    from anatomorph.tasks.geometry import MeshTree

    inside = np.zeros(len(Y), bool)
    for _, PV, PF, moves in parts:
        P = jaw_fn(PV) if moves else PV
        inside |= MeshTree(P, PF).winding_number(Y) > 0.5
    return int(inside.sum())


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", help="out/<name> folders of complete runs")
    ap.add_argument("--cache", required=True)
    ap.add_argument("--presets", default="")
    ap.add_argument("--contact", default="both", choices=("both", "on", "off"))
    a = ap.parse_args(argv)
    result = Result("expressions").tee()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import numpy as np

    from anatomorph.tasks.errors import MeshError
    from anatomorph.tasks.geometry import self_intersecting_faces
    from anatomorph.tasks.joint import jaw_positions
    from anatomorph.tasks.simulation.simulate import core
    from anatomorph.tasks.simulation.simulate import task as st

    modes = {"both": (False, True), "on": (True,), "off": (False,)}[a.contact]
    presets = a.presets.split(",") if a.presets else st.list_presets()
    result.figures = {"models": {}}
    on_rows = []
    for folder in a.models:
        folder = Path(folder)
        m = load_model(folder, a.cache)
        V, F = m["V"], m["F"]
        rest_in = inside_parts(V, m["parts"], lambda P: P)
        print(f"{folder}: {len(m['A']['TT'])} tets, {len(V)} skin vertices, parts "
              f"{[p[0] for p in m['parts']]}; rest: {int(self_intersecting_faces(V, F).sum())} "
              f"self-intersecting skin triangles, {rest_in} skin vertices inside parts", flush=True)
        print(f"{'preset':>12} {'contact':>7} {'self-x':>6} {'in parts':>8} {'newton':>6} {'s':>6} "
              f"{'conv':>5} {'inv':>4} {'pairs':>6} {'min d mm':>8}", flush=True)
        fig = {"rest_inside_parts": rest_in, "presets": {}}
        for p in presets:
            pr = st.load_preset(p)
            for on in modes:
                cobj = None
                if on:
                    cobj = st.make_contact(m["A"], m["E"], V, F, [(PV, PF, mv) for _, PV, PF, mv in m["parts"]])
                t0 = time.perf_counter()
                try:
                    res, Us, _, _, _ = st.run(m["A"], m["E"], m["names"], m["J"], V,
                                              activations=pr["activations"], jaw_deg=pr["jaw_deg"],
                                              tol=1e-6, max_iter=30, fix_neck=True, material=core.Material(),
                                              muscles=m["muscles"], contact=cobj,
                                              eyes=[(PV, PF) for k, PV, PF, _ in m["parts"] if k.startswith("eye")],
                                              skin_F=F)
                except MeshError as e:  # a failed solve is a row, not the end of the bench
                    sec = time.perf_counter() - t0
                    print(f"{p:>12} {'on' if on else 'off':>7} failed after {sec:.1f} s: {e}", flush=True)
                    row = {"failed": str(e), "seconds": sec, "self_intersecting": None, "inside_parts": None}
                    fig["presets"].setdefault(p, {})["contact" if on else "no_contact"] = row
                    if on:
                        on_rows.append((rest_in, row))
                    continue
                sec = time.perf_counter() - t0
                r = res.report
                Y = V + Us
                def jaw_fn(P, _deg=pr["jaw_deg"]):
                    return jaw_positions(P, m["J"], _deg)

                sx = int(self_intersecting_faces(Y, F).sum())
                nin = inside_parts(Y, m["parts"], jaw_fn)
                rc = r.get("contact", {})
                md = rc.get("final_min_distance_m")
                row = {"self_intersecting": sx, "inside_parts": nin, "newton": r["newton_iterations"],
                       "seconds": sec, "converged": r["converged"], "rel_residual": r["rel_residual"],
                       "inverted": r["n_inverted"], "active_pairs": rc.get("final_active"),
                       "min_distance_mm": None if md is None else md * 1e3}
                fig["presets"].setdefault(p, {})["contact" if on else "no_contact"] = row
                if on:
                    on_rows.append((rest_in, row))
                print(f"{p:>12} {'on' if on else 'off':>7} {sx:6d} {nin:8d} {r['newton_iterations']:6d} "
                      f"{sec:6.1f} {str(r['converged']):>5} {r['n_inverted']:4d} "
                      f"{'' if not on else rc.get('final_active', 0):>6} "
                      f"{'' if md is None else f'{md * 1e3:.3f}':>8}", flush=True)
        result.figures["models"][str(folder)] = fig
    if on_rows:
        bad = float("inf")  # a failed solve misses every goal
        result.goal("failed solves (contact)", sum("failed" in r for _, r in on_rows), "<=", 0)
        result.goal("self-intersecting skin triangles, worst preset (contact)",
                    max(bad if "failed" in r else r["self_intersecting"] for _, r in on_rows), "<=", 0)
        result.goal("skin vertices inside parts beyond the rest state's, worst preset (contact)",
                    max(bad if "failed" in r else r["inside_parts"] - ri for ri, r in on_rows), "<=", 0)
        result.goal("slowest preset solve, s (contact)", max(r["seconds"] for _, r in on_rows), "<=", 20)
    return result.publish()


if __name__ == "__main__":
    sys.exit(main())
