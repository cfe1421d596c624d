"""Orientation accuracy (§5): 50 HM08 heads in random poses + the shared/data heads.

Prints per-head axis error (max over X, Y, Z of the angle between recovered and true
canonical axes), the summary (fraction <= 2 deg, count > 10 deg, median, time per head), the
four ICT heads against gt.json, and confidence for the statue/creature, whose oriented
meshes (front + side) are saved to /tmp/orient_png/.

Run: ``.venv/bin/python bench/orientation.py [N [WORKERS]]`` (N = 0: only shared/data)

Face-only mode: ``.venv/bin/python bench/orientation.py front [N]`` cuts
the four ICT heads to their front 40 / 55 / 70 % of the head depth (in the true ICT frame:
keep z_ict above the cut and y_ict above chin - 4 cm) and N HM08 heads (random pose, odd
seeds remeshed; seed k keeps the front 40 / 55 / 70 % for k mod 3 = 0 / 1 / 2) and prints
the axis error of clean -> headcut -> orient (the face-only path: headcut rule 0 finds the
filled open back, orient fits the shape model to the face alone).

Goals (HM08 heads, whole-head mode): >= 95 % within 2 deg, none worse than 10 deg.
Records bench/results/orientation.json / .md (bench/harness.py; ``figures.mode`` says
which mode); the exit code is 1 when a goal is missed.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import SHARED_DATA, sources_dir  # noqa: E402
from anatomorph.tasks.target.clean.core import clean_mesh
from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.target.headcut.core import extract_head
from anatomorph.tasks.heads import core as heads
from anatomorph.tasks.target.ingest.core import parse_mesh
from anatomorph.tasks.target.orient.core import orient
from anatomorph.tasks.sources.core import acquire

DATA = SHARED_DATA
PNG = Path("/tmp/orient_png")
# ICT frame (Y up, face +Z, subject's left +X) -> canonical (+X face, +Y up, +Z right)
ICT_TO_CANON = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])


def axis_errors(A, R_true_t2c):
    """Degrees between rows of the recovered rotation (target -> canonical) and the truth."""
    Rr = A / np.cbrt(np.linalg.det(A))
    return np.degrees(np.arccos(np.clip((Rr * R_true_t2c).sum(1), -1, 1)))


def pipeline(V, F):
    """clean -> headcut -> orient as flows/build_model.py runs them (the filled faces are
    passed to orient when headcut finds a face-only scan)."""
    cl = clean_mesh(V, F)
    hc = extract_head(cl.V, cl.F, filled=cl.orig_fid < 0)
    filled = None
    if hc.details.get("face_only") is not None:
        j = hc.orig_fid
        filled = (j < 0) | (cl.orig_fid[np.maximum(j, 0)] < 0)
    return hc, orient(hc.V, hc.F, filled=filled)


# ------------------------------------------------------------------ face-only cuts
FRONT_FRACS = (0.4, 0.55, 0.7)


def _keep(V, F, m):
    u, inv = np.unique(F[m], return_inverse=True)
    return V[u], inv.reshape(-1, 3)


def ict_front(k, frac):
    """ICT head k cut to the front ``frac`` of its depth: V, F (target frame), the true
    target -> canonical rotation."""
    d = DATA / f"ict_dev_{k}"
    V, F = parse_mesh((d / "target.ply").read_bytes(), "ply")
    gt = json.loads((d / "gt.json").read_text())
    T = np.asarray(gt["T_ict_cm_to_target"])
    Ti = np.linalg.inv(T)
    P = V @ Ti[:3, :3].T + Ti[:3, 3]
    chin = np.asarray(gt["landmarks"]["chin"]) @ Ti[:3, :3].T + Ti[:3, 3]
    head = P[:, 1] > chin[1]
    zmax, zmin = P[head, 2].max(), P[head, 2].min()
    zc = zmax - frac * (zmax - zmin)
    Pf = P[F]
    Vk, Fk = _keep(V, F, (Pf[:, :, 2] > zc).all(1) & (Pf[:, :, 1] > chin[1] - 4.0).all(1))
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    return Vk, Fk, (R @ ICT_TO_CANON.T).T


def hm08_front(data, seed, frac):
    """HM08 head ``random_spec(seed)`` (random pose, odd seeds remeshed), skin only, cut to
    the front ``frac`` of its depth (canonical X): V, F, true target -> canonical rotation."""
    h = heads.make_head(data, heads.random_spec(seed, remesh=(seed % 2 == 1), pose="random",
                                                modifiers=data.modifiers))
    Vc = h.canonical()
    Fs = h.F[(h.F < h.n_skin).all(1)]
    x = Vc[: h.n_skin, 0]
    xc = x.max() - frac * (x.max() - x.min())
    Vk, Fk = _keep(h.V, Fs, (Vc[Fs][:, :, 0] > xc).all(1))
    T = h.T_canonical_to_target
    return Vk, Fk, (T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))).T


def _front_row(name, frac, V, F, Rt):
    t0 = time.time()
    try:
        hc, o = pipeline(V, F)
    except MeshError as e:
        return 180.0, f"{name:>10} {frac:5.2f} {len(F):>6} ERROR {str(e)[:70]}"
    e = axis_errors(o.T_target_to_canonical[:3, :3], Rt)
    fo = "yes" if o.details.get("face_only") else "no"
    return e.max(), (f"{name:>10} {frac:5.2f} {len(F):>6} {fo:>9} {e[0]:6.2f} {e[1]:6.2f} "
                     f"{e[2]:6.2f} {o.confidence:5.2f} {time.time() - t0:5.1f}")


def main_front(n=12, result=None):
    print(f"{'head':>10} {'front':>5} {'faces':>6} {'face_only':>9} {'err_X':>6} {'err_Y':>6} "
          f"{'err_Z':>6} {'conf':>5} {'sec':>5}")
    res = {"ICT": [], "HM08": []}
    if DATA.exists():
        for k in range(4):
            for frac in FRONT_FRACS:
                e, line = _front_row(f"ict_dev_{k}", frac, *ict_front(k, frac))
                print(line, flush=True)
                res["ICT"].append(e)
    data = heads.load_head_data(acquire("anny", os.environ.get("ANATOMORPH_SOURCES", sources_dir())))
    for seed in range(n):
        frac = FRONT_FRACS[seed % 3]
        e, line = _front_row(f"hm08_{seed}", frac, *hm08_front(data, seed, frac))
        print(line, flush=True)
        res["HM08"].append(e)
    for name, err in res.items():
        if err:
            err = np.asarray(err)
            print(f"{name} front cuts x{len(err)}: <=5 deg {int((err <= 5).sum())}, <=2 deg "
                  f"{int((err <= 2).sum())}, median {np.median(err):.2f}, worst {err.max():.2f}")
            if result is not None:
                result.figures[name] = {"cuts": len(err), "within_5_deg": int((err <= 5).sum()),
                                        "within_2_deg": int((err <= 2).sum()), "median_deg": float(np.median(err)),
                                        "worst_deg": float(err.max()), "errors_deg": err.tolist()}


def render(V, F, o, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from anatomorph.tasks.previews.heads import _panel

    T = o.T_target_to_canonical
    Vc = V @ T[:3, :3].T + T[:3, 3]
    fig, axs = plt.subplots(1, 2, figsize=(12, 6))
    L = {"nose_tip": o.nose_tip_canonical}
    _panel(axs[0], Vc, F, L, "front", f"{title} front (canonical, conf {o.confidence:.2f})")
    _panel(axs[1], Vc, F, L, "side", f"{title} right side (+X forward)")
    axs[1].plot(o.profile[:, 0], o.profile[:, 1], "c-", lw=0.6)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


_DATA = None  # HeadData, set by main (inherited by forked workers)


def _one(seed):
    data = _DATA
    spec = heads.random_spec(seed, remesh=(seed % 2 == 1), pose="random",
                             modifiers=data.modifiers)
    h = heads.make_head(data, spec)
    t0 = time.time()
    try:
        hc, o = pipeline(h.V, h.F)
    except MeshError as e:
        return seed, 180.0, 0.0, time.time() - t0, f"{seed:>4} ERROR {e}"
    dt = time.time() - t0
    T = h.T_canonical_to_target
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    e = axis_errors(o.T_target_to_canonical[:3, :3], (T[:3, :3] / s).T).max()
    return seed, e, o.confidence, dt, (f"{seed:>4} {str(seed % 2 == 1):>6} {len(h.F):>6} "
                                       f"{e:8.2f} {o.confidence:5.2f} {o.scale * s:7.3f} {dt:5.2f}"
                                       + ("  face-only path" if o.details.get("face_only")
                                          else ""))


def main_heads(n=50, workers=1, result=None):
    global _DATA
    data = _DATA = heads.load_head_data(acquire("anny", os.environ.get("ANATOMORPH_SOURCES", sources_dir())))
    fig = result.figures if result is not None else {}
    rows = []
    print(f"{'seed':>4} {'remesh':>6} {'faces':>6} {'err_deg':>8} {'conf':>5} {'s_ratio':>7} {'sec':>5}")
    jobs = list(range(n))
    if workers > 1:
        from multiprocessing import Pool

        with Pool(workers) as pool:
            it = pool.imap(_one, jobs)
            for r in it:
                print(r[4], flush=True)
                rows.append(r[:4])
    else:
        for job in jobs:
            r = _one(job)
            print(r[4], flush=True)
            rows.append(r[:4])
    err = np.array([r[1] for r in rows])
    if len(rows):
        print(f"\nHM08 x{len(rows)}: <=2 deg {100 * np.mean(err <= 2):.0f} % (goal >= 95 %), "
              f">10 deg {int((err > 10).sum())} (goal 0), median {np.median(err):.2f}, "
              f"worst {err.max():.2f}, time/head {np.mean([r[3] for r in rows]):.2f} s "
              f"(clean + headcut + orient; {workers} worker(s))")
        fig["hm08"] = {"heads": len(rows), "within_2_deg_share": float(np.mean(err <= 2)),
                       "over_10_deg": int((err > 10).sum()), "median_deg": float(np.median(err)),
                       "worst_deg": float(err.max()), "s_per_head": float(np.mean([r[3] for r in rows])),
                       "errors_deg": {int(r[0]): float(r[1]) for r in rows}}
        if result is not None:
            result.goal("HM08 share within 2 deg", fig["hm08"]["within_2_deg_share"], ">=", 0.95)
            result.goal("HM08 heads worse than 10 deg", fig["hm08"]["over_10_deg"], "<=", 0)
    if not DATA.exists():
        return
    PNG.mkdir(parents=True, exist_ok=True)
    for k in range(4):
        d = DATA / f"ict_dev_{k}"
        if not d.exists():
            continue
        V, F = parse_mesh((d / "target.ply").read_bytes(), "ply")
        gt = json.loads((d / "gt.json").read_text())
        Ti = np.asarray(gt["T_ict_cm_to_target"])
        Ri = Ti[:3, :3] / np.cbrt(np.linalg.det(Ti[:3, :3]))
        t0 = time.time()
        try:
            hc, o = pipeline(V, F)
        except MeshError as e:
            print(f"ict_dev_{k}: ERROR {e}")
            continue
        # canonical -> target rotation = Ri @ ICT_TO_CANON.T; target -> canonical = its T
        e = axis_errors(o.T_target_to_canonical[:3, :3], (Ri @ ICT_TO_CANON.T).T)
        fig.setdefault("ict", {})[f"ict_dev_{k}"] = {"axis_errors_deg": e.tolist(), "confidence": o.confidence}
        print(f"ict_dev_{k}: axis errors X/Y/Z {np.round(e, 2)} deg, conf {o.confidence:.2f}, "
              f"{hc.description}, {time.time() - t0:.1f} s")
        render(hc.V, hc.F, o, PNG / f"ict_dev_{k}.png", f"ict_dev_{k}")
    for name in ("statue_igea", "creature_beast"):
        d = DATA / name
        if not d.exists():
            continue
        V, F = parse_mesh((d / "target.ply").read_bytes(), "ply")
        t0 = time.time()
        try:
            hc, o = pipeline(V, F)
        except MeshError as e:
            print(f"{name}: ERROR {e}")
            continue
        fig.setdefault("no_truth", {})[name] = {"confidence": o.confidence}
        print(f"{name}: conf {o.confidence:.2f} {o.details['confidence_parts']}, "
              f"{hc.description}, {time.time() - t0:.1f} s -> {PNG / (name + '.png')}")
        render(hc.V, hc.F, o, PNG / f"{name}.png", name)


def main(argv=None) -> int:
    import argparse

    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 usage="orientation.py [N [WORKERS]] | orientation.py front [N]")
    ap.add_argument("args", nargs="*", help="N [WORKERS], or front [N]")
    a = ap.parse_args(argv).args
    res = Result("orientation").tee()
    if a and a[0] == "front":
        res.figures["mode"] = "front"
        main_front(int(a[1]) if len(a) > 1 else 12, result=res)
    else:
        res.figures["mode"] = "heads"
        main_heads(int(a[0]) if a else 50, int(a[1]) if len(a) > 1 else 1, result=res)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
