"""Poisson systems: precompute (build + factorize) vs per-target solve, cached vs anew.

    .venv/bin/python bench/poisson_factorization.py [--spacing 0.0025] [--splu-spacing 0.005]

1. Surface (§8): a ~17k-vertex closed head-sized surface (UV ellipsoid, 0.1 m) with
   correspondence-curve crossings (six planar cuts), 3 right-hand sides (x, y, z).
2. 3D grid (§8 end): a head-sized ellipsoid skin (semi-axes 10 x 12.5 x 8 cm) at
   ``--spacing``; splu only at the coarser ``--splu-spacing`` (a 3D direct factor fills
   O(n^4/3): out of reach at the fine spacing).
3. 2D image (§7): a 512 x 512 grid with a closed contour and two open curves.

For each solver: build+factorize, cached per-target solve (3 RHS), restored-from-arrays
solve, "anew" (= build + factorize + solve, what every target would pay without the
cache), the ratio anew / cached, and the factor size. pyamg ("cg-amg") is used when
importable (it is not a project dependency yet). Records
bench/results/poisson_factorization.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.poisson import grid3d, image2d, surface  # noqa: E402


def _methods():
    out = ["splu", "cg-ilu"]
    try:
        import pyamg  # noqa: F401
        out.append("cg-amg")
    except ImportError:
        print("(pyamg not importable: cg-amg skipped)")
    return out


#: the figures of each table printed: [{"section": title, "rows": [...]}]
SECTIONS: list = []


def _row(name, build, solve, restored, nnz, extra=""):
    anew = build + solve
    SECTIONS[-1]["rows"].append({"solver": name, "build_s": build, "solve3_s": solve, "restored_s": restored,
                                 "anew_s": anew, "factor_mb": 12 * nnz / 1e6, "notes": extra})
    print(f"{name:<34} {build:9.3f} {solve:9.3f} {restored:9.3f} {anew:9.3f} {anew / solve:7.1f}x "
          f"{12 * nnz / 1e6:9.1f} {extra}")


def _header(title):
    SECTIONS.append({"section": title, "rows": []})
    print(f"\n{title}")
    print(f"{'solver':<34} {'build+fac':>9} {'solve3':>9} {'restored':>9} {'anew':>9} {'ratio':>8} "
          f"{'factor MB':>9}")


def bench_surface(methods):
    import trimesh
    m = trimesh.creation.uv_sphere(radius=1.0, count=[94, 94])
    V = np.asarray(m.vertices) * [0.1, 0.12, 0.085]
    F = np.asarray(m.faces, np.int64)
    edges, _, _ = surface.dual_lengths(V, F)
    ce, th = [], []
    for ax, c0 in ((0, 0.03), (0, -0.05), (1, 0.0), (1, 0.07), (2, 0.02), (2, -0.04)):
        a, b = V[edges[:, 0], ax] - c0, V[edges[:, 1], ax] - c0
        cut = a * b < 0
        ce.append(edges[cut]); th.append(a[cut] / (a[cut] - b[cut]))
    cr = surface.Crossings(np.vstack(ce), np.concatenate(th))
    rng = np.random.default_rng(0)
    g = rng.normal(size=(len(cr.theta), 3)) * 1e-3
    _header(f"surface: {len(V)} vertices, {len(F)} faces, {len(cr.theta)} crossings, 3 RHS")
    ref = None
    for meth in methods:
        t = time.perf_counter()
        S = surface.build_surface_system(V, F, crossings=cr, method=meth, rtol=1e-10)
        tb = time.perf_counter() - t
        t = time.perf_counter()
        u = surface.solve(S, g)
        ts = time.perf_counter() - t
        S2 = surface.SurfaceSystem.from_arrays(S.to_arrays())
        t = time.perf_counter()
        u2 = surface.solve(S2, g)
        tr = time.perf_counter() - t
        ref = u if ref is None else ref
        dev = np.abs(u - ref).max() / np.abs(ref).max()
        _row(meth, tb, ts, tr, S.solver.factor_nnz,
             f"its={S.solver.iterations} rel.dev={dev:.1e} restored.dev={np.abs(u2 - u).max():.1e}")


def _ellipsoid(sub=5):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=sub)
    return np.asarray(m.vertices) * [0.10, 0.125, 0.08], np.asarray(m.faces, np.int64)


def bench_grid(methods, spacing, splu_spacing, ilu_fine=False):
    V, F = _ellipsoid()
    U = np.c_[V[:, 0] ** 2 - V[:, 1] ** 2, 0.1 * V[:, 1], np.sin(10 * V[:, 2]) * 1e-2]
    fine = [m for m in methods if m != "splu" and (m != "cg-ilu" or ilu_fine)]
    for h, meths in ((splu_spacing, methods), (spacing, fine)):
        ref = None
        for k, meth in enumerate(meths):
            t = time.perf_counter()
            S = grid3d.build_grid_system(V, F, spacing=h, method=meth, rtol=1e-10)
            tb = time.perf_counter() - t
            t = time.perf_counter()
            fld = grid3d.solve(S, U)
            ts = time.perf_counter() - t
            S2 = grid3d.GridSystem.from_arrays(S.to_arrays())
            t = time.perf_counter()
            fld2 = grid3d.solve(S2, U)
            tr = time.perf_counter() - t
            if k == 0:
                _header(f"3D grid h={h * 1e3:.1f} mm: shape {tuple(int(x) for x in S.shape)} = {int(np.prod(S.shape))} "
                        f"nodes, {S.n_inside} inside + {S.Eu.shape[0]} band, {S.n_crossings} crossings")
            ref = fld if ref is None else ref
            dev = np.abs(fld - ref).max() / np.abs(ref).max()
            _row(meth, tb, ts, tr, S.solver.factor_nnz,
                 f"its={S.solver.iterations} rel.dev={dev:.1e} restored.dev={np.abs(fld2 - fld).max():.1e}")


def bench_image(methods):
    th = np.linspace(0, 2 * np.pi, 801)
    contour = np.c_[0.5 + 0.4 * np.cos(th), 0.5 + 0.45 * np.sin(th)]
    eye = np.array([[0.3, 0.6], [0.4, 0.62], [0.45, 0.6]])
    mouth = np.array([[0.35, 0.3], [0.5, 0.28], [0.65, 0.3]])
    pls = [contour, eye, mouth]
    g = np.random.default_rng(0).normal(size=(sum(len(p) for p in pls), 2)) * 1e-2
    _header("2D image 512 x 512, 2 RHS (cg-ilu skipped: ILUTP stalls CG here)")
    for meth in [m for m in methods if m != "cg-ilu"]:
        t = time.perf_counter()
        S = image2d.build_image_system(pls, origin=(0, 0), spacing=1 / 511, shape=(512, 512), method=meth,
                                       rtol=1e-10)
        tb = time.perf_counter() - t
        t = time.perf_counter()
        image2d.solve(S, g)
        ts = time.perf_counter() - t
        S2 = image2d.ImageSystem.from_arrays(S.to_arrays())
        t = time.perf_counter()
        image2d.solve(S2, g)
        tr = time.perf_counter() - t
        _row(meth, tb, ts, tr, S.solver.factor_nnz, f"its={S.solver.iterations}")


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spacing", type=float, default=0.0025)
    ap.add_argument("--splu-spacing", type=float, default=0.005)
    ap.add_argument("--ilu-fine", action="store_true", help="also cg-ilu at --spacing (slow)")
    ap.add_argument("--skip", nargs="*", default=[], choices=["surface", "grid", "image"])
    a = ap.parse_args(argv)
    res = Result("poisson_factorization").tee()
    methods = _methods()
    print("times in seconds; solve3 = cached per-target solve; restored = solve after "
          "from_arrays(to_arrays()); anew = build + factorize + solve; ratio = anew / solve3")
    if "surface" not in a.skip:
        bench_surface(methods)
    if "image" not in a.skip:
        bench_image(methods)
    if "grid" not in a.skip:
        bench_grid(methods, a.spacing, a.splu_spacing, a.ilu_fine)
    res.figures = {"methods": methods, "sections": SECTIONS}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
