"""Face prior figures: face / detection scores per frame hypothesis, landmark errors after
back-projection, seconds per view and per hypothesis.

Targets
-------
* ``ict_dev_0..3`` (``../shared/data`` when present): real ICT-FaceKit heads; truth in
  ``gt.json`` (landmarks in the target frame, ``T_ict_cm_to_target``). The true canonical
  frame comes from the ICT frame (cm, Y up, face toward +Z, subject's left toward +X):
  canonical = 0.01 * (z, y, -x).
* generated HM08 heads (``random_spec``, random pose and unit) with their truth.
* ``animal_spot`` (a cow: must score low) in the 24 axis-aligned orientations of its
  target frame (its true frame is unknown; the best of the 24 is reported).
* ``creature_beast`` and ``statue_igea`` in the frame ``orient`` finds
  (``--orient-out DIR``: a folder holding ``<name>/orientation.json`` written by
  ``anatomorph run ... --until landmarks --out DIR``), on the mesh orient saw
  (``<name>/head.ply``, the head cut from the body) when it is there; skipped when
  missing.

Hypotheses: the true (or oriented) frame ``front``; the frame turned about +Y by 180
(``back``) and 90 degrees (``side``); turned about +X by 180 (``upside``: the face toward
the camera, upside down); and both (``side_ud``). ``det3`` is the mean detection score of
the frontal view and the yaw +-30 degree views of the same frame.

Landmark errors: the back-projected :data:`tasks.faceprior.core.MEDIAPIPE_INDEX` points
against the truth, mm, median and 90th percentile over the heads with truth; with
``--candidates`` also the other Face Mesh indices in common use for each landmark.

``--pics DIR`` writes the frontal crops with the Face Mesh points (green), the mapped
landmarks (red) and the truth (blue) for a visual check.

Run: ``python bench/faceprior.py [--heads 6] [--pics /tmp/fp-pics] [--orient-out out]``.

Records bench/results/faceprior.json / .md (bench/harness.py): per hypothesis the
min / median / max of the scores, ``separation`` (the lowest ``front`` score minus the
highest score of a wrong hypothesis), the landmark errors and the seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.store import default_root  # noqa: E402
from anatomorph.tasks.faceprior import core as fp  # noqa: E402
from anatomorph.tasks.faceprior import models as fm  # noqa: E402
from anatomorph.tasks.faceprior import render as rnd  # noqa: E402

from _common import SHARED_DATA  # noqa: E402
SHARED = SHARED_DATA

#: other Face Mesh indices in common use for each landmark (``--candidates``)
ALTERNATIVES = {
    "eye_outer_right": (130,), "eye_inner_right": (243,), "eye_inner_left": (463,),
    "eye_outer_left": (359,), "nose_bridge": (6, 197), "nose_tip": (1,), "subnasale": (94,),
    "alar_right": (64, 129, 48), "alar_left": (294, 358, 278), "mouth_corner_right": (76,),
    "mouth_corner_left": (306,), "upper_lip": (0,), "lower_lip": (17,), "chin": (152, 199),
}
CANDIDATES = {k: (i, *ALTERNATIVES.get(k, ())) for k, i in fp.MEDIAPIPE_INDEX.items()}


def rot(axis: str, deg: float) -> np.ndarray:
    """4x4 rotation about a canonical axis."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    T = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


HYPOTHESES = {
    "front": np.eye(4),
    "back": rot("y", 180),
    "side": rot("y", 90),
    "upside": rot("x", 180),
    "side_ud": rot("x", 180) @ rot("y", 90),
}


def cube_rotations() -> list[np.ndarray]:
    """The 24 proper rotations mapping the coordinate axes onto themselves."""
    out = []
    for perm in ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2)):
        for signs in np.ndindex(2, 2, 2):
            R = np.zeros((3, 3))
            for r, c in enumerate(perm):
                R[r, c] = 1.0 - 2.0 * signs[r]
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def load_ply(path: Path):
    import trimesh

    m = trimesh.load(path, process=False, force="mesh")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def ict_targets(names):
    R_ic = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    for name in names:
        d = SHARED / name
        if not (d / "gt.json").is_file():
            continue
        gt = json.loads((d / "gt.json").read_text())
        V, F = load_ply(d / "target.ply")
        S = np.eye(4)
        S[:3, :3] = 0.01 * R_ic
        T = S @ np.linalg.inv(np.asarray(gt["T_ict_cm_to_target"]))
        truth = {k: np.asarray(v) for k, v in gt["landmarks"].items()}
        yield name, V, F, T, truth, 1.0 / float(gt["target_units_per_mm"])


def generated_targets(n, seed0):
    from anatomorph.tasks.heads.core import UNITS, load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire

    data = load_head_data(acquire("anny", default_root() / "sources"))
    for seed in range(seed0, seed0 + n):
        h = make_head(data, random_spec(seed, modifiers=data.modifiers))
        T = np.linalg.inv(h.T_canonical_to_target)
        mm = 1000.0 / (h.spec.scale * UNITS[h.spec.unit])
        yield f"hm08_{seed}", h.V, h.F, T, dict(h.landmarks), mm


def picture(res: fp.FacePrior, path: Path, truth_canonical=None):
    from PIL import Image, ImageDraw

    k = 2
    im = Image.fromarray(res.crop).convert("RGB").resize((192 * k, 192 * k), Image.NEAREST)
    d = ImageDraw.Draw(im)
    for x, y in res.landmarks_2d * k:
        d.point((x, y), fill=(0, 200, 0))
    for name, i in fp.MEDIAPIPE_INDEX.items():
        x, y = res.landmarks_2d[i] * k
        d.ellipse((x - 4, y - 4, x + 4, y + 4), outline=(255, 0, 0), width=2)
        if truth_canonical is not None and name in truth_canonical:
            cv = res.crop_view
            tx, ty = rnd.view_to_image(cv.R[:2] @ truth_canonical[name], cv) * k
            d.rectangle((tx - 3, ty - 3, tx + 3, ty + 3), outline=(60, 120, 255), width=2)
    det = Image.fromarray(res.image).convert("RGB").resize((128 * 3, 128 * 3), Image.NEAREST)
    if res.detection is not None:
        dd = ImageDraw.Draw(det)
        b = res.detection.box * 384
        dd.rectangle((b[0] - b[2] / 2, b[1] - b[3] / 2, b[0] + b[2] / 2, b[1] + b[3] / 2),
                     outline=(255, 0, 0))
        for x, y in res.detection.keypoints * 384:
            dd.ellipse((x - 3, y - 3, x + 3, y + 3), outline=(0, 255, 0))
    canvas = Image.new("RGB", (384 * 2, 384))
    canvas.paste(det, (0, 0))
    canvas.paste(im, (384, 0))
    canvas.save(path)


def evaluate(V, F, T, models, *, det3=True):
    """Scores of every hypothesis (and seconds per hypothesis)."""
    out = {}
    for hyp, A in HYPOTHESES.items():
        t = time.perf_counter()
        res = fp.face_prior(V, F, A @ T, models)
        dt = time.perf_counter() - t
        d3 = res.detection_score
        if det3:
            d3 = np.mean([d3] + [fp.face_prior(V, F, A @ T, models, yaw_deg=y).detection_score
                                 for y in (-30.0, 30.0)])
        out[hyp] = (res, dt, float(d3))
    return out


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heads", type=int, default=4, help="generated HM08 heads (default 4)")
    ap.add_argument("--seed", type=int, default=7300, help="first generated head's seed")
    ap.add_argument("--pics", type=Path, default=None, help="write front-view PNGs here")
    ap.add_argument("--orient-out", type=Path, default=None,
                    help="folder of <name>/orientation.json for the creature and the statue")
    ap.add_argument("--candidates", action="store_true",
                    help="also the errors of the other Face Mesh indices per landmark")
    args = ap.parse_args(argv)
    result = Result("faceprior").tee()
    fig = result.figures
    if args.pics:
        args.pics.mkdir(parents=True, exist_ok=True)

    models = fm.load_models(default_root() / "sources")
    la = os.getloadavg()
    print(f"models: {models.label}; renders {fp.DET_SIZE}/{fp.LMK_SIZE} px (supersampled 2x2 / "
          f"not); "
          f"load average {la[0]:.2f} ({os.cpu_count()} CPUs: timings scale with it)")

    # ---- heads with truth
    errors: dict[str, dict[int, list[float]]] = {}
    hyp_rows = []
    secs = []
    targets = list(ict_targets([f"ict_dev_{i}" for i in range(4)]))
    targets += list(generated_targets(args.heads, args.seed))
    print(f"\n{'head':<12} " + " ".join(f"{h:>17}" for h in HYPOTHESES)
          + "   (face / det / det3)")
    for name, V, F, T, truth, mm in targets:
        ev = evaluate(V, F, T, models)
        hyp_rows.append((name, ev))
        secs += [dt for _, dt, _ in ev.values()]
        print(f"{name:<12} " + " ".join(f"{r.face_score:5.3f}/{r.detection_score:5.3f}/{d3:5.3f}"
                                         for r, _, d3 in ev.values()))
        res = ev["front"][0]
        for lname, cands in CANDIDATES.items():
            if lname not in truth:
                continue
            for idx in cands:
                p = res.points[idx]
                e = float(np.linalg.norm(p - truth[lname]) * mm) if np.isfinite(p).all() else np.inf
                errors.setdefault(lname, {}).setdefault(idx, []).append(e)
        if args.pics:
            tc = {k: fp.apply_transform(T, v[None])[0] for k, v in truth.items()}
            picture(res, args.pics / f"{name}_front.png", tc)
            picture(ev["upside"][0], args.pics / f"{name}_upside.png")
            picture(ev["side_ud"][0], args.pics / f"{name}_side_ud.png")

    print("\nscore summary over the heads with truth (min / median / max):")
    for hyp in HYPOTHESES:
        f = np.array([ev[hyp][0].face_score for _, ev in hyp_rows])
        d = np.array([ev[hyp][0].detection_score for _, ev in hyp_rows])
        d3 = np.array([ev[hyp][2] for _, ev in hyp_rows])
        p = f * d
        print(f"  {hyp:<8} face {f.min():.3f} / {np.median(f):.3f} / {f.max():.3f}   "
              f"det {d.min():.3f} / {np.median(d):.3f} / {d.max():.3f}   "
              f"det3 {d3.min():.3f} / {np.median(d3):.3f} / {d3.max():.3f}   "
              f"score {p.min():.3f} / {np.median(p):.3f} / {p.max():.3f}")
        fig.setdefault("scores", {})[hyp] = {
            k: [float(x.min()), float(np.median(x)), float(x.max())]
            for k, x in (("face", f), ("detection", d), ("det3", d3), ("score", p))}
    sc = fig.get("scores", {})
    if sc:
        fig["separation"] = sc["front"]["score"][0] - max(v["score"][2] for h, v in sc.items() if h != "front")
        print(f"separation (lowest front score - highest wrong-frame score): {fig['separation']:.3f}")

    print(f"\nlandmark error after back-projection, front, {len(targets)} heads (mm):")
    print(f"  {'landmark':<20} {'index':>5} {'median':>7} {'p90':>7} {'max':>7}")
    for lname, per in errors.items():
        for k, (idx, e) in enumerate(per.items()):
            if k and not args.candidates:
                break
            e = np.asarray(e)
            tag = "" if k == 0 else "  (alternative)"
            fig.setdefault("landmark_mm", {}).setdefault(lname, {})[str(idx)] = {
                "median": float(np.median(e)), "p90": float(np.percentile(e, 90)), "max": float(e.max())}
            print(f"  {lname:<20} {idx:>5} {np.median(e):7.1f} {np.percentile(e, 90):7.1f} "
                  f"{e.max():7.1f}{tag}")
    print(f"\nseconds per hypothesis (one view: 2 renders + 2 models): median "
          f"{np.median(secs):.3f}, max {np.max(secs):.3f}")
    fig["s_per_hypothesis"] = {"median": float(np.median(secs)), "max": float(np.max(secs))}

    # ---- render speed alone
    for name, V, F, T, *_ in targets[:1]:
        Vc = fp.apply_transform(T, V)
        view = rnd.fit_view(Vc, rnd.camera(), size=256)
        nrm = rnd.vertex_normals(Vc, F)
        t = time.perf_counter()
        for _ in range(3):
            rnd.render(Vc, F, view, normals=nrm)
        print(f"render 256x256, {len(F)} triangles ({name}): "
              f"{(time.perf_counter() - t) / 3:.3f} s per view")

    # ---- no truth: the cow, the creature, the statue
    print("\nno-truth meshes (face / det / det3; score = face x det):")
    cow = SHARED / "animal_spot" / "target.ply"
    if cow.is_file():
        V, F = load_ply(cow)
        c = 0.5 * (V.min(axis=0) + V.max(axis=0))
        s = 0.25 / float((V.max(axis=0) - V.min(axis=0)).max())  # a head-sized box
        best = []
        for R in cube_rotations():
            T = np.eye(4)
            T[:3, :3] = s * R
            T[:3, 3] = -s * R @ c
            r = fp.face_prior(V, F, T, models)
            best.append((r.face_score, r.detection_score, r, R))
        fs = np.array([b[0] for b in best])
        ds = np.array([b[1] for b in best])
        print(f"  animal_spot, 24 orientations: face max {fs.max():.3f} (median "
              f"{np.median(fs):.3f}, {int((fs > 0.5).sum())} above 0.5); det max {ds.max():.3f} "
              f"(median {np.median(ds):.3f}); score max {(fs * ds).max():.3f}")
        fig["animal_spot"] = {"face_max": float(fs.max()), "det_max": float(ds.max()),
                              "score_max": float((fs * ds).max())}
        if args.pics:
            k = int(np.argmax(fs * ds))
            picture(best[k][2], args.pics / "animal_spot_best.png")
    # the creature and the statue, in orient's frame
    # (the statue is large: its time per view is also printed)
    for name in ("creature_beast", "statue_igea"):
        ply = SHARED / name / "target.ply"
        ori = (args.orient_out / name / "orientation.json") if args.orient_out else None
        if not ply.is_file() or ori is None or not ori.is_file():
            print(f"  {name}: skipped (no mesh or no orientation.json)")
            continue
        head = ori.parent / "head.ply"  # what orient saw: the head cut from the body
        V, F = load_ply(head if head.is_file() else ply)
        T = np.asarray(json.loads(ori.read_text())["T_target_to_canonical"])
        ev = evaluate(V, F, T, models)
        Vc = fp.apply_transform(T, V)
        t = time.perf_counter()
        rnd.render(Vc, F, rnd.fit_view(Vc, rnd.camera(), size=256))
        t_view = time.perf_counter() - t
        print(f"  {name:<14} ({len(F)} triangles, {ev['front'][1]:.2f} s per hypothesis, "
              f"{t_view:.2f} s per 256 x 256 view) "
              + " ".join(f"{h} {r.face_score:.3f}/{r.detection_score:.3f}/{d3:.3f}"
                         for h, (r, _, d3) in ev.items())
              + "; score " + " ".join(f"{h} {r.score:.3f}" for h, (r, _, _) in ev.items()))
        fig.setdefault("no_truth", {})[name] = {h: {"face": r.face_score, "det": r.detection_score, "det3": d3,
                                                    "score": r.score} for h, (r, _, d3) in ev.items()}
        if args.pics:
            picture(ev["front"][0], args.pics / f"{name}_front.png")
    return result.publish()


if __name__ == "__main__":
    sys.exit(main())
