"""Robustness of clean -> orient -> landmarks on damaged / partial / expressive HM08 heads:
per case, the orientation axis error and the landmark errors (mm), or the error
message. The same cases as tests/landmarks/test_robustness.py, with the figures printed.

Run: ``.venv/bin/python bench/robustness.py``

Last figures (2026-12-12, load ~12 on 2 cores; axis = max axis error, errors in mm)::

    open neck (no cap)      0.22 deg, median 0.8, worst alar 2.0, upper_lip 2.0
    holes (cheek, scalp)    0.19 deg, median 0.9, worst alar 2.0, nose_tip 2.0
    front-only scan         0.49 deg, median 1.3, worst side_extreme 24.5 (not in the
                            scan), alar 8.4
    open mouth (jawOpen 1)  0.31 deg, median 1.8, worst chin 9.1, alar 7.4, neck 3.0
    closed eyes (blink 1)   0.20 deg, median 1.2, worst eye_inner 4.4, eye_outer 2.1
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from anatomorph.tasks.errors import MeshError  # noqa: E402
from tests.landmarks import test_robustness as R  # noqa: E402


def cases(data):
    V, F, truth, T = R._skin(data)
    yield "open neck (no cap)", V, F, truth, T
    Vc = R._canonical(V, T)
    C = Vc[F].mean(1)
    cheek = Vc[np.argmin(np.linalg.norm(Vc - [0.06, -0.03, 0.05], axis=1))]
    scalp = Vc[np.argmin(np.linalg.norm(Vc - [0.0, 0.12, 0.02], axis=1))]
    m = (np.linalg.norm(C - cheek, axis=1) > 0.012) & (np.linalg.norm(C - scalp, axis=1) > 0.02)
    yield "holes (cheek, scalp)", *R._keep(V, F, m), truth, T
    yield "front-only scan", *R._keep(V, F, C[:, 0] > 0.0), truth, T
    yield "open mouth (jawOpen 1)", *R._skin(data, expressions={"jawOpen": 1.0})
    yield "closed eyes (blink 1)", *R._skin(data, expressions={"eyeBlinkLeft": 1.0,
                                                                 "eyeBlinkRight": 1.0})


def main():
    from anatomorph.tasks.heads.core import load_head_data
    from anatomorph.tasks.sources.core import acquire
    data = load_head_data(acquire("anny", str(ROOT / "cache" / "sources")))
    for name, V, F, truth, T in cases(data):
        t0 = time.perf_counter()
        try:
            P, o = R._analyse(V, F)
        except MeshError as e:
            print(f"{name:24s} ERROR {e}")
            continue
        s = np.cbrt(np.linalg.det(T[:3, :3]))
        Rt = (T[:3, :3] / s).T
        A = o.T_target_to_canonical[:3, :3] / o.scale
        ax = np.degrees(np.arccos(np.clip((A * Rt).sum(1), -1, 1))).max()
        err = {k: 1000.0 * np.linalg.norm(P[k] - truth[k]) / s for k in R.TOL}
        worst = sorted(err.items(), key=lambda kv: -kv[1])[:4]
        print(f"{name:24s} axis {ax:5.2f} deg, conf {o.confidence:.2f}, median "
              f"{np.median(list(err.values())):.1f} mm, worst "
              + ", ".join(f"{k} {v:.1f}" for k, v in worst)
              + f"  ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
