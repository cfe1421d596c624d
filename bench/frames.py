"""Frames bench: is the analysis of a whole input right, refused, or wrong?

Runs the per-target analysis (ingest -> clean -> headcut -> levelset -> orient ->
curvature -> landmarks: what ``anatomorph run CASE --until landmarks`` publishes) on
every case of a development set written by ``bench/devset.py`` and classifies it:

* **right**: accepted, the orientation's largest axis error (the angle between each
  recovered canonical axis and the true one, the worst of X, Y, Z) <= 10 deg, AND the
  median landmark error <= 5 mm at template scale where the truth has landmarks.
  Why these numbers: on the heads the rules were tuned on, bench/orientation.py's goal is
  <= 2 deg and it counts > 10 deg as a failure, and bench/landmarks.py's per-landmark
  medians are <= 2.5 mm (p95 mostly 2-8 mm). 10 deg / a 5 mm median are 2-5x those, so a
  result beyond them is not noise around a good fit but a wrong frame or landmarks on
  the wrong features (the failures this bench is for were 33 deg off, or 56 mm off).
  The median over the 14-18 landmarks, not the worst, so one hard landmark (an ear-hidden
  side extreme) does not decide alone.
* **refused**: the run stopped with a clear one-line error (an ``AnatomorphError``: the
  CLI's exit code 2). For a negative (not a human head) that is the right outcome.
* **wrong**: accepted but not right; for a negative, any acceptance.
* **crash**: any other exception (the CLI's exit code 1: an internal error).
* **unjudged**: accepted, no truth (statue, creature): judged by the saved picture.

Errors in mm: target-frame error x ``mm_per_unit`` of the truth (template-scale mm for
the HM08 cases, the subject's own mm for the ICT heads).

How it runs: by default in-process, the same step functions with the same wiring and
parameters as the CLI (``flows.build_model.model_steps(..., until="landmarks")`` in
direct mode, after the CLI's size preflight; the cache keys are the CLI's, so
``anatomorph run CASE --until landmarks --cache SAME`` afterwards reuses every step and
publishes the same files). ``--cli`` runs the real CLI in a subprocess per case instead
(it starts a temporary Prefect server for each: ~25 s more per case here).

Run: ``nice -n 10 .venv/bin/python bench/frames.py DEVSET --out DIR [--cli] [--only NAME ...]``
(DEVSET from ``bench/devset.py DEVSET``). Prints the per-case table, the totals per kind,
the confidences of right and wrong results with the best separating threshold, and
per-landmark errors; writes ``DIR/frames.json``, ``DIR/frames.md`` and renders of every
wrong / unjudged case to ``DIR/png/``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

AXIS_MAX_DEG = 10.0
LANDMARK_MEDIAN_MAX_MM = 5.0


# ------------------------------------------------------------------ running one case
def run_direct(path: Path, name: str, store) -> dict:
    """The CLI's ``run --until landmarks`` chain in-process; returns the published JSONs."""
    from argparse import Namespace

    from flows.build_model import STEPS, model_steps
    from flows.cli import _params
    from tasks._step import FileInput, run_context
    from tasks.ingest.task import check_size, read_scan, scan_input

    params = _params(Namespace(set=[], template="default"), STEPS)
    scan = scan_input(str(path))
    check_size(scan.path, len(read_scan(scan)[1]), **params.get("ingest", {}))
    with run_context(store, name, mode="direct"):
        out = model_steps(scan, params, {}, until="landmarks")
    V, F, _ = store.load_mesh(out["head"])
    return {"orientation": store.load_json(out["orientation"]),
            "landmarks": store.load_json(out["landmarks"]),
            "headcut": store.load_json(out["headcut_report"]), "head": (V, F)}


def run_cli(path: Path, name: str, out_dir: Path, cache: str) -> dict:
    """``anatomorph run PATH --until landmarks`` in a subprocess; exit 2 -> refused."""
    cmd = [sys.executable, "-m", "flows.cli", "run", str(path), "--until", "landmarks",
           "--out", str(out_dir), "--name", name, "--cache", cache]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if p.returncode == 2:
        from tasks.errors import AnatomorphError

        line = [l for l in p.stderr.splitlines() if "error:" in l]
        raise AnatomorphError(line[-1] if line else p.stderr.strip()[-200:])
    if p.returncode != 0:
        raise RuntimeError(f"exit {p.returncode}: {p.stderr.strip()[-300:]}")
    d = out_dir / name
    import trimesh

    m = trimesh.load(d / "head.ply", process=False)
    rep = json.loads((d / "report.json").read_text())
    return {"orientation": json.loads((d / "orientation.json").read_text()),
            "landmarks": json.loads((d / "landmarks.json").read_text()),
            "headcut": rep.get("headcut", {}),
            "head": (np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64))}


# ------------------------------------------------------------------ judging
def axis_error_deg(T_t2c_est, T_c2t_true) -> float:
    """Largest angle between the recovered and the true canonical axes (degrees)."""
    A = np.asarray(T_t2c_est, np.float64)[:3, :3]
    Re = A / np.cbrt(np.linalg.det(A))
    B = np.asarray(T_c2t_true, np.float64)[:3, :3]
    Rt = (B / np.cbrt(np.linalg.det(B))).T  # true target -> canonical rotation
    return float(np.degrees(np.arccos(np.clip((Re * Rt).sum(1), -1, 1))).max())


def judge(truth: dict, res: dict | None, err: str | None, crashed: bool) -> dict:
    """Classify one case (see the module docstring for the rule)."""
    row = {"axis_deg": None, "lm_median_mm": None, "lm_p90_mm": None, "per_landmark_mm": {},
           "confidence": None, "min_landmark_confidence": None}
    if crashed:
        return {**row, "status": "crash"}
    if err is not None:
        return {**row, "status": "refused"}
    o, L = res["orientation"], res["landmarks"]
    row["confidence"] = float(o["confidence"])
    row["min_landmark_confidence"] = float(min(L["confidence"].values()))
    if truth["group"] == "negative":
        return {**row, "status": "wrong"}
    if truth.get("T_canonical_to_target") is None:
        return {**row, "status": "unjudged"}
    row["axis_deg"] = axis_error_deg(o["T_target_to_canonical"], truth["T_canonical_to_target"])
    ok = row["axis_deg"] <= AXIS_MAX_DEG
    if truth.get("landmarks"):
        per = {k: float(np.linalg.norm(np.subtract(L["landmarks"][k], p)) * truth["mm_per_unit"])
               for k, p in truth["landmarks"].items() if k in L["landmarks"]}
        e = np.array(list(per.values()))
        row.update(per_landmark_mm=per, lm_median_mm=float(np.median(e)),
                   lm_p90_mm=float(np.percentile(e, 90)))
        ok &= row["lm_median_mm"] <= LANDMARK_MEDIAN_MAX_MM
    return {**row, "status": "right" if ok else "wrong"}


def best_threshold(rows) -> tuple[float | None, int, int]:
    """Orientation-confidence threshold t (accept iff conf >= t) that misclassifies the
    fewest judged accepted results (right below t + wrong at or above t); ties: the
    lowest t. Returns (t, misclassified, judged)."""
    pts = [(r["confidence"], r["status"] == "right") for r in rows
           if r["status"] in ("right", "wrong") and r["confidence"] is not None]
    if not pts:
        return None, 0, 0
    cands = sorted({c for c, _ in pts}) + [float("inf")]
    best = None
    for t in cands:
        mis = sum((c >= t) != ok for c, ok in pts)
        if best is None or mis < best[1]:
            best = (t, mis)
    return best[0], best[1], len(pts)


# ------------------------------------------------------------------ pictures
def render(res, truth, path: Path, title: str) -> None:
    from tasks.landmarks.preview import render_landmarks

    T = np.asarray(res["orientation"]["T_target_to_canonical"], np.float64)
    V, F = res["head"]
    Vc = V @ T[:3, :3].T + T[:3, 3]
    L = {k: np.asarray(p) @ T[:3, :3].T + T[:3, 3] for k, p in res["landmarks"]["landmarks"].items()}
    tr = None
    if truth.get("landmarks"):
        tr = {k: np.asarray(p) @ T[:3, :3].T + T[:3, 3] for k, p in truth["landmarks"].items()}
    render_landmarks(Vc, F, L, path, title=title, truth=tr, dpi=70)


# ------------------------------------------------------------------ report
def _f(x, fmt="{:.1f}"):
    return "-" if x is None else fmt.format(x)


HEAD = (f"{'case':<40} {'kind':<16} {'status':<9} {'axis':>6} {'lm_med':>6} {'lm_p90':>6} "
        f"{'conf':>5} {'lmin':>5} {'sec':>6}  note")


def line(r) -> str:
    return (f"{r['name']:<40} {r['kind']:<16} {r['status']:<9} {_f(r['axis_deg']):>6} "
            f"{_f(r['lm_median_mm']):>6} {_f(r['lm_p90_mm']):>6} {_f(r['confidence'], '{:.2f}'):>5} "
            f"{_f(r['min_landmark_confidence'], '{:.2f}'):>5} {r['seconds']:6.1f}  {r['note'][:90]}")


def summary(rows) -> list[str]:
    out = []
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    cols = ("right", "refused", "wrong", "crash", "unjudged")
    out.append(f"{'kind':<18} {'n':>3} " + " ".join(f"{c:>8}" for c in cols))
    for k in kinds:
        rs = [r for r in rows if r["kind"] == k]
        out.append(f"{k:<18} {len(rs):>3} " + " ".join(f"{sum(r['status'] == c for r in rs):>8}" for c in cols))
    for g in ("humanoid", "negative"):
        rs = [r for r in rows if r["group"] == g]
        out.append(f"{'ALL ' + g:<18} {len(rs):>3} " + " ".join(f"{sum(r['status'] == c for r in rs):>8}" for c in cols))
    hum = [r for r in rows if r["group"] == "humanoid" and r["status"] != "unjudged"]
    if hum:
        n = sum(r["status"] == "right" for r in hum)
        out.append(f"right: {n}/{len(hum)} = {100 * n / len(hum):.0f} % of the humanoids with truth "
                   f"({sum(r['status'] == 'unjudged' for r in rows)} unjudged: no truth, see the renders)")
    for st in ("right", "wrong"):
        cs = sorted((r["confidence"], r["name"]) for r in rows if r["status"] == st and r["confidence"] is not None)
        out.append(f"orientation confidence of {st} ({len(cs)}): " + ", ".join(f"{c:.2f} {n}" for c, n in cs))
    t, mis, n = best_threshold(rows)
    if t is not None:
        out.append(f"best separating orientation-confidence threshold: accept iff conf >= {t:.3f}: "
                   f"{mis} of {n} judged accepted results misclassified (right below it + wrong above)")
    tl, misl, nl = best_threshold([{**r, "confidence": r["min_landmark_confidence"]} for r in rows])
    if tl is not None:
        out.append(f"(the same on the min landmark confidence: >= {tl:.3f}, {misl} of {nl} misclassified)")
    return out


def landmark_table(rows) -> list[str]:
    def stats(sel):
        per: dict[str, list] = {}
        for r in sel:
            for k, e in r["per_landmark_mm"].items():
                per.setdefault(k, []).append(e)
        return per

    a = stats([r for r in rows if r["per_landmark_mm"]])
    b = stats([r for r in rows if r["per_landmark_mm"] and r["kind"] == "real_head"])
    out = [f"{'landmark':<20} {'all: n':>6} {'median':>7} {'p90':>7}   {'ICT: n':>6} {'median':>7} {'p90':>7}"]
    for k in sorted(a):
        ea, eb = np.array(a[k]), np.array(b.get(k, []))
        sb = (f"{len(eb):>6} {np.median(eb):7.2f} {np.percentile(eb, 90):7.2f}" if len(eb)
              else f"{0:>6} {'-':>7} {'-':>7}")
        out.append(f"{k:<20} {len(ea):>6} {np.median(ea):7.2f} {np.percentile(ea, 90):7.2f}   {sb}")
    out.append("(mm; accepted cases with truth landmarks, right and wrong alike)")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("devset", help="folder written by bench/devset.py")
    ap.add_argument("--out", required=True, help="folder for frames.json / frames.md / png/")
    ap.add_argument("--cli", action="store_true", help="run the real CLI per case (slower)")
    ap.add_argument("--cache", default=os.environ.get("ANATOMORPH_CACHE"), help="artifact cache")
    ap.add_argument("--only", nargs="*", default=None, help="case names")
    ap.add_argument("--png-all", action="store_true", help="render every accepted case")
    a = ap.parse_args(argv)
    from tasks._store import Store
    from tasks.errors import AnatomorphError

    root, out = Path(a.devset), Path(a.out)
    (out / "png").mkdir(parents=True, exist_ok=True)
    index = json.loads((root / "index.json").read_text())
    store = Store(a.cache) if a.cache else Store()
    print(f"cache {store.root}; {'CLI' if a.cli else 'direct'} mode; "
          f"rule: right = axis <= {AXIS_MAX_DEG:g} deg and landmark median <= {LANDMARK_MEDIAN_MAX_MM:g} mm")
    print(HEAD, flush=True)
    rows = []
    t_all = time.perf_counter()
    for item in index:
        name = item["name"]
        if a.only and name not in a.only:
            continue
        truth = json.loads((root / name / "truth.json").read_text())
        path = root / name / truth["file"]
        t0 = time.perf_counter()
        res = err = None
        crashed = False
        try:
            res = (run_cli(path, name, out / "runs", str(store.root)) if a.cli
                   else run_direct(path, name, store))
        except AnatomorphError as e:
            err = str(e)
        except Exception as e:  # noqa: BLE001 - an internal error is a result here
            err, crashed = f"{type(e).__name__}: {e}", True
            traceback.print_exc(limit=3)
        sec = time.perf_counter() - t0
        r = {"name": name, "kind": truth["kind"], "group": truth["group"], "judge": truth["judge"],
             "seconds": sec, "error": err, **judge(truth, res, err, crashed)}
        r["note"] = err or (res["headcut"].get("description", "") if res else "")
        if res is not None and (r["status"] in ("wrong", "unjudged") or a.png_all):
            png = out / "png" / f"{name}.png"
            try:
                render(res, truth, png, f"{name} [{r['status']}]")
                r["png"] = str(png)
            except Exception as e:  # noqa: BLE001
                print(f"  (render failed: {e})")
        rows.append(r)
        print(line(r), flush=True)
    wall = time.perf_counter() - t_all
    text = ["", *summary(rows), "", *landmark_table(rows), "",
            f"wall time {wall:.0f} s for {len(rows)} cases ({'CLI' if a.cli else 'direct'} mode)"]
    print("\n".join(text))
    (out / "frames.json").write_text(json.dumps({"rule": {"axis_max_deg": AXIS_MAX_DEG,
                                                          "landmark_median_max_mm": LANDMARK_MEDIAN_MAX_MM},
                                                 "wall_seconds": wall, "cases": rows}, indent=1))
    md = ["# frames bench", "", f"rule: right = axis error <= {AXIS_MAX_DEG:g} deg and landmark median "
          f"<= {LANDMARK_MEDIAN_MAX_MM:g} mm", "", "```", HEAD, *[line(r) for r in rows], *text, "```"]
    (out / "frames.md").write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
