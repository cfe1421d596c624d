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

Records bench/results/simulate_flesh.json / .md (bench/harness.py).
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
sys.path.insert(0, str(ROOT / "bench"))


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
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--presets", default="smile,brow_raise")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--json", default=None, help="write the rows to this JSON file")
    a = ap.parse_args(argv)
    res = Result("simulate_flesh").tee()
    print(HEADER, flush=True)
    rows = []
    for f in a.folders:
        rows += one_model(Path(f), a.presets.split(","), a.cache)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1, default=float))
    res.figures["rows"] = rows
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
