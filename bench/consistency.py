"""Cross-character consistency of the muscle simulation: the same preset on 5
different targets, the mouth-corner motion under ``smile`` normalised by face size.

Usage::

    nice -n 10 .venv/bin/python bench/consistency.py [--out /tmp/consistency] [--hm08 3]
        [--real ict_dev_1,ict_dev_3] [--jobs 2] [--sheets NAME,NAME] [--no-template]

Every target goes through the real CLI as a user would run it, in subprocesses on the
main cache (``cache/``, so the template is a cache hit; build it first with
``anatomorph template build``)::

    anatomorph run SCAN --out OUT                       # the whole model
    anatomorph simulate OUT/<name> --preset neutral     # the rest skin, target frame
    anatomorph simulate OUT/<name> --preset smile
    anatomorph simulate OUT/<name> --preset all         # --sheets only: sheet.png

Targets: ``--hm08`` varied HM08 heads (tasks/heads ``random_spec(7000 + i)``, random
pose, unit and scale; every second one isotropically remeshed) written to PLY, plus the
real heads ``--real`` from /work/shared/data when it exists. A target that fails is
reported with its step and error, and the next HM08 seed replaces it (``--spare``).

Measurement: the deformed skins (``simulate/<preset>/skin.ply``) are in template vertex
order and in the target's frame and units; the mouth-corner vertices are the template's
``mouth_corner_left/right`` landmark vertex ids (the template's landmarks artifact, as in
bench/simulate.py). ``d = smile - neutral`` at the corner is mapped to the model's
canonical frame by the linear part of ``model/model.json`` ``T_target_to_canonical``
(x forward, y up, z the subject's right; metres at template size). That map's scale is the
orientation step's fit of the target's whole mid-sagittal profile (forehead to chin) to
the template's, so ``|d| mm`` canonical is the motion normalised by that face size (times
the template's); this is the normalisation the verdict uses (a single landmark distance
varies more between heads than the motion does). Also shown: ``|d|`` divided by single landmark distances on the
model's neutral skin, ``face`` = the outer eye corners and ``nc`` = nose_bridge-chin. Columns: ``|d|/face`` left and right, ``up`` and
``back`` = +y and -x components of d/face (mean of both corners), ``|d| mm`` in the
canonical frame, Newton iterations, relative residual and inverted tets (from
``report.json``), and the wall seconds of ``anatomorph run`` and of the
smile ``simulate`` command. ``spread`` = max/min - 1 of the per-target mean
(goal: <= 25 %), ``dev`` = max |x - median| / median. The template row (the same
preset on the template itself, canonical, through the cached flow) is a reference and
not part of the spread.

Goal: the spread of ``|d| mm`` canonical over the targets <= 25 %. Records
bench/results/consistency.json / .md (bench/harness.py); the exit code is 1 when the goal
is missed.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import shutil
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))
from _common import SHARED_DATA  # noqa: E402
DATA = SHARED_DATA
CORNERS = ("mouth_corner_left", "mouth_corner_right")


def cli(*args, log=None):
    """Run ``anatomorph ARGS`` (main cache); returns (seconds, stdout+stderr); raises on a
    non-zero exit with the last lines of the output."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    cmd = [sys.executable, "-m", "anatomorph.flows.cli", *map(str, args)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    out = (r.stdout or "") + (r.stderr or "")
    if log is not None:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a", encoding="utf-8") as f:
            f.write(f"$ anatomorph {' '.join(map(str, args))}  (exit {r.returncode}, {dt:.1f} s)\n{out}\n")
    if r.returncode != 0:
        tail = "\n".join(out.strip().splitlines()[-4:])
        raise RuntimeError(f"`anatomorph {args[0]}` exited {r.returncode}: {tail}")
    return dt, out


def make_hm08(folder: Path, seeds) -> list[dict]:
    from anatomorph.tasks.store import encode_ply
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire

    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    out = []
    for i, seed in enumerate(seeds):
        spec = random_spec(seed, remesh=(i % 2 == 1), pose="random", modifiers=data.modifiers)
        h = make_head(data, spec)
        name = f"hm08_{seed}"
        p = folder / f"{name}.ply"
        p.write_bytes(encode_ply(h.V, h.F))
        out.append(dict(name=name, scan=p, kind="HM08",
                        note=f"{spec.unit} x{spec.scale:.2f}{', remeshed' if spec.remesh_edge else ''}, "
                             f"{len(h.F)} tri"))
    return out


def real_targets(folder: Path, names) -> list[dict]:
    out = []
    for n in names:
        src = DATA / n / "target.ply"
        if not src.is_file():
            print(f"  {src}: not found, skipped", flush=True)
            continue
        p = folder / f"{n}.ply"
        shutil.copyfile(src, p)
        gt = json.loads((DATA / n / "gt.json").read_text()) if (DATA / n / "gt.json").is_file() else {}
        out.append(dict(name=n, scan=p, kind="real",
                        note=f"{gt.get('units', '?')} units{', remeshed' if gt.get('remeshed') else ''}"))
    return out


def template_vids(store):
    from anatomorph.flows.simulate import template_refs

    outs = template_refs(store)
    lms = store.load_json(outs["landmarks"])["landmarks"]
    return outs, {k: int(lms[k]["vid"]) for k in
                  ("mouth_corner_left", "mouth_corner_right", "eye_outer_left", "eye_outer_right",
                   "eye_inner_left", "eye_inner_right", "nose_bridge", "chin")}


def measure(V0, V1, vids, A=None):
    """Corner displacement in the canonical frame (A: target -> canonical linear part)."""
    A = np.eye(3) if A is None else np.asarray(A)
    C0 = V0 @ A.T  # positions up to a translation: only differences are used
    D = (V1 - V0) @ A.T
    face = float(np.linalg.norm(C0[vids["eye_outer_left"]] - C0[vids["eye_outer_right"]]))
    face2 = float(np.linalg.norm(C0[vids["nose_bridge"]] - C0[vids["chin"]]))
    m = {"face_m": face, "face2_m": face2}
    for side, k in (("L", "mouth_corner_left"), ("R", "mouth_corner_right")):
        d = D[vids[k]]
        m[f"d{side}"] = d
        m[f"n{side}"] = float(np.linalg.norm(d)) / face
        m[f"n2{side}"] = float(np.linalg.norm(d)) / face2
    dm = 0.5 * (m["dL"] + m["dR"]) / face
    m["up"], m["back"] = float(dm[1]), float(-dm[0])
    m["n"] = 0.5 * (m["nL"] + m["nR"])
    m["n2"] = 0.5 * (m["n2L"] + m["n2R"])
    m["mm"] = 0.5 * (np.linalg.norm(m["dL"]) + np.linalg.norm(m["dR"])) * 1000
    return m


BANDS_MM = ((5, 12), (12, 25), (25, 40), (40, 60))


def brow_bands(V0, V1, vids):
    """Median vertical displacement (mm, canonical) of the skin in bands above each eye
    (``BANDS_MM`` above the eye centre, within 15 mm sideways, in front of the eye)."""
    out = {}
    for side in ("left", "right"):
        e = 0.5 * (V0[vids[f"eye_inner_{side}"]] + V0[vids[f"eye_outer_{side}"]])
        for lo, hi in BANDS_MM:
            m = ((V0[:, 1] > e[1] + lo / 1000) & (V0[:, 1] < e[1] + hi / 1000)
                 & (np.abs(V0[:, 2] - e[2]) < 0.015) & (V0[:, 0] > e[0] - 0.01))
            out[f"{side[0]} {lo}-{hi}"] = float(np.median(V1[m, 1] - V0[m, 1])) * 1000 if m.any() else float("nan")
    return out


def run_target(t: dict, out: Path, vids: dict, sheet: bool) -> dict:
    from anatomorph.tasks.store import decode_ply

    log = out / "logs" / f"{t['name']}.log"
    step = "run"
    try:
        t["run_s"], _ = cli("run", t["scan"], "--out", out, log=log)
        folder = out / t["name"]
        model = json.loads((folder / "model" / "model.json").read_text())
        step = "simulate neutral"
        try:
            cli("simulate", folder, "--preset", "neutral", log=log)
        except RuntimeError as e:
            if "not complete in the cache" not in str(e):
                raise
            # a template step's code changed while this target ran (others edit the
            # tree): run again (the steps whose inputs did not change are cache hits)
            step = "run (again, the template changed meanwhile)"
            t["run_s"] += cli("run", t["scan"], "--out", out, log=log)[0]
            t["note"] += ", run twice"
            step = "simulate neutral"
            cli("simulate", folder, "--preset", "neutral", log=log)
        step = "simulate smile"
        t["sim_s"], _ = cli("simulate", folder, "--preset", "smile", log=log)
        V0 = decode_ply((folder / "simulate" / "neutral" / "skin.ply").read_bytes())[0]
        V1 = decode_ply((folder / "simulate" / "smile" / "skin.ply").read_bytes())[0]
        rep = json.loads((folder / "simulate" / "smile" / "report.json").read_text())
        A = np.asarray(model["T_target_to_canonical"], np.float64)[:3, :3]
        t.update(measure(V0, V1, vids, A))
        t.update(newton=rep["newton_iterations"], res=rep["rel_residual"], inv=rep["n_inverted"],
                 min_J=rep.get("min_J", float("nan")),
                 scale=model["scale"])
        if sheet:
            step = "simulate all"
            t["sheet_s"], _ = cli("simulate", folder, "--preset", "all", log=log)
            src = folder / "simulate" / "all" / "sheet.png"
            t["sheet"] = out / f"sheet_{t['name']}.png"
            shutil.copyfile(src, t["sheet"])
            # the same sheet drawn from the skins mapped back to the canonical frame (the
            # sheet's views assume canonical +X forward, +Y up, metres)
            from anatomorph.tasks.previews import simulate as preview
            from anatomorph.tasks.simulation.simulate.task import list_presets

            T = np.asarray(model["T_target_to_canonical"], np.float64)
            canon = lambda V: V @ T[:3, :3].T + T[:3, 3]  # noqa: E731
            V0c, F, _ = decode_ply((folder / "simulate" / "all" / "neutral" / "skin.ply").read_bytes())
            res = [(p, canon(decode_ply((folder / "simulate" / "all" / p / "skin.ply").read_bytes())[0]))
                   for p in list_presets() if (folder / "simulate" / "all" / p / "skin.ply").is_file()]
            t["sheet_canonical"] = out / f"sheet_{t['name']}_canonical.png"
            t["sheet_canonical"].write_bytes(preview.sheet_png(res, F, canon(V0c),
                                                               title=f"{t['name']}: presets (canonical frame)",
                                                               dpi=150))
            t["brow_raise_bands"] = brow_bands(canon(V0c), dict(res)["brow_raise"], vids)
            reps = {}
            for d in sorted((folder / "simulate" / "all").iterdir()):
                if (d / "report.json").is_file():
                    r = json.loads((d / "report.json").read_text())
                    reps[d.name] = (r["newton_iterations"], r["rel_residual"], r["n_inverted"],
                                    r.get("min_J", float("nan")), r["skin_max_displacement_mm"])
            t["sheet_reports"] = reps
        t["ok"] = True
    except Exception as e:  # noqa: BLE001 - a bench reports and goes on
        t["ok"], t["failed_step"], t["error"] = False, step, str(e).strip()
        if not isinstance(e, RuntimeError):
            t["error"] += "\n" + traceback.format_exc(limit=3)
    return t


def template_row(store, outs, vids):
    from anatomorph.flows.simulate import simulate_model

    t0 = time.perf_counter()
    res = simulate_model(store, outs, "smile")
    V0 = store.load_mesh(outs["skin"])[0]
    V1 = store.load_mesh(res["skin"])[0]
    rep = store.load_json(res["report"])
    t = dict(name="template", kind="ref", note="canonical, cached flow", ok=True, run_s=0.0,
             sim_s=time.perf_counter() - t0)
    t.update(measure(V0, V1, vids))
    t.update(newton=rep["newton_iterations"], res=rep["rel_residual"], inv=rep["n_inverted"],
             min_J=rep.get("min_J", float("nan")))
    return t


def fmt_row(t):
    if not t.get("ok"):
        return f"{t['name']:>16}  FAILED at {t.get('failed_step')}: {t.get('error', '').splitlines()[-1] if t.get('error') else ''}"
    return (f"{t['name']:>16} {t['nL']:7.4f} {t['nR']:7.4f} {t['up']:+7.4f} {t['back']:+7.4f} "
            f"{t['n2']:7.4f} {t['mm']:6.2f} {t['face_m'] * 1000:6.1f} {t['newton']:4d} {t['res']:8.1e} "
            f"{t['inv']:3d} {t['min_J']:6.3f} {t['run_s']:7.1f} {t['sim_s']:6.1f}  {t['note']}")


HDR = (f"{'target':>16} {'|d|/f L':>7} {'|d|/f R':>7} {'up':>7} {'back':>7} {'|d|/nc':>7} "
       f"{'|d| mm':>6} {'face':>6} {'nwt':>4} {'rel res':>8} {'inv':>3} {'min J':>6} "
       f"{'run s':>7} {'sim s':>6}  note")


def spread(vals):
    v = np.asarray(vals, float)
    med = float(np.median(v))
    return float(v.max() / v.min() - 1), float(np.abs(v - med).max() / med), med


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/consistency")
    ap.add_argument("--hm08", type=int, default=3)
    ap.add_argument("--seed", type=int, default=7000)
    ap.add_argument("--spare", type=int, default=2, help="extra HM08 seeds to replace failures")
    ap.add_argument("--real", default="ict_dev_1,ict_dev_3")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--sheets", default="", help="targets that also get the preset sheet "
                    "(default: the first HM08 head and the first real head)")
    ap.add_argument("--no-spares", action="store_true", help="do not replace failed targets")
    ap.add_argument("--no-template", action="store_true", help="skip the template reference row")
    a = ap.parse_args(argv)
    result = Result("consistency").tee()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from anatomorph.tasks.store import Store

    out = Path(a.out)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    store = Store()
    outs, vids = template_vids(store)
    print(f"template landmark vertex ids: {vids}", flush=True)
    t_start = time.time()
    targets = make_hm08(out / "scans", [a.seed + i for i in range(a.hm08)])
    spares = make_hm08(out / "scans", [a.seed + a.hm08 + i for i in range(a.spare)]) if a.spare else []
    if DATA.is_dir() and a.real:
        targets += real_targets(out / "scans", [n for n in a.real.split(",") if n])
    want = len(targets)
    sheets = set(a.sheets.split(",")) if a.sheets else {
        next((t["name"] for t in targets if t["kind"] == "HM08"), ""),
        next((t["name"] for t in targets if t["kind"] == "real"), "")}
    print(f"{want} targets: " + ", ".join(f"{t['name']} ({t['note']})" for t in targets)
          + f"; sheets for {sorted(s for s in sheets if s)}; {a.jobs} at a time; logs in {out / 'logs'}",
          flush=True)
    done = []
    with cf.ThreadPoolExecutor(a.jobs) as ex:
        pending = {ex.submit(run_target, t, out, vids, t["name"] in sheets) for t in targets}
        while pending:
            fin, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
            for f in fin:
                t = f.result()
                done.append(t)
                print(("ok    " if t["ok"] else "FAIL  ") + fmt_row(t).strip(), flush=True)
                n_ok = sum(x["ok"] for x in done)
                if not t["ok"] and spares and n_ok + len(pending) < want and not a.no_spares:
                    s = spares.pop(0)
                    print(f"  replacing {t['name']} by {s['name']}", flush=True)
                    pending.add(ex.submit(run_target, s, out, vids, t["name"] in sheets))
    ref = None
    if not a.no_template:
        try:
            ref = template_row(store, outs, vids)
        except Exception as e:  # noqa: BLE001
            print(f"template row failed: {e}")
    order = {t["name"]: i for i, t in enumerate(targets + spares)}
    done.sort(key=lambda t: order.get(t["name"], 99))
    load = os.getloadavg()
    print(f"\n== smile, mouth corners, canonical frame, normalised by the outer-eye-corner distance "
          f"(f); {time.strftime('%Y-%m-%d %H:%M', time.gmtime(t_start))}-"
          f"{time.strftime('%H:%M UTC', time.gmtime())}, load {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f} ==")
    print(HDR)
    for t in done + ([ref] if ref else []):
        print(fmt_row(t))
    ok = [t for t in done if t["ok"]]
    if len(ok) >= 2:
        for key, what in (("mm", "|d| mm canonical (normalised by the profile-fit face size)"),
                          ("n", "|d|/face (outer eye corners)"), ("n2", "|d|/(nose_bridge-chin)")):
            s, dev, med = spread([t[key] for t in ok])
            result.figures.setdefault("spread", {})[key] = {"max_over_min_minus_1": s, "max_dev": dev, "median": med}
            if key == "mm":
                result.goal("spread of |d| mm canonical over the targets", s, "<=", 0.25)
            print(f"spread over {len(ok)} targets of {what}: max/min - 1 = {s * 100:.1f} %, "
                  f"max |x - median| / median = {dev * 100:.1f} % (median {med:.4f})"
                  + ("  [goal <= 25 %: " + ("met" if s <= 0.25 else "NOT met") + "]" if key == "mm" else ""))
        s, dev, med = spread([v for t in ok for v in (t["nL"], t["nR"])])
        print(f"spread over all {2 * len(ok)} corners of |d|/face: max/min - 1 = {s * 100:.1f} %, "
              f"max dev from median {dev * 100:.1f} %")
        for key in ("up", "back"):
            v = [t[key] for t in ok]
            print(f"{key}: min {min(v):+.4f} max {max(v):+.4f} (all {'> 0' if min(v) > 0 else 'NOT > 0'})")
    for t in ok:
        if "sheet_reports" in t:
            print(f"\npreset sheet {t['sheet']} ({t['sheet_s']:.0f} s): preset newton rel_res inv min_J max_mm")
            for p, (n, r, i, j, mx) in t["sheet_reports"].items():
                print(f"  {p:>12} {n:4d} {r:8.1e} {i:3d} {j:6.3f} {mx:7.2f}")
            print("  brow_raise, median dy (mm, canonical) of the skin in bands above the eye centre: "
                  + "; ".join(f"{k} mm: {v:+.2f}" for k, v in t["brow_raise_bands"].items()))
    (out / "results.json").write_text(json.dumps(
        [{k: (v.tolist() if isinstance(v, np.ndarray) else str(v) if isinstance(v, Path) else v)
          for k, v in t.items()} for t in done + ([ref] if ref else [])], indent=1, default=str))
    print(f"\nresults: {out / 'results.json'}")
    result.figures["targets"] = json.loads((out / "results.json").read_text())
    if len(ok) < 2:
        result.goal("targets that finished (the spread needs 2)", len(ok), ">=", 2)
    return result.publish()


if __name__ == "__main__":
    sys.exit(main())
