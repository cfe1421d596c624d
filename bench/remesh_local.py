"""The remesh step's two strategies on the same recorded inputs: ``local`` (repair the
morphed tets, keep the rest: tasks/target/remesh/local.py) against ``whole`` (fTetWild on
the whole flesh), seconds and the guarantees of each result.

The inputs are the ones a run recorded: every ``remesh`` step record in the store
(``--cache``) whose input objects are there, one per distinct input set (run
``anatomorph demo --template coarse --cache DIR`` and ``anatomorph run HEAD.ply --template
coarse --cache DIR`` first). Each is run by the step function itself, bypassing the cache
(a fresh :class:`tasks.steps.StepContext`), once per strategy and ears setting:
``ears`` as recorded (with ears / horns the local strategy falls back to the whole path at
once, so that run stands for the whole path) and without them (the record's ``ears`` input dropped: the flesh is the morphed
template's alone, which the local strategy can keep). ``local`` runs twice, to check the
same bytes come out. Per run it prints the seconds, the path that ran and why, and the
result's tets, inverted tets, minimum dihedral angle, tets under 5 deg, lid / lip gaps
bridged, boundary faces on no surface, tets kept bit for bit (local).

Run: ``nice -n 5 .venv/bin/python bench/remesh_local.py --cache DIR [--no-ears]
[--skip-whole] [--only PREFIX ...]``. Records bench/results/remesh_local.json / .md (bench/harness.py).
Goals: every result has 0 inverted tets, min dihedral >= 5 deg and 0 gaps bridged; every
local run that was accepted is byte-identical over its two runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

#: the kind and extension of each input of the step (the record keeps only digests)
KINDS = {"tets_npz": ("arrays", ".npz"), "morphed_skin": ("mesh", ".ply"),
         "cranium": ("mesh", ".ply"), "jaw": ("mesh", ".ply"), "joint": ("json", ".json"),
         "embed": ("arrays", ".npz"), "muscles": ("json", ".json"), "ears": ("arrays", ".npz"),
         "parts": ("arrays", ".npz"), "template_skin": ("mesh", ".ply"),
         "template_landmarks": ("json", ".json")}


def records(cache: Path) -> list[dict]:
    """One remesh record per distinct input set whose inputs are all in the store."""
    from anatomorph.tasks.store import Ref, Store

    store = Store(str(cache))
    seen, out = set(), []
    recs = []
    for p in sorted((cache / "steps").glob("*/*.json")):
        try:
            rec = json.loads(p.read_text())
        except ValueError:
            continue
        if rec.get("step") == "remesh":
            recs.append((p, rec))
    # of the records that differ only in their ears, the one of a whole-path run (its
    # seconds are the recorded whole remesh's) with its ears input comes first
    def first(x):
        c = x[1]["components"]
        return (c["params"].get("strategy") == "local", "ears" not in c["inputs"])

    for p, rec in sorted(recs, key=first):
        ins = rec["components"]["inputs"]
        key = json.dumps({k: v for k, v in ins.items() if k != "ears"}, sort_keys=True)
        refs = {k: Ref(KINDS[k][0], d, KINDS[k][1]) for k, d in ins.items()}
        if key in seen or not all(store.verify(r) for r in refs.values()):
            continue
        seen.add(key)
        out.append({"record": p, "inputs": refs, "params": rec["components"]["params"],
                    "recorded_s": rec.get("seconds"),
                    "recorded_strategy": rec["components"]["params"].get("strategy") or "whole"})
    return out


def run(store, r: dict, *, strategy: str, ears: bool) -> dict:
    """The step function on a record's inputs: seconds, path, quality, digests."""
    from anatomorph.tasks import tetmesh
    from anatomorph.tasks.steps import StepContext
    from anatomorph.tasks.target.remesh.task import remesh

    ins = dict(r["inputs"])
    if not ears:
        ins.pop("ears", None)
    params = dict(r["params"], strategy=strategy)
    t0 = time.perf_counter()
    out = remesh.fn(StepContext(remesh, store), **ins, **params)
    sec = time.perf_counter() - t0
    rep = store.load_json(out["report"])
    A = store.load_arrays(out["tets_npz"])
    q = tetmesh.quality(A["TV"], A["TT"])
    st = rep["strategy"]
    g = rep.get("gaps") or {}
    return {"strategy": strategy, "ears": ears, "seconds": round(sec, 1), "ran": st["ran"],
            "fallback_reason": st["fallback_reason"], "n_tets": q["n_tets"],
            "n_inverted": q["n_inverted"], "min_dihedral_deg": round(q["min_dihedral_deg"]["min"], 2),
            "n_below_5deg": q["n_below_5deg"], "gaps_bridged": g.get("bridged"),
            "gap_probes": g.get("probes"),
            "unlabelled_faces": int((A["bface_label"] == 0).sum()),
            "tets_kept_unchanged": rep.get("tets_kept_unchanged"),
            "digests": {k: v.digest for k, v in sorted(out.items()) if k != "report"}}


def main(argv=None) -> int:
    from harness import Result
    from anatomorph.tasks.store import Store

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=os.environ.get("ANATOMORPH_CACHE", str(ROOT / "cache")))
    ap.add_argument("--no-ears", action="store_true", help="only the runs without the ears input (the default: both)")
    ap.add_argument("--skip-whole", action="store_true", help="no whole-path runs (the record's "
                    "own seconds stand for them)")
    ap.add_argument("--only", nargs="*", default=None, metavar="PREFIX",
                    help="only the records whose file name starts with one of these")
    a = ap.parse_args(argv)
    res = Result("remesh_local").tee()
    store = Store(a.cache)
    recs = [r for r in records(Path(a.cache))
            if a.only is None or any(r["record"].stem.startswith(p) for p in a.only)]
    if not recs:
        print(f"no remesh record with its inputs in {a.cache}: run `anatomorph demo --cache {a.cache}` first")
        res.goal("inputs found", 0, ">=", 1)
        return res.publish()
    rows = []
    hdr = (f"{'record':>8} {'ears':>4} {'asked':>5} {'ran':>5} {'s':>6} {'tets':>6} {'inv':>3} "
           f"{'min dih':>7} {'<5':>3} {'bridged':>9} {'unlab':>5} {'kept':>6}  why")
    print(hdr)
    for r in recs:
        for ears in ((False,) if a.no_ears or "ears" not in r["inputs"] else (True, False)):
            # with ears the local strategy falls back at once: its run is the whole path's
            for strategy in ("local",) + (() if a.skip_whole or ears else ("whole",)):
                x = run(store, r, strategy=strategy, ears=ears)
                if strategy == "local" and x["ran"] == "local":
                    y = run(store, r, strategy=strategy, ears=ears)
                    x["repeat_identical"] = y["digests"] == x["digests"]
                    x["seconds_repeat"] = y["seconds"]
                x["record"] = r["record"].stem[:8]
                x["recorded_s"] = r["recorded_s"]
                x["recorded_strategy"] = r["recorded_strategy"]
                rows.append(x)
                print(f"{x['record']:>8} {'yes' if ears else 'no':>4} {strategy:>5} {x['ran']:>5} "
                      f"{x['seconds']:6.1f} {x['n_tets']:6d} {x['n_inverted']:3d} "
                      f"{x['min_dihedral_deg']:7.2f} {x['n_below_5deg']:3d} "
                      f"{'%s/%s' % (x['gaps_bridged'], x['gap_probes']):>9} {x['unlabelled_faces']:5d} "
                      f"{x['tets_kept_unchanged'] if x['tets_kept_unchanged'] is not None else '-':>6}  "
                      f"{x['fallback_reason'] or ''}", flush=True)
        print(f"{r['record'].stem[:8]}: the recorded run ({r['recorded_strategy']}, ears as "
              f"recorded) took {r['recorded_s']} s")
    res.figures = {"runs": rows}
    res.goal("inverted tets (all results)", sum(x["n_inverted"] for x in rows), "<=", 0)
    res.goal("tets under 5 deg (all results)", sum(x["n_below_5deg"] for x in rows), "<=", 0)
    res.goal("lid / lip gaps bridged (all results)", sum(x["gaps_bridged"] or 0 for x in rows), "<=", 0)
    res.goal("accepted local runs not byte-identical over two runs",
             sum(1 for x in rows if x.get("repeat_identical") is False), "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
