"""Target simulation on the exported (remeshed) flesh vs on the volume-morph tets.

Usage::

    nice -n 10 .venv/bin/python bench/simulate_flesh.py OUT/<name> [OUT/<name> ...]
        [--presets smile,brow_raise] [--cache DIR]

For each model folder (made by ``anatomorph run``; resolved from the cache as
``anatomorph simulate`` does, :func:`anatomorph.flows.api.resolve_target`) the presets run twice
through the cached flow (:func:`flows.simulate.simulate_model`, canonical frame):

``flesh``   what ``anatomorph simulate`` now does: the remeshed tets (``model_tets``, the
            mesh of ``model/flesh.vtu``), the morphed muscles embedded in them by
            ``template_embed``, the neck cap from the template skin's ``is_cap``;
``volume``  the earlier wiring: the volume-morph tets (the template's tets moved by the
            3D Poisson field) with the template's embedding (fibres carried by the morph
            gradient).

Columns: tets / nodes, Newton iterations, relative residual, inverted tets, min J, neck
cap nodes, simulate step seconds; for ``smile`` the mouth-corner displacement
normalised by the outer-eye-corner distance of the rest skin (bench/consistency.py
``measure``: ``|d|/f`` left / right, ``up``, ``back``, mm), for ``brow_raise`` the median
vertical skin displacement (mm) in the bands 5-12 / 12-25 / 25-40 / 40-60 mm above each
eye (bench/consistency.py ``brow_bands``).

When ``anatomorph simulate`` refuses a folder because a step's code changed since it was
built (others edit the tree), the Refs come from the cache records of the run that made
it (:func:`outs_from_slot`, checked against the folder's report.json).

Last figures (2026-12-13 09:28-09:49 UTC, the 2-core box shared by 3-4 engineers, load
average 4-8; simulate step v3; models built with the code of that morning, ict_dev_1
rebuilt at 09:33-09:41 with the collisions step of 09:30; hm08_7002 of 09:24 through
the slot records)::

       model   kind     preset   tets  nodes vtu_nd nwt  rel res inv  min J   cap step s  smile corners / brow bands (mm)
   ict_dev_1  flesh      smile  65054  15022  15022   3 5.4e-08   0 0.765   303   44.2  |d|/f 0.0578/0.0602 up +0.0377 back +0.0342 5.25 mm
   ict_dev_1  flesh brow_raise  65054  15022  15022   5 3.0e-09   0 0.201   303   47.6  L +5.13 +4.37 +3.12 +0.62  R +5.04 +3.06 +3.01 +0.57
   ict_dev_1 volume      smile  64902  15959  15022   3 1.1e-07   0 0.674   272   35.2  |d|/f 0.0655/0.0664 up +0.0406 back +0.0396 5.87 mm
   ict_dev_1 volume brow_raise  64902  15959  15022   5 1.6e-09   0 0.304   272   31.1  L +3.84 +2.70 +2.61 +0.48  R +3.96 +2.50 +2.63 +0.48
   hm08_7002  flesh      smile  52696  12713  12713   3 4.7e-08   0 0.645   291   41.8  |d|/f 0.0691/0.0657 up +0.0417 back +0.0367 5.24 mm
   hm08_7002  flesh brow_raise  52696  12713  12713   5 1.1e-10   0 0.321   291   35.0  L +5.09 +4.37 +3.30 +0.57  R +5.53 +5.47 +3.89 +0.82
   hm08_7002 volume      smile  64902  15959  12713   4 3.3e-09   0 0.685   272   23.1  |d|/f 0.0740/0.0747 up +0.0464 back +0.0391 5.78 mm
   hm08_7002 volume brow_raise  64902  15959  12713   5 1.5e-10   0 0.079   272   53.1  L +4.86 +4.21 +3.43 +0.59  R +4.46 +3.87 +3.42 +0.59

hm08_7002 rebuilt at 09:42-09:49 (collisions of 09:30, 51,834 flesh tets; 09:52-09:55,
load ~4)::

   hm08_7002  flesh      smile  51834  12497  12497   3 1.7e-07   0 0.733   288   10.2  |d|/f 0.0709/0.0733 up +0.0454 back +0.0379 5.61 mm
   hm08_7002  flesh brow_raise  51834  12497  12497   4 8.1e-07   0 0.408   288    7.4  L +5.36 +4.66 +3.82 +0.84  R +4.68 +5.11 +3.34 +0.58

(ict_dev_1 before its rebuild, 65,162 flesh tets: flesh smile 0.0574/0.0604, brow_raise
L +5.96 +3.82 +3.01 +0.67.) The flesh figures move by up to ~8 % between two remeshes
of the same head (hm08_7002 smile mean 0.0674 -> 0.0721). The ``volume`` rows reproduce bench/consistency.py's v2
figures exactly. On the exported flesh smile moves the corners up and back 2-12 % less
than on the volume-morph tets (hm08_7002 corners in mm, canonical: flesh L (-2.84, +3.38,
-3.06) R (-2.87, +3.11, +2.87), volume L (-2.99, +3.60, -3.34) R (-3.10, +3.61, +3.32)),
with a 2-5 % left/right difference (the remeshed tets are not mirror symmetric; the left
corner vertex of ict_dev_1 (first build) is bound 1.3 mm from its face, the right 0.6 mm; skin binding
p99 2.9 mm / max 6.4 mm, ~60 % of the > 1 mm ones in the ear boxes, the rest at the lips
and eyelids, against 0.45 / 1.2 mm on the template tets); every brow band rises, the
lower ones more than on the volume-morph tets; min J is higher on hm08_7002's brow_raise
(0.32-0.41 vs 0.079). The two targets' mean smile |d|/face differ by 15.6 % (first
hm08_7002 remesh) or 22.2 % (rebuilt) on the flesh (ict_dev_1 0.0590 vs 0.0674 / 0.0721)
and 12.7 % on the volume-morph tets (0.0660 vs 0.0744).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def refs_of(outs: dict) -> dict:
    flesh = {"tets_npz": outs["model_tets"], "muscles": outs["model_muscles"],
             "skin": outs["surface_canonical"], "joint": outs["model_joint"],
             "cap_skin": outs["template_skin"]}
    volume = {"tets_npz": outs["volume"], "muscles": outs["model_muscles"], "skin": outs["surface_canonical"],
              "joint": outs["model_joint"], "embed": outs["embed"], "embed_report": outs["embed_report"]}
    return {"flesh": flesh, "volume": volume}


#: outs name -> (step, output) of flows/build_model.py (for :func:`outs_from_slot`)
WIRING = {"model_tets": ("remesh", "tets_npz"), "model_muscles": ("volume_morph", "muscles"),
          "surface_canonical": ("surface_morph", "skin"), "model_joint": ("volume_morph", "joint"),
          "template_skin": ("template_bones", "skin"), "volume": ("volume_morph", "tets_npz"),
          "embed": ("template_embed", "embed"), "embed_report": ("template_embed", "report")}


def outs_from_slot(store, folder: Path) -> dict:
    """The Refs of the run that made ``folder`` from the cache records its slot remembers
    (when ``anatomorph simulate`` refuses the folder because another engineer changed a
    step's code since it was built), checked against the folder's report.json."""
    from anatomorph.tasks.steps import Step, _slot_path

    rec = json.loads((folder / "run.json").read_text())
    slot = json.loads(_slot_path(store, rec["name"]).read_bytes())
    seen = {s["step"]: s["outputs"] for s in json.loads((folder / "report.json").read_text())["steps"]}
    outs = {}
    for name, (stp, key) in WIRING.items():
        r = store.read_record(Step.key_of(slot[stp]))
        ref = r["outputs"][key]
        if stp in seen and seen[stp].get(key) != str(ref):
            raise RuntimeError(f"slot {rec['name']}: {stp}.{key} is {ref}, the folder's run made "
                               f"{seen[stp].get(key)} (another run of that name since)")
        outs[name] = ref
    return outs


def one_model(folder: Path, presets, cache=None) -> list[dict]:
    import meshio

    from bench.consistency import brow_bands, measure, template_vids
    from anatomorph.flows.api import resolve_target
    from anatomorph.flows.simulate import simulate_model
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.errors import AnatomorphError

    try:
        store, outs, rec = resolve_target(folder, cache)
    except AnatomorphError as e:
        if "not complete in the cache" not in str(e):
            raise
        store = Store(cache) if cache else Store()
        outs = outs_from_slot(store, folder)
        print(f"  {folder}: {e}; using the records of the run that made it", flush=True)
    _, vids = template_vids(store)
    V0 = store.load_mesh(outs["surface_canonical"])[0]
    n_flesh = len(meshio.read(folder / "model" / "flesh.vtu").points)
    rows = []
    for kind, refs in refs_of(outs).items():
        for p in presets:
            t0 = time.perf_counter()
            res = simulate_model(store, refs, p, mode="direct")
            wall = time.perf_counter() - t0
            rep = store.load_json(res["report"])
            V1 = store.load_mesh(res["skin"])[0]
            row = dict(model=folder.name, kind=kind, preset=p, tets=rep["n_tets"], nodes=rep["n_nodes"],
                       flesh_vtu_nodes=n_flesh, newton=rep["newton_iterations"], res=rep["rel_residual"],
                       converged=rep["converged"], inv=rep["n_inverted"], min_J=rep["min_J"],
                       cap=rep.get("neck_cap_nodes"), step_s=rep["seconds"].get("total"), wall_s=wall,
                       max_mm=rep["skin_max_displacement_mm"])
            if p == "smile":
                m = measure(V0, V1, vids)
                row.update(nL=m["nL"], nR=m["nR"], up=m["up"], back=m["back"], mm=m["mm"])
            if p == "brow_raise":
                row["bands"] = brow_bands(V0, V1, vids)
            rows.append(row)
            print(fmt(row), flush=True)
    return rows


def fmt(r: dict) -> str:
    s = (f"{r['model']:>12} {r['kind']:>6} {r['preset']:>10} {r['tets']:>6} {r['nodes']:>6} "
         f"{r['flesh_vtu_nodes']:>6} {r['newton']:>3} {r['res']:.1e} {r['inv']:>3} {r['min_J']:.3f} "
         f"{r['cap'] if r['cap'] is not None else '-':>5} {r['step_s']:>6.1f}")
    if "nL" in r:
        s += f"  |d|/f {r['nL']:.4f}/{r['nR']:.4f} up {r['up']:+.4f} back {r['back']:+.4f} {r['mm']:.2f} mm"
    if "bands" in r:
        b = r["bands"]
        s += ("  L " + " ".join(f"{b[k]:+.2f}" for k in b if k.startswith("l"))
              + "  R " + " ".join(f"{b[k]:+.2f}" for k in b if k.startswith("r")))
    return s


HEADER = ("       model   kind     preset   tets  nodes vtu_nd nwt  rel res inv  min J   cap "
          "step s  smile corners / brow bands (mm)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--presets", default="smile,brow_raise")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--json", default=None, help="write the rows to this JSON file")
    a = ap.parse_args(argv)
    print(HEADER, flush=True)
    rows = []
    for f in a.folders:
        rows += one_model(Path(f), a.presets.split(","), a.cache)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
