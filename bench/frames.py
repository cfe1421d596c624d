"""Frames bench: is the analysis of a whole input right, refused, or wrong?

Runs the per-target analysis (ingest -> clean -> headcut -> levelset -> orient ->
curvature -> landmarks: what ``anatomorph run CASE --until landmarks`` publishes) on
every case of a development set written by ``bench/devset.py`` and classifies it:

* **right**: accepted, the orientation's largest axis error (the angle between each
  recovered canonical axis and the true one, the worst of X, Y, Z) <= 10 deg, AND the
  median landmark error <= 5 mm at template scale where the truth has landmarks.
  Why these numbers: they are several times the goals of bench/orientation.py (2 deg;
  it counts > 10 deg as a failure) and bench/landmarks.py (the median landmark error), so
  a result beyond them is not noise around a good fit but a wrong frame or landmarks on
  the wrong features (the failures this bench is for are off by far more).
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
(it starts a temporary Prefect server for each).

The analysis check (``tasks.target.analysis.core.check_frame``: face evidence, margin over the
other frames, landmark agreement with the face detector) runs on every published result
(the ``head`` mesh, ``orientation["T_target_to_canonical"]``, ``landmarks["canonical"]``);
a run refused by the orientation's or the landmarks' own rules is run again with
:data:`RELAX` and, when that publishes, checked on what it published ("refused>wrong":
refused, and the relaxed result would have been wrong). The report gives the check's
confidence and parts per case, their distribution for right results, wrong results and
negatives, the threshold's count of right results refused and wrong ones let through,
whether the best other frame of a wrong result would have been right, and per landmark
the rule-vs-detector distances (what :data:`tasks.target.analysis.core.AGREE_MM` is set from).
Negatives also get their best face evidence over the 24 axis-aligned frames of the file
(what the face part says of them whatever frame an orientation gives). ``--perturb 20 30
45`` checks each right result's frame turned by those angles about the symmetry-plane
normal (synthetic wrong frames, the landmarks turned with them). Per-case pipeline
results are kept in ``DIR/cases/<name>/``; ``--check-only`` reuses them and runs only
the check (the pipeline's own cache, ``--cache``, also makes a re-run cheap).

Run: ``nice -n 10 .venv/bin/python bench/frames.py DEVSET --out DIR [--cli] [--only NAME ...]``
(DEVSET from ``bench/devset.py DEVSET``). Prints the per-case table, the totals per kind,
the confidences of right and wrong results with the best separating threshold, and
per-landmark errors; writes ``DIR/frames.json``, ``DIR/frames.md``, renders of every
wrong / unjudged case to ``DIR/png/`` and the check's picture of every checked case
(the detector's view, rule landmarks red, detector points green) to ``DIR/png/check/``.

Figures and goals (wrong = 0, negatives accepted = 0, no crash, right >= 95 % of the
judged humanoids; on the whole set only) go to bench/results/frames.json / .md
(bench/harness.py); the exit code is 1 when a goal is missed. ``--only`` runs write their
record under ``DIR/results/`` instead.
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
sys.path.insert(0, str(ROOT / "bench"))

AXIS_MAX_DEG = 10.0
LANDMARK_MEDIAN_MAX_MM = 5.0


# ------------------------------------------------------------------ running one case
def run_direct(path: Path, name: str, store, sets=()) -> dict:
    """The CLI's ``run --until landmarks`` chain in-process (``sets``: ``--set`` items);
    returns the published JSONs and the head mesh."""
    from anatomorph.flows.build_model import STEPS, model_steps
    from anatomorph.flows.api import parse_set, resolve_params
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.target.ingest.task import check_size, read_scan, scan_input

    params = resolve_params("default", parse_set(list(sets)), STEPS)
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
    cmd = [sys.executable, "-m", "anatomorph.flows.cli", "run", str(path), "--until", "landmarks",
           "--out", str(out_dir), "--name", name, "--cache", cache]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if p.returncode == 2:
        from anatomorph.tasks.errors import AnatomorphError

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
    from anatomorph.tasks.previews.landmarks import render_landmarks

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


# ------------------------------------------------------------------ per-case results on disk
def save_result(d: Path, tag: str, res: dict | None, err: str | None, crashed: bool, sec: float) -> None:
    """``d/<tag>.json`` (error, seconds, the published JSONs) and ``d/<tag>_head.npz``."""
    d.mkdir(parents=True, exist_ok=True)
    doc = {"error": err, "crashed": crashed, "seconds": sec}
    if res is not None:
        doc.update({k: res[k] for k in ("orientation", "landmarks", "headcut")})
        V, F = res["head"]
        np.savez_compressed(d / f"{tag}_head.npz", V=V, F=F)
    (d / f"{tag}.json").write_text(json.dumps(doc))


def load_result(d: Path, tag: str):
    """(res, err, crashed, seconds) saved by :func:`save_result`, or None."""
    p = d / f"{tag}.json"
    if not p.is_file():
        return None
    doc = json.loads(p.read_text())
    res = None
    if "orientation" in doc:
        z = np.load(d / f"{tag}_head.npz")
        res = {k: doc[k] for k in ("orientation", "landmarks", "headcut")}
        res["head"] = (z["V"].astype(np.float64), z["F"].astype(np.int64))
    return res, doc["error"], doc["crashed"], doc["seconds"]


# ------------------------------------------------------------------ the analysis check
#: ``--set`` items that let a run refused by the orientation's own rules go on, so the
#: check can be measured on the frame it would have published
RELAX = ("orient.min_confidence=0",)


def run_check(res: dict, truth: dict, models, png: Path | None = None) -> dict:
    """``tasks.target.analysis.core.check_frame`` on the published head, frame and landmarks.

    Besides the check's own figures: ``best_other_axis_deg`` (the axis error of the best
    other frame, when the truth has a frame: would taking it have fixed the frame?) and
    ``detector_truth_mm`` (the detector's points against the truth landmarks, both in the
    found frame, template-scale mm)."""
    from anatomorph.tasks.target.analysis import core as an

    V, F = res["head"]
    T = np.asarray(res["orientation"]["T_target_to_canonical"], np.float64)
    L = {k: np.asarray(v, np.float64) for k, v in res["landmarks"].get("rule_canonical", res["landmarks"]["canonical"]).items()}
    t0 = time.perf_counter()
    chk = an.check_frame(V, F, T, L, models)
    sec = time.perf_counter() - t0
    fin = lambda x: None if x is None or not np.isfinite(x) else float(x)  # noqa: E731
    out = {"evidence": chk.evidence, "best_other": chk.best_other,
           "best_other_name": chk.best_other_name, "scores": chk.scores,
           "median_mm": fin(chk.median_mm), "parts": chk.parts, "confidence": chk.confidence,
           "distance_mm": {k: fin(v) for k, v in chk.distance_mm.items()},
           "seconds": sec, "best_other_axis_deg": None, "found_axis_deg": None,
           "detector_truth_mm": {}}
    if truth.get("T_canonical_to_target") is not None:
        out["found_axis_deg"] = axis_error_deg(T, truth["T_canonical_to_target"])
        R = dict(an.hypotheses())[chk.best_other_name]
        A = np.eye(4)
        A[:3, :3] = R
        out["best_other_axis_deg"] = axis_error_deg(A @ T, truth["T_canonical_to_target"])
    if truth.get("landmarks"):
        from anatomorph.tasks.faceprior.core import MEDIAPIPE_INDEX

        for k, idx in MEDIAPIPE_INDEX.items():
            if k in truth["landmarks"]:
                t = np.asarray(truth["landmarks"][k], np.float64) @ T[:3, :3].T + T[:3, 3]
                out["detector_truth_mm"][k] = fin(np.linalg.norm(chk.prior.points_canonical[idx] - t) * 1000)
    if png is not None:
        from anatomorph.tasks.previews import analysis as preview

        png.parent.mkdir(parents=True, exist_ok=True)
        png.write_bytes(preview.check_png(chk.prior, L, title=f"{png.stem}: confidence {chk.confidence:.2f}"))
        out["png"] = str(png)
    return out


def run_perturbed(res: dict, truth: dict, models, degs, sign: int) -> list[dict]:
    """The check on the published frame turned by ``sign * deg`` about the canonical +Z
    (the symmetry-plane normal: the head nods), for each ``deg``; the landmarks turn with
    the frame (they stay on the same surface points), so this measures the face and margin
    parts on frames wrong by a known angle, not the agreement part."""
    from anatomorph.tasks.target.analysis import core as an
    from anatomorph.tasks.faceprior.render import axis_rotation

    V, F = res["head"]
    T = np.asarray(res["orientation"]["T_target_to_canonical"], np.float64)
    out = []
    for deg in degs:
        A = np.eye(4)
        A[:3, :3] = axis_rotation("z", sign * deg)
        L = {k: A[:3, :3] @ np.asarray(v, np.float64) for k, v in res["landmarks"].get("rule_canonical", res["landmarks"]["canonical"]).items()}
        t0 = time.perf_counter()
        chk = an.check_frame(V, F, A @ T, L, models)
        out.append({"deg": sign * deg, "confidence": chk.confidence, "parts": chk.parts,
                    "evidence": chk.evidence, "best_other": chk.best_other,
                    "best_other_name": chk.best_other_name, "scores": chk.scores,
                    "median_mm": None if not np.isfinite(chk.median_mm) else chk.median_mm,
                    "axis_deg": (axis_error_deg(A @ T, truth["T_canonical_to_target"])
                                 if truth.get("T_canonical_to_target") is not None else None),
                    "seconds": time.perf_counter() - t0})
    return out


def perturbed_table(rows) -> list[str]:
    """Check confidence of right results' frames turned by a known angle (synthetic wrong frames)."""
    by: dict[int, list] = {}
    for r in rows:
        for q in r.get("perturbed", []):
            by.setdefault(abs(q["deg"]), []).append((q["confidence"], r["name"], q))
    out = [f"{'turned':>6} {'n':>3} {'conf min':>8} {'median':>7} {'max':>6}  {'face min':>8} "
           f"{'margin max':>10}  highest"]
    for deg in sorted(by):
        v = sorted(by[deg], key=lambda x: x[0])
        c = np.array([x[0] for x in v])
        out.append(f"{deg:>6} {len(v):>3} {c.min():8.2f} {np.median(c):7.2f} {c.max():6.2f}  "
                   f"{min(x[2]['parts']['face'] for x in v):8.2f} "
                   f"{max(x[2]['parts']['margin'] for x in v):10.2f}  "
                   + ", ".join(f"{x[0]:.2f} {x[1]}" for x in v[-3:]))
    return out


def axis_frames() -> list[np.ndarray]:
    """The 24 rotations that map the coordinate axes onto coordinate axes."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def negative_evidence(path: Path, models) -> dict:
    """Best face evidence of a mesh in the 24 axis-aligned frames of its own file (centred):
    what the face part would say of a negative whatever frame an orientation gave it."""
    from anatomorph.tasks.faceprior.core import face_prior
    from anatomorph.tasks.target.ingest.task import read_scan, scan_input

    V, F = read_scan(scan_input(str(path)))[:2]
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    c = 0.5 * (V.min(0) + V.max(0))
    best = (-1.0, -1)
    t0 = time.perf_counter()
    for i, R in enumerate(axis_frames()):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ c
        sc = face_prior(V, F, T, models).score
        best = max(best, (sc, i))
    return {"max": best[0], "frame": best[1], "seconds": time.perf_counter() - t0}


def check_class(r) -> str | None:
    """Which population a checked case belongs to: ``right`` / ``wrong`` (humanoids, the
    published result or, for a refused run, the result the relaxed run would have
    published), ``negative`` (not a humanoid head: any result is wrong), ``unjudged``."""
    c = r.get("check")
    if c is None:
        return None
    st = r["status"] if r["status"] not in ("refused", "crash") else r.get("relaxed_status")
    if r["group"] == "negative":
        return "negative"
    return st if st in ("right", "wrong", "unjudged") else None


CHECK_HEAD = (f"{'case':<40} {'kind':<16} {'status':<16} {'conf':>5} {'face':>5} {'margin':>6} "
              f"{'agree':>5} {'evid':>5} {'other':>5} {'med_mm':>6} {'flag':>4} {'sec':>5}  best other frame")


def flagged(c) -> list[str]:
    """Landmarks whose rule-detector distance exceeds AGREE_MM (or has no detector point)."""
    from anatomorph.tasks.target.analysis.core import AGREE_MM

    return [k for k, d in c["distance_mm"].items() if d is None or d > AGREE_MM[k]]


def check_line(r) -> str:
    c = r["check"]
    st = r["status"] if r["status"] not in ("refused", "crash") else f"{r['status']}>{r.get('relaxed_status')}"
    p = c["parts"]
    return (f"{r['name']:<40} {r['kind']:<16} {st:<16} {c['confidence']:5.2f} {p['face']:5.2f} "
            f"{p['margin']:6.2f} {p['agreement']:5.2f} {c['evidence']:5.2f} {c['best_other']:5.2f} "
            f"{_f(c['median_mm']):>6} {len(flagged(c)):>4} {c['seconds']:5.1f}  {c['best_other_name']}"
            + (f" ({c['best_other_axis_deg']:.0f} deg off)" if c["best_other_axis_deg"] is not None else ""))


def threshold_table(rows, threshold: float) -> list[str]:
    """The separation of the check confidence: right vs wrong vs negatives."""
    pop: dict[str, list] = {"right": [], "wrong": [], "negative": [], "unjudged": []}
    for r in rows:
        k = check_class(r)
        if k:
            pop[k].append((r["check"]["confidence"], r["name"]))
    out = []
    for k, v in pop.items():
        v.sort()
        a = np.array([c for c, _ in v])
        stats = (f"min {a.min():.3f} / median {np.median(a):.3f} / max {a.max():.3f}" if len(a) else "-")
        out.append(f"{k:<9} ({len(v):>2}): {stats}")
        out.append("    " + ", ".join(f"{c:.2f} {n}" for c, n in v))
    good = [c for c, _ in pop["right"]]
    bad = [c for c, _ in pop["wrong"] + pop["negative"]]
    if good and bad:
        lo, hi = min(good), max(bad)
        out.append(f"smallest right {lo:.3f}, largest wrong or negative {hi:.3f}: "
                   + (f"gap {lo - hi:.3f}" if lo > hi else f"overlap {hi - lo:.3f}"))
    turned: dict[int, list] = {}
    for r in rows:
        for q in r.get("perturbed", []):
            turned.setdefault(abs(int(round(q["deg"]))), []).append(q["confidence"])
    out.append(f"{'threshold':>9} {'right refused':>14} {'wrong accepted':>15} {'negative accepted':>18}"
               + "".join(f" {f'turned {d} accepted':>18}" for d in sorted(turned)))
    ts = sorted({round(x, 2) for x in np.arange(0.1, 0.951, 0.05)} | {threshold})
    for t in ts:
        out.append(f"{t:>9.2f} {sum(c < t for c in good):>8} / {len(good):<3} "
                   f"{sum(c >= t for c, _ in pop['wrong']):>9} / {len(pop['wrong']):<3} "
                   f"{sum(c >= t for c, _ in pop['negative']):>12} / {len(pop['negative']):<3}"
                   + "".join(f" {sum(c >= t for c in turned[d]):>12} / {len(turned[d]):<3}" for d in sorted(turned))
                   + ("   <- THRESHOLD (tasks/target/analysis/task.py)" if t == threshold else ""))
    return out


def wrong_table(rows) -> list[str]:
    """For each wrong (or negative) result: would the best other frame have been right?"""
    out = [f"{'case':<40} {'class':<9} {'evid':>5} {'other':>5} {'other>evid':>10} {'found axis':>10} "
           f"{'other axis':>10}  best other frame"]
    for r in rows:
        k = check_class(r)
        if k not in ("wrong", "negative"):
            continue
        c = r["check"]
        out.append(f"{r['name']:<40} {k:<9} {c['evidence']:5.2f} {c['best_other']:5.2f} "
                   f"{str(c['best_other'] > c['evidence']):>10} {_f(c['found_axis_deg']):>10} "
                   f"{_f(c['best_other_axis_deg']):>10}  {c['best_other_name']}")
    return out


#: a rule landmark is "good" within this distance of the truth, "bad" (on another feature)
#: beyond LANDMARK_BAD_MM: bench/landmarks.py's per-landmark p95 are mostly 2-8 mm
LANDMARK_GOOD_MM = 6.0
LANDMARK_BAD_MM = 10.0


def agreement_table(rows) -> list[str]:
    """Per landmark: the check's rule-vs-detector distance on the good and the bad rule
    landmarks (against the truth) of every result whose frame is right, how many of each
    :data:`tasks.target.analysis.core.AGREE_MM` flags, and the detector's own error."""
    from anatomorph.tasks.target.analysis.core import AGREE_MM

    sel = [r for r in rows if r.get("check") and r["per_landmark_mm"]
           and r["check"]["found_axis_deg"] is not None and r["check"]["found_axis_deg"] <= AXIS_MAX_DEG]
    out = [f"{len(sel)} results with a right frame and truth landmarks; good: rule within "
           f"{LANDMARK_GOOD_MM:g} mm of the truth, bad: beyond {LANDMARK_BAD_MM:g} mm", "",
           f"{'landmark':<20} {'AGREE_MM':>8} | {'good n':>6} {'p90':>5} {'p95':>5} {'max':>5} "
           f"{'flagged':>7} | {'bad n':>5} {'min':>5} {'flagged':>7} | {'det-truth med':>13} {'p95':>5}"]
    for k in AGREE_MM:
        good, bad, det = [], [], []
        for r in sel:
            rt, rd = r["per_landmark_mm"].get(k), r["check"]["distance_mm"].get(k)
            dt = r["check"]["detector_truth_mm"].get(k)
            if dt is not None:
                det.append(dt)
            if rt is None or rd is None:
                continue
            if rt <= LANDMARK_GOOD_MM:
                good.append(rd)
            elif rt > LANDMARK_BAD_MM:
                bad.append(rd)
        g, b, e = np.array(good), np.array(bad), np.array(det)
        if not len(g):
            continue
        out.append(f"{k:<20} {AGREE_MM[k]:8.1f} | {len(g):>6} {np.percentile(g, 90):5.1f} "
                   f"{np.percentile(g, 95):5.1f} {g.max():5.1f} {int((g > AGREE_MM[k]).sum()):>7} | "
                   f"{len(b):>5} " + (f"{b.min():5.1f} {int((b > AGREE_MM[k]).sum()):>7}" if len(b)
                                      else f"{'-':>5} {'-':>7}")
                   + f" | {np.median(e):13.1f} {np.percentile(e, 95):5.1f}")
    med = np.array([r["check"]["median_mm"] for r in rows if check_class(r) == "right"
                    and r["check"]["median_mm"] is not None])
    if len(med):
        out.append(f"median rule-detector distance per right result: min {med.min():.2f} / median "
                   f"{np.median(med):.2f} / p95 {np.percentile(med, 95):.2f} / max {med.max():.2f} mm")
    bad = sorted((r["check"]["median_mm"], r["name"]) for r in rows
                 if check_class(r) in ("wrong", "negative") and r["check"]["median_mm"] is not None)
    if bad:
        out.append("... per wrong or negative result: " + ", ".join(f"{m:.1f} {n}" for m, n in bad))
    out.append("(template-scale mm; rule-detector: the check's distance_mm; det-truth: the "
               "detector's point against the truth landmark)")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("devset", help="folder written by bench/devset.py")
    ap.add_argument("--out", required=True, help="folder for frames.json / frames.md / png/")
    ap.add_argument("--cli", action="store_true", help="run the real CLI per case (slower)")
    ap.add_argument("--cache", default=os.environ.get("ANATOMORPH_CACHE"), help="artifact cache")
    ap.add_argument("--only", nargs="*", default=None, help="case names")
    ap.add_argument("--png-all", action="store_true", help="render every accepted case")
    ap.add_argument("--no-check", action="store_true", help="skip the analysis check")
    ap.add_argument("--check-only", action="store_true",
                    help="reuse the pipeline results saved in OUT/cases/ by an earlier run; "
                         "run only the check")
    ap.add_argument("--perturb", nargs="*", type=float, default=[],
                    help="also check each right result's frame turned by these angles (deg) "
                         "about the symmetry-plane normal (synthetic wrong frames)")
    ap.add_argument("--no-negative-frames", action="store_true",
                    help="skip the face evidence of negatives in their 24 axis-aligned frames")
    ap.add_argument("--no-relax", action="store_true",
                    help="do not re-run refused cases with " + " ".join(RELAX))
    a = ap.parse_args(argv)
    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.analysis.task import THRESHOLD
    from anatomorph.tasks.errors import AnatomorphError

    root, out = Path(a.devset), Path(a.out)
    (out / "png").mkdir(parents=True, exist_ok=True)
    index = json.loads((root / "index.json").read_text())
    store = Store(a.cache) if a.cache else Store()
    models = None
    if not a.no_check:
        from anatomorph.tasks.faceprior.models import load_models
        from anatomorph.tasks.sources.task import sources_root

        models = load_models(sources_root(store))
    print(f"cache {store.root}; {'CLI' if a.cli else 'direct'} mode; "
          f"rule: right = axis <= {AXIS_MAX_DEG:g} deg and landmark median <= {LANDMARK_MEDIAN_MAX_MM:g} mm")
    print(HEAD, flush=True)

    def pipeline(name, path, sets=()):
        t0 = time.perf_counter()
        res = err = None
        crashed = False
        try:
            if a.cli:
                if sets:
                    raise RuntimeError("--cli: no relaxed re-run")
                res = run_cli(path, name, out / "runs", str(store.root))
            else:
                res = run_direct(path, name, store, sets)
        except AnatomorphError as e:
            err = str(e)
        except Exception as e:  # noqa: BLE001 - an internal error is a result here
            err, crashed = f"{type(e).__name__}: {e}", True
            traceback.print_exc(limit=3)
        return res, err, crashed, time.perf_counter() - t0

    rows = []
    t_all = time.perf_counter()
    for item in index:
        name = item["name"]
        if a.only and name not in a.only:
            continue
        truth = json.loads((root / name / "truth.json").read_text())
        path = root / name / truth["file"]
        cdir = out / "cases" / name
        got = load_result(cdir, "pipeline") if a.check_only else None
        if a.check_only and got is None:
            print(f"{name}: no saved pipeline result in {cdir}, skipped")
            continue
        if got is None:
            got = pipeline(name, path)
            save_result(cdir, "pipeline", *got)
        res, err, crashed, sec = got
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
        checked = res
        if res is None and not crashed and not a.no_relax and not a.cli:
            rel = load_result(cdir, "relaxed") if a.check_only else None
            if rel is None and not a.check_only:
                rel = pipeline(name, path, RELAX)
                save_result(cdir, "relaxed", *rel)
            if rel is not None:
                rres, rerr, rcrash, rsec = rel
                rj = judge(truth, rres, rerr, rcrash)
                r.update(relaxed_status=rj["status"], relaxed_seconds=rsec, relaxed_error=rerr,
                         relaxed_axis_deg=rj["axis_deg"], relaxed_lm_median_mm=rj["lm_median_mm"])
                checked = rres
                if rres is not None and rj["status"] in ("wrong", "unjudged"):
                    png = out / "png" / f"{name}_relaxed.png"
                    try:
                        render(rres, truth, png, f"{name} relaxed [{rj['status']}]")
                    except Exception as e:  # noqa: BLE001
                        print(f"  (render failed: {e})")
        if models is not None and checked is not None:
            try:
                r["check"] = run_check(checked, truth, models, out / "png" / "check" / f"{name}.png")
            except Exception as e:  # noqa: BLE001
                r["check_error"] = f"{type(e).__name__}: {e}"
                traceback.print_exc(limit=3)
        if models is not None and r["group"] == "negative" and not a.no_negative_frames:
            try:
                r["negative_frames"] = negative_evidence(path, models)
            except Exception as e:  # noqa: BLE001
                r["negative_frames"] = {"error": f"{type(e).__name__}: {e}"}
        if models is not None and a.perturb and r["status"] == "right":
            r["perturbed"] = run_perturbed(res, truth, models, a.perturb, 1 if len(rows) % 2 else -1)
        rows.append(r)
        print(line(r) + (f"  | check {r['check']['confidence']:.2f} in {r['check']['seconds']:.1f} s"
                         if "check" in r else ""), flush=True)
    wall = time.perf_counter() - t_all
    text = ["", *summary(rows), "", *landmark_table(rows), ""]
    chk = [r for r in rows if "check" in r]
    if chk:
        from anatomorph.tasks.target.analysis import core as an

        ps = np.array([r["seconds"] for r in rows])
        cs = np.array([r["check"]["seconds"] for r in chk])
        text += ["## analysis check (tasks.target.analysis.core.check_frame)", "",
                 f"constants: STEP_DEG {an.STEP_DEG}, MARGIN_FULL {an.MARGIN_FULL}, AGREE_FULL_MM "
                 f"{an.AGREE_FULL_MM}, AGREE_ZERO_MM {an.AGREE_ZERO_MM}, THRESHOLD {THRESHOLD}; "
                 f"confidence = min(parts)",
                 "refused>X: the pipeline refused; X is the verdict on what the run with "
                 + " ".join(RELAX) + " published, and the check is on that", "",
                 CHECK_HEAD, *[check_line(r) for r in chk], "",
                 "### separation", "", *threshold_table(rows, THRESHOLD), "",
                 "### wrong and negative results: the best other frame", "", *wrong_table(rows), "",
                 "### landmark agreement on right results", "", *agreement_table(rows), "",
                 "### negatives: best face evidence over the 24 axis-aligned frames of the file", "",
                 *[f"{r['name']:<40} " + (f"{r['negative_frames']['max']:.3f} (frame {r['negative_frames']['frame']}, "
                                          f"{r['negative_frames']['seconds']:.1f} s)" if "max" in r["negative_frames"]
                                          else r["negative_frames"]["error"])
                   for r in rows if "negative_frames" in r], "",
                 *(["### right frames turned by a known angle (synthetic wrong frames; landmarks "
                    "turned with the frame)", "", *perturbed_table(rows), ""] if a.perturb else []),
                 f"seconds per case: pipeline median {np.median(ps):.1f} / max {ps.max():.1f} "
                 f"(as recorded when it ran); check median {np.median(cs):.1f} / max {cs.max():.1f}"]
        err = [r for r in rows if "check_error" in r]
        text += [f"check failed: {r['name']}: {r['check_error']}" for r in err]
    text += ["", f"wall time {wall:.0f} s for {len(rows)} cases ({'CLI' if a.cli else 'direct'} mode"
             + (", check only" if a.check_only else "") + ")"]
    print("\n".join(text))
    (out / "frames.json").write_text(json.dumps({"rule": {"axis_max_deg": AXIS_MAX_DEG,
                                                          "landmark_median_max_mm": LANDMARK_MEDIAN_MAX_MM},
                                                 "wall_seconds": wall, "cases": rows}, indent=1))
    md = ["# frames bench", "", f"rule: right = axis error <= {AXIS_MAX_DEG:g} deg and landmark median "
          f"<= {LANDMARK_MEDIAN_MAX_MM:g} mm", "", "```", HEAD, *[line(r) for r in rows], *text, "```"]
    (out / "frames.md").write_text("\n".join(md) + "\n")
    # the record and the goals (bench/harness.py): on the whole development set only
    from harness import Result

    hum = [r for r in rows if r["group"] == "humanoid"]
    judged = [r for r in hum if r["status"] != "unjudged"]
    neg = [r for r in rows if r["group"] == "negative"]
    count = lambda rs, st: sum(r["status"] == st for r in rs)  # noqa: E731
    res = Result("frames", text=[HEAD, *[line(r) for r in rows], *text])
    res.figures = {"cases": len(rows), "humanoid": len(hum), "judged": len(judged),
                   "right": count(judged, "right"), "wrong": count(hum, "wrong"),
                   "refused_humanoid": count(hum, "refused"), "crash": count(rows, "crash"),
                   "negatives": len(neg), "negatives_accepted": len(neg) - count(neg, "refused"),
                   "per_case": {r["name"]: {k: r.get(k) for k in ("kind", "status", "axis_deg", "lm_median_mm",
                                                                  "lm_p90_mm", "note")}
                                | ({"check": r["check"]["confidence"]} if "check" in r else {})
                                for r in rows}}
    if not a.only:
        res.goal("wrong results (humanoid, accepted but wrong)", res.figures["wrong"], "<=", 0)
        res.goal("negatives accepted", res.figures["negatives_accepted"], "<=", 0)
        res.goal("crashes", res.figures["crash"], "<=", 0)
        res.goal("right share of the judged humanoids", res.figures["right"] / max(len(judged), 1), ">=", 0.95)
    return res.publish(out / "results" if a.only else None)


if __name__ == "__main__":
    sys.exit(main())
