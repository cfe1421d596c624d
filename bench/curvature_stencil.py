"""One-ring vs fixed-size-stencil curvature on a noisy sphere (paper Fig. 5), and run time.

Prints, for a sphere of radius R = 0.1 m with radial scan-like noise, the spread of
|k1| + |k2| relative to the exact 2/R for:

* ``one-ring``   discrete one-ring curvature (cotangent mean curvature, angle-defect
                 Gaussian curvature; Meyer et al. 2003, via libigl),
* ``igl-quadric`` libigl's principal_curvature (quadric fit on the 2-ring),
* ``stencil``    tasks.target.curvature.core.stencil_curvature (8 arms of 0.005 m, §6),

at two mesh resolutions (the stencil is resolution independent, the one-ring is not),
then the stencil's run time on ~100k vertices (a development head from
../shared/data when present, subdivided once; else a torus), and, on the development
heads, the percentile rank of |k1|+|k2| at the ground-truth feature landmarks (the
landmark step keeps the top 10 %; NaN = a vertex on an open boundary, e.g. the eyes).

Run: ``.venv/bin/python bench/curvature_stencil.py``. Records
bench/results/curvature_stencil.json / .md (bench/harness.py).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import igl
import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from anatomorph.tasks.target.curvature.core import stencil_curvature

R = 0.1
NOISES = (2e-5, 1e-4)  # radial noise (m): 0.02 mm (fine scan) and 0.1 mm (coarse scan)
from _common import SHARED_DATA  # noqa: E402
DATA = SHARED_DATA


def noisy_sphere(subdivisions, noise, seed=0):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=R)
    V, F = np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    V = V * (1.0 + rng.normal(0.0, noise / R, (len(V), 1)))
    return V, F


def one_ring_abs_sum(V, F):
    L = igl.cotmatrix(V, F)
    M = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)
    Minv = sp.diags(1.0 / M.diagonal())
    Hn = -Minv @ (L @ V)  # mean-curvature normal, |Hn| = 2|H|
    H = 0.5 * np.linalg.norm(Hn, axis=1)
    K = igl.gaussian_curvature(V, F) / M.diagonal()
    disc = np.sqrt(np.maximum(H * H - K, 0.0))
    k1, k2 = H + disc, H - disc
    return np.abs(k1) + np.abs(k2)


def quadric_abs_sum(V, F):
    _, _, k1, k2, _ = igl.principal_curvature(V, F, radius=2)
    return np.abs(k1) + np.abs(k2)


def spread_figures(x) -> dict:
    r = x * R / 2.0 - 1.0  # relative error against 2/R
    p5, p50, p95 = np.nanpercentile(r, [5, 50, 95])
    return {"median": float(p50), "std": float(np.nanstd(r)), "p5": float(p5), "p95": float(p95)}


def spread(x):
    r = x * R / 2.0 - 1.0  # relative error against 2/R
    p5, p50, p95 = np.nanpercentile(r, [5, 50, 95])
    return f"median {p50:+7.1%}  std {np.nanstd(r):6.1%}  p5..p95 {p5:+7.1%} .. {p95:+7.1%}"


def hundred_k_mesh():
    heads = sorted(DATA.glob("ict_dev_*/target.ply")) if DATA.exists() else []
    if heads:
        path = heads[0]
        m = trimesh.load(path, process=False)
        gt = json.loads((path.parent / "gt.json").read_text())
        V = np.asarray(m.vertices) / (gt["target_units_per_mm"] * 1000.0)  # metres
        V, F = trimesh.remesh.subdivide(V, np.asarray(m.faces))
        return f"{path.parent.name} subdivided once", V, np.asarray(F, dtype=np.int64)
    m = trimesh.creation.torus(0.08, 0.03, major_sections=400, minor_sections=250)
    return "torus", np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def main(argv=None) -> int:
    import argparse

    from harness import Result

    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)
    res = Result("curvature_stencil").tee()
    fig = res.figures
    fig["sphere"] = []
    print(f"sphere R = {R} m; |k1|+|k2| relative to 2/R = {2 / R:g} per vertex")
    for noise in NOISES:
        print(f"\nradial noise {noise * 1e3:.2f} mm")
        for sub in (5, 6):
            V, F = noisy_sphere(sub, noise)
            edge = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).mean()
            print(f"  {len(V)} vertices, mean edge {edge * 1e3:.2f} mm")
            one, quad = one_ring_abs_sum(V, F), quadric_abs_sum(V, F)
            print(f"    one-ring     {spread(one)}")
            print(f"    igl-quadric  {spread(quad)}")
            t = time.perf_counter()
            c = stencil_curvature(V, F)
            dt = time.perf_counter() - t
            print(f"    stencil      {spread(c.abs_sum)}   ({dt:.2f} s)")
            fig["sphere"].append({"noise_m": noise, "vertices": len(V), "one_ring": spread_figures(one),
                                  "igl_quadric": spread_figures(quad), "stencil": spread_figures(c.abs_sum),
                                  "stencil_s": round(dt, 3)})

    name, V, F = hundred_k_mesh()
    edge = np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1)
    print(f"\nrun time: {name}: {len(V)} vertices, {len(F)} faces, "
          f"median edge {np.median(edge) * 1e3:.2f} mm, {os.cpu_count()} CPUs")
    times = []
    for _ in range(3):
        t = time.perf_counter()
        c = stencil_curvature(V, F)
        times.append(time.perf_counter() - t)
    print(f"  stencil_curvature: best {min(times):.2f} s, runs "
          + ", ".join(f"{x:.2f}" for x in times)
          + f"  ({len(V) / min(times) / 1e3:.0f}k vertices/s); "
          f"NaN (boundary) {np.isnan(c.k1).sum()}")
    fig["run_time"] = {"mesh": name, "vertices": len(V), "best_s": round(min(times), 3),
                       "runs_s": [round(x, 3) for x in times]}
    fig["landmark_rank"] = {}

    heads = sorted(DATA.glob("ict_dev_*/gt.json")) if DATA.exists() else []
    names = ["eye_outer_right", "eye_inner_right", "eye_inner_left", "eye_outer_left",
             "mouth_corner_right", "mouth_corner_left", "alar_right", "alar_left"]
    if heads:
        print("\npercentile rank of |k1|+|k2| at the landmarks:")
        print(f"  {'head (vertices)':>18} " + " ".join(f"{n[:14]:>14}" for n in names))
    for gt_path in heads:
        gt = json.loads(gt_path.read_text())
        m = trimesh.load(gt_path.parent / "target.ply", process=False)
        scale = 1.0 / (gt["target_units_per_mm"] * 1000.0)  # -> metres
        V, F = np.asarray(m.vertices) * scale, np.asarray(m.faces, dtype=np.int64)
        a = stencil_curvature(V, F).abs_sum
        good = np.sort(a[np.isfinite(a)])
        _, vid = cKDTree(V).query(np.asarray([gt["landmarks"][n] for n in names]) * scale)
        ranks = [np.searchsorted(good, a[v]) / good.size if np.isfinite(a[v]) else np.nan
                 for v in vid]
        print(f"  {gt_path.parent.name + f' ({len(V)})':>18} "
              + " ".join(f"{r:14.2f}" for r in ranks))
        fig["landmark_rank"][gt_path.parent.name] = dict(zip(names, map(float, ranks)))
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
