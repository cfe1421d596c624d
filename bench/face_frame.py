"""Face-frame bench: what the orientation's face-prior fallback (tasks/target/orient/face_frame.py)
finds on each head of a development set, with its guards off, and where its floors sit.

For every case of a ``bench/devset.py`` folder: the head mesh the pipeline hands to
``orient`` (ingest -> clean -> headcut, the cached steps with the CLI's defaults), then
:func:`tasks.target.orient.face_frame.frame_from_face` with every guard disabled. Prints per case
the best axis-aligned candidate's face evidence, the final frame's, the guard figures
(left/right mirror mismatch and midline distance over the eye spacing, eye spacing over
eyes-to-mouth), whether the shape-model polish was used, and, where the truth has a
frame, the axis error (the worst of X, Y, Z, as bench/frames.py) and the scale over the
truth's. Then the range of each figure for humanoids and negatives, and what the
module's floors accept: a floor is right when every negative fails at least one guard and
the humanoids' figures clear it with a margin.

Goals: the guards accept no negative and refuse no humanoid.

Run: ``nice -n 10 .venv/bin/python bench/face_frame.py DEVSET [--cache DIR] [--only NAME ...]``;
writes ``--out`` (JSON) when given. Records bench/results/face_frame.json / .md
(bench/harness.py); the exit code is 1 when a goal is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def head_mesh(store, root: Path, name: str, truth: dict):
    """The head mesh after headcut (the cached steps, the CLI's default parameters)."""
    from anatomorph.flows.build_model import STEPS
    from anatomorph.flows.api import resolve_params
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.target.clean.task import clean
    from anatomorph.tasks.target.headcut.task import headcut
    from anatomorph.tasks.target.ingest.task import ingest, scan_input
    from anatomorph.tasks.sources.task import pin_params, sources

    params = resolve_params("default", {}, STEPS)
    scan = scan_input(str(root / name / truth["file"]))
    with run_context(store, name, mode="direct"):
        raw = ingest(scan=scan, **params.get("ingest", {}))
        cl = clean(mesh=raw["mesh"], **params.get("clean", {}))
        models = sources(**pin_params("mediapipe"))["manifest"]
        hc = headcut(mesh=cl["mesh"], clean_maps=cl["maps"], models=models,
                     **params.get("headcut", {}))
    V, F, _ = store.load_mesh(hc["mesh"])
    return V, F


def axis_error_deg(T_t2c, T_c2t_true) -> float:
    A = np.asarray(T_t2c, np.float64)[:3, :3]
    Re = A / np.cbrt(np.linalg.det(A))
    B = np.asarray(T_c2t_true, np.float64)[:3, :3]
    Rt = (B / np.cbrt(np.linalg.det(B))).T
    return float(np.degrees(np.arccos(np.clip((Re * Rt).sum(1), -1, 1))).max())


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("devset")
    ap.add_argument("--cache", default=None, help="artifact cache")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--out", default=None, help="JSON of the per-case figures")
    a = ap.parse_args(argv)
    res = Result("face_frame").tee()
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.errors import AnatomorphError, MeshError
    from anatomorph.tasks.faceprior.models import load_models
    from anatomorph.tasks.target.orient import face_frame as ff
    from anatomorph.tasks.sources.task import sources_root

    root = Path(a.devset)
    store = Store(a.cache) if a.cache else Store()
    models = load_models(sources_root(store))
    index = json.loads((root / "index.json").read_text())
    rows = []
    print(f"{'case':<40} {'group':<9} {'cand':>5} {'final':>5} {'mirror':>6} {'midl':>5} "
          f"{'e/m':>5} {'model':>5} {'axis':>6} {'scale':>5} {'sec':>5}  guards")
    for item in index:
        name = item["name"]
        if a.only and name not in a.only:
            continue
        truth = json.loads((root / name / "truth.json").read_text())
        t0 = time.perf_counter()
        try:
            V, F = head_mesh(store, root, name, truth)
            r = ff.frame_from_face(V, F, models, min_face_score=0.0, max_mirror_rel=np.inf,
                                   max_midline_rel=np.inf, eye_mouth_range=(0.0, np.inf))
        except (AnatomorphError, MeshError) as e:
            print(f"{name:<40} {truth['group']:<9} error: {str(e)[:80]}")
            res.figures.setdefault("errors", {})[name] = str(e)
            continue
        d = r.details
        row = {"name": name, "group": truth["group"], "kind": truth["kind"],
               "candidate": d.get("best_candidate_score"), "final": d.get("face_score"),
               "mirror": d.get("mirror_rel"), "midline": d.get("midline_rel"),
               "eye_mouth": d.get("eye_mouth_ratio"),
               "model_used": bool((d.get("model_fit") or {}).get("use")),
               "axis_deg": None, "scale_rel": None, "reason": r.reason,
               "seconds": time.perf_counter() - t0}
        T = truth.get("T_canonical_to_target")
        if r.orientation is not None and T is not None:
            row["axis_deg"] = axis_error_deg(r.orientation.T_target_to_canonical, T)
            row["scale_rel"] = float(r.orientation.scale * np.cbrt(np.linalg.det(np.asarray(T)[:3, :3])))
        fails = []
        if not (row["final"] or 0) >= ff.MIN_FACE_SCORE:
            fails.append("face")
        if not (row["mirror"] if row["mirror"] is not None else np.inf) <= ff.MAX_MIRROR_REL:
            fails.append("mirror")
        if not (row["midline"] if row["midline"] is not None else np.inf) <= ff.MAX_MIDLINE_REL:
            fails.append("midline")
        em = row["eye_mouth"]
        if em is None or not (ff.EYE_MOUTH_RANGE[0] <= em <= ff.EYE_MOUTH_RANGE[1]):
            fails.append("proportions")
        if r.orientation is None:
            fails.append("no frame")
        row["fails"] = fails
        rows.append(row)
        f = lambda x, p=2: "-" if x is None or not np.isfinite(x) else f"{x:.{p}f}"  # noqa: E731
        print(f"{name:<40} {truth['group']:<9} {f(row['candidate']):>5} {f(row['final']):>5} "
              f"{f(row['mirror'], 3):>6} {f(row['midline'], 3):>5} {f(row['eye_mouth']):>5} "
              f"{'yes' if row['model_used'] else 'no':>5} {f(row['axis_deg'], 1):>6} "
              f"{f(row['scale_rel']):>5} {row['seconds']:5.1f}  "
              f"{'accepted' if not fails else 'refused: ' + ', '.join(fails)}", flush=True)
    print()
    for key in ("candidate", "final", "mirror", "midline", "eye_mouth", "axis_deg"):
        for g in ("humanoid", "negative"):
            v = [r[key] for r in rows if r["group"] == g and r[key] is not None and np.isfinite(r[key])]
            if v:
                print(f"{key:<10} {g:<9} n {len(v):>2}  min {min(v):.3f}  median {np.median(v):.3f}  max {max(v):.3f}")
                res.figures.setdefault("ranges", {}).setdefault(key, {})[g] = {
                    "n": len(v), "min": min(v), "median": float(np.median(v)), "max": max(v)}
    acc_neg = [r["name"] for r in rows if r["group"] == "negative" and not r["fails"]]
    ref_hum = [r["name"] for r in rows if r["group"] == "humanoid" and r["fails"]]
    print(f"negatives the guards accept: {len(acc_neg)} {acc_neg}")
    print(f"humanoids the guards refuse: {len(ref_hum)} {ref_hum}")
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))
    res.figures["cases"] = rows
    res.goal("negatives the guards accept", len(acc_neg), "<=", 0)
    res.goal("humanoids the guards refuse", len(ref_hum), "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
